"""Video ingest: overhead recordings to MCAP."""

from pipeline.video.ingest import IngestResult, Intrinsics, ingest_recording

__all__ = ["IngestResult", "Intrinsics", "ingest_recording"]
