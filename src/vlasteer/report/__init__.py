"""``vlasteer report --run DIR``: the run's report, rebuilt from stored results only.

``build`` writes the HTML/markdown/PNG report, ``data`` reads the series evaluate writes into the
views the plots need, ``pairs`` pairs two methods' episodes on shared seeds, ``claims`` decides each
of the paper's claims by a paired interval, ``summary`` prints the findings block (``--summary``),
``plots`` draws the figures, ``media`` makes side-by-side rollout clips, and ``fixture`` (with
``fixture_media``) writes a synthetic run directory (``vlasteer report --example``) for tests and docs.
"""

from vlasteer.report.build import Report
from vlasteer.report.build import build_report
from vlasteer.report.build import main

__all__ = ["Report", "build_report", "main"]
