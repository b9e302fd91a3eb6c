"""Every name a dataset is known by, declared once: MCAP topics and metadata records,
the output tree's files, the study tables, the published layout's files.

Output tree: OUT/<participant>/<task>.<kind> per recording (`recording_file`),
OUT/<participant>/<table>.parquet and review.rrd per participant, OUT/study/ for a
study run.
"""

from __future__ import annotations

from pathlib import Path

# MCAP channels and metadata records of a recording.
VIDEO_TOPIC = "/overhead/video"
CALIBRATION_TOPIC = "/overhead/calibration"
DETECTIONS_TOPIC = "/tags/detections"
ANNOTATIONS_TOPIC = "/tags/annotations"
SEGMENTS_TOPIC = "/segments/actions"
RECORDING_METADATA = "recording"
DETECTIONS_METADATA = "tag_detections"
PROVENANCE_METADATA = "provenance"  # ingest's up-to-date key: {"json": provenance record}

# Per-recording outputs: OUT/<participant>/<task>.<kind>.
MCAP = "mcap"
DETECTIONS = "detections.parquet"
DETECT_QUALITY = "detect.json"
ACTIONS = "actions.parquet"
QUALITY = "quality.json"

# Per-participant and study outputs.
REVIEW_FILE = "review.rrd"
STUDY_REVIEW_FILE = "study.rrd"
STUDY_DIR = "study"
FIGURES_DIR = "figures"  # beside the study tables: OUT/figures/, OUT/study/figures/
# Tables a participant's transfer writes and a study concatenates; then recomputed over all.
PARTICIPANT_TABLES = ("participants", "ratings", "explanations", "demonstrations", "weights",
                      "predictions")
SUMMARY_TABLES = ("summary", "tests")
STUDY_TABLES = PARTICIPANT_TABLES + SUMMARY_TABLES
# One row per (session, recording, stage) of a study run, in OUT/study/ beside the tables.
STUDY_STATUS = "status"
# Per participant only (not concatenated into the study): the features of each demonstrated state.
FEATURES_TABLE = "features"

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


def table_file(folder: Path, table: str) -> Path:
    return Path(folder) / f"{table}.parquet"


def participant_dir(out_dir: Path, participant: str) -> Path:
    return Path(out_dir) / participant


def recording_file(out_dir: Path, participant: str, task: str, *, kind: str) -> Path:
    """OUT/<participant>/<task>.<kind>, e.g. kind = DETECTIONS."""
    return participant_dir(out_dir, participant) / f"{task}.{kind}"
