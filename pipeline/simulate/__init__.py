"""Synthetic data: simulated participants, rendered overhead sessions and the segmentation
accuracy harness (evaluate). Writes only the session folders and study folders it is asked for.
"""

from typing import Any

from pipeline.simulate.design import (
    DesignReport,
    design_report,
    format_comparison,
    format_report,
    populations,
)
from pipeline.simulate.population import FittedPopulation, load_population
from pipeline.simulate.session import render_missing, render_session, simulate_session
from pipeline.simulate.study import simulate_participants, simulate_study

__all__ = ["DesignReport", "FittedPopulation", "design_report", "format_comparison", "format_report",
           "load_population", "populations", "render_missing", "render_session", "score_recording",
           "simulate_participants", "simulate_session", "simulate_study"]


def __getattr__(name: str) -> Any:
    """`score_recording` on first use: importing it here would run `pipeline.simulate.evaluate`
    before `python -m pipeline.simulate.evaluate` (`make accuracy`) does, which runpy warns of."""
    if name == "score_recording":
        from pipeline.simulate.evaluate import score_recording

        return score_recording
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
