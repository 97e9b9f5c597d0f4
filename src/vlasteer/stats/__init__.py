"""Statistics behind the report's verdicts: paired intervals on shared seeds (``paired``) and
grouped calibration statistics (``calibration``). Pure numpy; no run directories, no prose."""
