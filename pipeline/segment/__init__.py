"""Segment: detections -> a feasible action sequence (tracks, events, the decoding dynamic
programme, corrections.toml, quality report). Must not read video or know the output tree.
"""

from pipeline.segment.corrections import FILENAME as CORRECTIONS_FILE
from pipeline.segment.corrections import Corrections, load_corrections
from pipeline.segment.editing import Change, Edited, edit_corrections
from pipeline.segment.stage import (
    DETECTION_COLUMNS,
    Segmentation,
    format_quality,
    recording_timeline,
    segment_recording,
    write_segmentation,
)

# Bump when this stage's results change (actions, quality.json and the segments channel):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 3

__all__ = ["ALGORITHM_VERSION", "CORRECTIONS_FILE", "DETECTION_COLUMNS", "Change", "Corrections", "Edited",
           "Segmentation", "edit_corrections", "format_quality", "load_corrections", "recording_timeline",
           "segment_recording", "write_segmentation"]
