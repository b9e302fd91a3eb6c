"""Segment: detections -> a feasible action sequence (tracks, events, the decoding dynamic
programme, corrections.toml, quality report). Must not read video or know the output tree.
"""

from pipeline.segment.corrections import Corrections, load_corrections
from pipeline.segment.stage import (
    DETECTION_COLUMNS,
    Segmentation,
    format_quality,
    segment_recording,
    write_segmentation,
)

# Bump when this stage's results change (actions, quality.json and the segments channel):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 1

__all__ = ["ALGORITHM_VERSION", "DETECTION_COLUMNS", "Corrections", "Segmentation", "format_quality",
           "load_corrections", "segment_recording", "write_segmentation"]
