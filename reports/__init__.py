"""Experiment reports: the paper's tables and figures regenerated from semmap's own runs, benchmarks and evaluations.

``collect`` finds out what each input is; ``sections`` builds the tables (every number citing its
source file) and ``figures`` the pictures; ``render`` writes the self-contained HTML and the
Markdown; ``build`` ties them together; ``paper`` runs the whole reproduction on embedded data.
"""

from reports.build import ReportResult, build_report
from reports.collect import Inputs, ReportInputError, collect_inputs
from reports.paper import PaperResult, run_paper

__all__ = ["Inputs", "PaperResult", "ReportInputError", "ReportResult", "build_report", "collect_inputs", "run_paper"]
