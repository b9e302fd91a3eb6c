"""Ingest: overhead video (file or image folder) -> one MCAP per recording (probe, remux or
transcode). Must not detect, decode for analysis, or know the output tree (jobs places files).
"""

from pipeline.ingest.images import source_sha256
from pipeline.ingest.stage import IngestResult, ingest_recording

# Bump when this stage's results change (the MCAP's video, calibration and metadata):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 1

__all__ = ["ALGORITHM_VERSION", "IngestResult", "ingest_recording", "source_sha256"]
