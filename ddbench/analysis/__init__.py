"""Analyses: multimodality of H (dip test, paper App. A), the toy 1-D experiment (Fig. 2) and the
horizon / ETE study aggregation (Fig. 12).

Modules: :mod:`.multimodality` (``analyse``), :mod:`.power` (dip-test power by simulation),
:mod:`.toy` (``run_toy``, ``write_toy_outputs``), :mod:`.horizon` (``horizon_table``,
``horizon_figure``), :mod:`.figures` (density, t-SNE, convergence, horizon plots).
"""
