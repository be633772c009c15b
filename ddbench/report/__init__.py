"""``ddbench report tables|figures``: paper-shaped tables (two-level bootstrap CIs and paired tests,
Holm-corrected: :mod:`ddbench.metrics.stats`) and figures."""

from ddbench.report.figures import make_figures
from ddbench.report.run_tables import make_tables
from ddbench.report.tables import (
                                   TableData,
                                   adaptation_table,
                                   prediction_table,
                                   render,
                                   tracking_table,
)

__all__ = [
                                   "TableData",
                                   "adaptation_table",
                                   "make_figures",
                                   "make_tables",
                                   "prediction_table",
                                   "render",
                                   "tracking_table",
]
