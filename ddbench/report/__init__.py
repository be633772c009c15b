"""``ddbench report tables|figures``: paper-shaped tables (bootstrap CIs, Wilcoxon tests) and figures."""

from ddbench.report.figures import make_figures
from ddbench.report.stats import bootstrap_mean_ci, paired_wilcoxon
from ddbench.report.tables import (
                                   TableData,
                                   adaptation_table,
                                   make_tables,
                                   prediction_table,
                                   render,
                                   tracking_table,
)

__all__ = [
                                   "TableData",
                                   "adaptation_table",
                                   "bootstrap_mean_ci",
                                   "make_figures",
                                   "make_tables",
                                   "paired_wilcoxon",
                                   "prediction_table",
                                   "render",
                                   "tracking_table",
]
