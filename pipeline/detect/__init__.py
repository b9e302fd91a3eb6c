"""Detect: AprilTags in an ingested recording -> detections, table homography, quality
(workers, tracking search, mosaic). Must not segment or know the output tree.
"""

from pipeline.detect.stage import DetectResult, detect_recording, write_detections

__all__ = ["DetectResult", "detect_recording", "write_detections"]
