"""``vlasteer report --run DIR``: the run's report, rebuilt from stored results only.

``build`` writes the HTML/markdown/PNG report, ``data`` reads experiments into the views the tables
and plots need, ``claims`` decides each of the paper's claims from the numbers, ``plots`` draws the
figures, ``media`` makes side-by-side rollout clips, and ``fixture`` writes a synthetic run directory
(``vlasteer report --example``) for tests and docs.
"""

from vlasteer.report.build import Report
from vlasteer.report.build import build_report
from vlasteer.report.build import main

__all__ = ["Report", "build_report", "main"]
