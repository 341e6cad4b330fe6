"""``gvio sweep``: tune and evaluate the estimator over many logs on Ray (docs/sweep.md).

The parts: ``space`` (the search space and its validation), ``task`` (one log with one
setting: the only code that runs a log), ``db`` (the DuckDB results file, written by the driver
only), ``driver`` (Ray, scheduling, search, progress), ``report`` (tables, plots, best.yaml),
``cli`` (the command line).
"""
