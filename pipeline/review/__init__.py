"""Review: Rerun recordings of a participant (`review.rrd`) and of the study (`study.rrd`).

Owns what is logged (`contents` names it; `recording` writes it, with `video` and `panels`),
the layout saved with it (`blueprint`) and the viewer processes (`viewer`: native `--open`,
loopback-only `--serve` of the page in `webpage`). It reads stage outputs and never computes
them: the canonical features come from the transfer stage's `features` table.
"""

import os

# Rerun's SDK sets up its Rust logging once, when imported, from RUST_LOG, and prints what its
# file writer meets (a full disk) on stderr itself, beside the one line the pipeline prints for
# it: off for the SDK in this process, unless the user set RUST_LOG; put back at once, so the
# viewers started later get the user's environment.
_RUST_LOG = os.environ.get("RUST_LOG")
os.environ["RUST_LOG"] = "off" if _RUST_LOG is None else _RUST_LOG
try:
    import rerun  # noqa: F401 (imported here, under the setting above)
finally:
    if _RUST_LOG is None:
        del os.environ["RUST_LOG"]

from pipeline.review.contents import (  # noqa: E402
    APPLICATION_ID,
    METHODS,
    Contents,
    RecordingInputs,
    ReviewInputs,
    ReviewResult,
)
from pipeline.review.recording import write_review, write_study_review  # noqa: E402
from pipeline.review.viewer import (  # noqa: E402
    ServedViewer,
    check_recording,
    has_display,
    open_viewer,
    rerun_binary,
    serve,
    serve_review,
    serve_until_stopped,
    stale_inputs,
)

__all__ = [
    "APPLICATION_ID", "METHODS", "Contents", "RecordingInputs", "ReviewInputs", "ReviewResult",
    "ServedViewer", "check_recording", "has_display", "open_viewer", "rerun_binary", "serve",
    "serve_review", "serve_until_stopped", "stale_inputs", "write_review", "write_study_review",
]
