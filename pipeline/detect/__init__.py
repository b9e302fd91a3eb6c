"""Detect: AprilTags in an ingested recording -> detections, table homography, quality
(chunks, local workers, tracking search, mosaic). Must not segment or know the output tree.

The chunk API, for running one recording's detection anywhere (local processes, Dask):

    specs = plan_chunks(mcap, chunk_s=study.detector.chunk_s)         # list[ChunkSpec]
    parts = [detect_chunk(mcap, s, study, task=task) for s in specs]  # ChunkResult each
    result = merge_chunks(mcap, parts, study, task=task, participant=p)
    write_detections(mcap, result, parquet, provenance=...)

`detect_recording(..., workers=N)` does the first three with N local processes.
"""

from pipeline.detect.calibrate import DICTIONARIES, Board, Calibration, NoBoard, calibrate, video_frames
from pipeline.detect.chunks import ChunkResult, ChunkSpec, detect_chunk, plan_chunks
from pipeline.detect.homography import CRITERIA, distortion_vector
from pipeline.detect.merge import DetectResult, merge_chunks
from pipeline.detect.spill import KIND as SPILL_KIND
from pipeline.detect.spill import sweep_stale as sweep_spills
from pipeline.detect.stage import detect_recording, write_detections

# Bump when this stage's results change (detections, detect.json and the tag channels):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 4

__all__ = ["ALGORITHM_VERSION", "CRITERIA", "DICTIONARIES", "SPILL_KIND", "Board", "Calibration",
           "ChunkResult", "ChunkSpec", "DetectResult", "NoBoard", "calibrate", "detect_chunk",
           "detect_recording", "distortion_vector", "merge_chunks", "plan_chunks", "sweep_spills",
           "video_frames", "write_detections"]
