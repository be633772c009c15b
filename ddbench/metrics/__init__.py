"""Every metric the tables and analyses report, defined once (issue #35 item 3); report and analysis call these.

* :mod:`ddbench.metrics.errors` — RMSE of positions (m) and forces (N): ``rmse_m``, ``pred_rmse_n``,
  ``truth_rmse_n``, per-axis errors, a model's validation score.
* :mod:`ddbench.metrics.stats` — confidence intervals (two-level bootstrap over training seeds, then
  flights; paired where methods share flights), Holm's correction, Kendall's τ, the Wilson interval of a
  crash rate, rliable aggregates (IQM, improvement probability, performance profiles).
* :mod:`ddbench.metrics.modality` — Hartigan's dip test (Table III).

A crash is an event of the simulator (``QuadSim.check_crash``: tilt, floor or tracking-error limits), recorded
per flight as ``crashed``; its rate per table cell is crashed / flown trials with :func:`~ddbench.metrics.stats.
wilson_interval` (``report.tables.crash_table``).
"""
