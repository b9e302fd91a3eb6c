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

__all__ = ["DETECTION_COLUMNS", "Corrections", "Segmentation", "format_quality", "load_corrections",
           "segment_recording", "write_segmentation"]
