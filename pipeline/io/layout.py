"""The names the stage packages share below the orchestration: MCAP topics and metadata
records, the output marker, the published layout's files. The output tree's files and their
path rules are the catalog's (`pipeline.jobs.catalog`).
"""

from __future__ import annotations

# MCAP channels and metadata records of a recording.
VIDEO_TOPIC = "/overhead/video"
CALIBRATION_TOPIC = "/overhead/calibration"
DETECTIONS_TOPIC = "/tags/detections"
ANNOTATIONS_TOPIC = "/tags/annotations"
SEGMENTS_TOPIC = "/segments/actions"
RECORDING_METADATA = "recording"
DETECTIONS_METADATA = "tag_detections"
PROVENANCE_METADATA = "provenance"  # ingest's up-to-date key: {"json": provenance record}

# The marker a command that replaces a folder whole leaves in it (pipeline name, version, the
# command, the files it wrote): the record by which that command, and no other, may replace the
# folder again, removing only the files it lists (docs/ownership.md).
OUTPUT_MARKER = ".assembly-pipeline.json"
# The Rerun application id of every recording the pipeline writes (review.rrd, study.rrd).
RERUN_APPLICATION_ID = "assembly-study"

# The authors' release (src/data/), also written by `simulate study`.
QUESTIONNAIRE_FILE = "survey_data.csv"
DEMO_FILES = {"canonical": "canonical_demos.csv", "actual": "complex_demos.csv"}
TRUTH_WEIGHTS_FILE = "truth_weights.csv"
SIMULATED_SESSIONS_DIR = "sessions"  # `simulate study --video`: OUT/sessions/<participant>/

