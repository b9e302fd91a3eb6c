"""Synthetic data: simulated participants, rendered overhead sessions, and the score of a
segmentation against their truth (scoring; the harness that runs the pipeline is
pipeline/accuracy.py). Writes only the session folders and study folders it is asked for.
"""

from pipeline.simulate.design import (
    DESIGN_POPULATIONS,
    DesignReport,
    design_populations,
    design_report,
    format_comparison,
    format_report,
    populations,
)
from pipeline.simulate.population import FittedPopulation, load_population
from pipeline.simulate.scoring import (
    T_END_TOLERANCE_S,
    TIME_TOLERANCE_S,
    RecordingScore,
    edit_alignment,
    matched_pairs,
    score_recording,
)
from pipeline.simulate.session import (
    manifest_document,
    render_missing,
    render_session,
    session_camera,
    simulate_session,
)
from pipeline.simulate.study import simulate_participant, simulate_participants, simulate_study

__all__ = ["DESIGN_POPULATIONS", "T_END_TOLERANCE_S", "TIME_TOLERANCE_S", "DesignReport", "FittedPopulation",
           "RecordingScore", "design_populations", "design_report", "edit_alignment", "format_comparison",
           "format_report", "load_population",
           "manifest_document", "matched_pairs", "populations", "render_missing", "render_session",
           "score_recording", "session_camera", "simulate_participant", "simulate_participants",
           "simulate_session", "simulate_study"]
