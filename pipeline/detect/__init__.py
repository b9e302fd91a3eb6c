"""Detect: AprilTags in an ingested recording -> detections, table homography, quality
(workers, tracking search, mosaic). Must not segment or know the output tree.
"""

from pipeline.detect.stage import DetectResult, detect_recording, write_detections

# Bump when this stage's results change (detections, detect.json and the tag channels):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 1

__all__ = ["ALGORITHM_VERSION", "DetectResult", "detect_recording", "write_detections"]
