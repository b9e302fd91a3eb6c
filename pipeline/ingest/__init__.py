"""Ingest: overhead video (file or image folder) -> one MCAP per recording (probe, remux or
transcode). Must not detect, decode for analysis, or know the output tree (jobs places files).
"""

from pipeline.ingest.stage import IngestResult, ingest_recording, source_sha256

__all__ = ["IngestResult", "ingest_recording", "source_sha256"]
