"""E4's success-vs-FPR plot from a sparse run: reference points only, no α curve and no method points."""

from __future__ import annotations

import warnings
from pathlib import Path

from vlasteer.report.plots import plot_e4
from vlasteer.results import Experiment


def test_e4_with_only_reference_points_draws_them_without_a_legend_warning(tmp_path: Path) -> None:
    exp = Experiment(
        id="E4",
        title="refusal",
        series={"success_vs_fpr": [{"label": "CP", "alpha": None, "fpr": 0.1, "success": 0.6, "n": 8}]},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib's "No artists with labels found" was a UserWarning
        out = plot_e4(exp, tmp_path)
    assert out is not None
    assert out.is_file()
    assert out.stat().st_size > 0
