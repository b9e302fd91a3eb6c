"""Review: Rerun recordings of a participant (`review.rrd`) and of the study (`study.rrd`).

Owns what is logged (`recording`), the layout saved with it (`blueprint`) and the viewer
processes (`viewer`: native `--open`, loopback-only `--serve`). It reads stage outputs and
never computes them: the canonical features come from the transfer stage's `features` table.
"""

from pipeline.review.recording import (
    APPLICATION_ID,
    METHODS,
    Contents,
    RecordingInputs,
    ReviewInputs,
    ReviewResult,
    write_review,
    write_study_review,
)
from pipeline.review.viewer import (
    ServedViewer,
    check_recording,
    has_display,
    open_viewer,
    rerun_binary,
    serve,
    serve_until_stopped,
    stale_inputs,
)

__all__ = [
    "APPLICATION_ID", "METHODS", "Contents", "RecordingInputs", "ReviewInputs", "ReviewResult",
    "ServedViewer", "check_recording", "has_display", "open_viewer", "rerun_binary", "serve",
    "serve_until_stopped", "stale_inputs", "write_review", "write_study_review",
]
