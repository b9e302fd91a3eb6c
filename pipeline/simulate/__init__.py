"""Synthetic data: simulated participants, rendered overhead sessions and the segmentation
accuracy harness (evaluate). Writes only the session folders and study folders it is asked for.
"""

from pipeline.simulate.design import (
           DesignReport,
           design_report,
           format_comparison,
           format_report,
           populations,
)
from pipeline.simulate.evaluate import score_recording
from pipeline.simulate.session import render_missing, render_session, simulate_session
from pipeline.simulate.study import simulate_study

__all__ = ["DesignReport", "design_report", "format_comparison", "format_report", "populations",
           "render_missing", "render_session", "score_recording", "simulate_session", "simulate_study"]
