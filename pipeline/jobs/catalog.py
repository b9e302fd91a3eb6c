"""The catalog: every dataset the pipeline writes into the output tree, by name, with its path
rule, the stage that writes it, its reader and writer and its table contract. The one place
that knows where `actual.actions.parquet` lives.

    OUT/<participant>/<task>.<kind>        per recording: mcap, detections, detect_quality,
                                           actions, quality
    OUT/<participant>/<table>.parquet      per session: the transfer's tables, features
    OUT/<participant>/review.rrd           per session: the review
    OUT/study/<table>.parquet, study.rrd,  per study run (`study reproduce` writes the same
      status.parquet, figures/             tables into its own --out)

A stage reads its inputs through `require` and `read_table` (a missing or damaged input is bad
input naming the command that makes it). The catalog writes the tables (`write_tables`: checked
against their contract, schemas/arrow/<schema>.json, as a set) and the JSON reports (`write`);
a dataset whose writer is its stage package's (`Dataset.writer`: the MCAP, which ingest streams
and detect and segment add channels to beside their tables; the review) is written there, to
the path `path` gives. The MCAP channel and metadata names, which the stage packages use too,
stay in `pipeline.io.layout`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.io import hints
from pipeline.io import tables as table_io
from pipeline.io.atomic import write_text_atomic
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.model.errors import InputError
from pipeline.model.inputs import require_regular
from pipeline.model.session import Session

RECORDING, SESSION, STUDY = "recording", "session", "study"

# The kinds of a recording's files: OUT/<participant>/<task>.<kind>.
MCAP = "mcap"
DETECTIONS = "detections.parquet"
DETECT_QUALITY = "detect.json"
ACTIONS = "actions.parquet"
QUALITY = "quality.json"

REVIEW_FILE = "review.rrd"
STUDY_REVIEW_FILE = "study.rrd"
STUDY_DIR = "study"
FIGURES_DIR = "figures"  # beside the study tables: OUT/figures/, OUT/study/figures/
# Tables a participant's transfer writes and a study concatenates; then recomputed over all.
PARTICIPANT_TABLES = ("participants", "ratings", "explanations", "demonstrations", "weights",
                      "predictions")
SUMMARY_TABLES = ("summary", "tests")
STUDY_TABLES = PARTICIPANT_TABLES + SUMMARY_TABLES
HYPERPARAMETERS = "hyperparameters"  # with `adaptive` only
# One row per (session, recording, stage) of a study run, in OUT/study/ beside the tables.
STUDY_STATUS = "status"
# Per participant only (not concatenated into the study): the features of each demonstrated state.
FEATURES_TABLE = "features"
# The tables a participant's review shows (beside each recording's MCAP, detections, actions).
REVIEW_TABLES = ("predictions", "weights", "ratings", "explanations", FEATURES_TABLE)


def read_json_file(path: Path) -> Any:
    return json.loads(Path(path).read_text())


def write_json_file(path: Path, value: Any) -> None:
    write_text_atomic(path, json.dumps(value, indent=2, sort_keys=True, default=str) + "\n")


@dataclass(frozen=True)
class Dataset:
    """One dataset of the output tree."""

    name: str
    unit: str             # RECORDING (OUT/<P>/<task>.<file>), SESSION (OUT/<P>/<file>), STUDY (OUT/study/)
    file: str
    stage: str            # the stage (and `pipeline` command) that writes it
    schema: str | None = None   # its contract, schemas/arrow/<schema>.json (Parquet only)
    read: Callable[[Path], Any] | None = None
    # The catalog's writer (`write`; a table's is `write_tables`), or None and `writer`: the stage
    # package's function that writes it (with the MCAP's channels, or streaming)
    write: Callable[[Path, Any], None] | None = None
    writer: str | None = None

    def path(self, out: Path, participant: str | None = None, task: str | None = None) -> Path:
        if self.unit == STUDY:
            return Path(out) / STUDY_DIR / self.file
        assert participant is not None, f"{self.name} is a {self.unit}'s: it needs a participant"
        if self.unit == SESSION:
            return participant_dir(out, participant) / self.file
        assert task is not None, f"{self.name} is a recording's: it needs a task"
        return participant_dir(out, participant) / f"{task}.{self.file}"


def _tables(names: tuple[str, ...], unit: str, stage: str, prefix: str = "") -> dict[str, Dataset]:
    return {prefix + name: Dataset(prefix + name, unit, f"{name}.parquet", stage, name, pd.read_parquet)
            for name in names}


CATALOG: dict[str, Dataset] = {
    "mcap": Dataset("mcap", RECORDING, MCAP, "ingest", read=read_recording_metadata,
                    writer="pipeline.ingest.ingest_recording"),
    "detections": Dataset("detections", RECORDING, DETECTIONS, "detect", "detections", pd.read_parquet,
                          writer="pipeline.detect.write_detections"),
    "detect_quality": Dataset("detect_quality", RECORDING, DETECT_QUALITY, "detect", None, read_json_file,
                              write_json_file),
    "actions": Dataset("actions", RECORDING, ACTIONS, "segment", "actions", pd.read_parquet,
                       writer="pipeline.segment.write_segmentation"),
    "quality": Dataset("quality", RECORDING, QUALITY, "segment", None, read_json_file,
                       writer="pipeline.segment.write_segmentation"),
    **_tables((*STUDY_TABLES, FEATURES_TABLE, HYPERPARAMETERS), SESSION, "transfer"),
    "review": Dataset("review", SESSION, REVIEW_FILE, "review", writer="pipeline.review.write_review"),
    **_tables((*STUDY_TABLES, HYPERPARAMETERS, STUDY_STATUS), STUDY, "study run", "study/"),
    "study/review": Dataset("study/review", STUDY, STUDY_REVIEW_FILE, "study run",
                            writer="pipeline.review.write_study_review"),
}


def participant_dir(out: Path, participant: str) -> Path:
    return Path(out) / participant


def study_dir(out: Path) -> Path:
    """OUT/study/: a study run's tables (`study reproduce` writes the same into its own --out)."""
    return Path(out) / STUDY_DIR


def table_file(folder: Path, table: str) -> Path:
    """A table in a folder of tables: OUT/<participant>/, OUT/study/, `study reproduce`'s --out."""
    return Path(folder) / f"{table}.parquet"


def participant_table(out: Path, participant: str, table: str) -> Path:
    """OUT/<participant>/<table>.parquet (by participant id: the study tables join them)."""
    return CATALOG[table].path(out, participant)


def path(name: str, out: Path, session: Session | None = None, task: str | None = None) -> Path:
    """Where dataset `name` of `session` (and recording `task`) lives below `out`."""
    return CATALOG[name].path(out, session.participant if session is not None else None, task)


def write(name: str, value: Any, out: Path, session: Session | None = None, task: str | None = None) -> Path:
    """Dataset `name` (one the catalog writes, not a table) of `session` (and recording `task`)."""
    dataset, target = CATALOG[name], path(name, out, session, task)
    assert dataset.write is not None, f"{name} is written by {dataset.writer or 'write_tables'}"
    dataset.write(target, value)
    return target


def write_tables(tables: Mapping[str, pd.DataFrame | pa.Table], folder: Path, *,
                 record: dict[str, Any] | None) -> dict[str, Path]:
    """Tables (dataset name -> frame) of one folder into `folder` (theirs, or one staged to
    replace it whole: OUT/study/'s, `study reproduce`'s --out), each checked against its
    contract and with provenance `record`, as a set: all are written to temporaries before any
    is renamed into place, in the order given (a failure leaves the old set)."""
    datasets = [CATALOG[name] for name in tables]
    for dataset in datasets:
        assert dataset.schema is not None and dataset.file == f"{dataset.schema}.parquet", dataset
    written = table_io.write_tables(folder, {d.schema: frame for d, frame in zip(datasets, tables.values(),
                                                                                 strict=True) if d.schema},
                                    provenance=record)
    return {d.name: written[d.schema] for d in datasets if d.schema}


def redo_command(stage: str, session: Session, out: Path, *, force: bool = False) -> str:
    """The command that (re)makes `stage`'s outputs of `session`, runnable as printed."""
    words = hints.command("pipeline", stage, session.root, "--out", out, *(["--force"] if force else []))
    return f"`{words}`"


def require(name: str, out: Path, session: Session, task: str | None = None) -> Path:
    """The path of an earlier stage's output; missing, it is bad input naming the command."""
    target = path(name, out, session, task)
    require_regular(target)  # a FIFO where an earlier stage's output should be is not "missing"
    if not target.is_file():
        command = redo_command(CATALOG[name].stage, session, out)
        raise InputError(target, None, f"missing: run {command} first")
    return target


def read_table(name: str, out: Path, session: Session, task: str | None = None, *,
               columns: tuple[str, ...] | None = None) -> pd.DataFrame:
    """An earlier stage's Parquet output, required (only those of `columns` it has, when given:
    the reader reports missing ones); a damaged one is bad input naming the stage to redo."""
    target = require(name, out, session, task)
    try:
        if columns is None:
            return pd.read_parquet(target)
        present = set(pq.read_schema(target).names)
        return pd.read_parquet(target, columns=[c for c in columns if c in present])
    except (OSError, pa.ArrowException) as exc:
        raise InputError(target, None, f"not a readable Parquet file ({exc}); redo it with "
                         f"{redo_command(CATALOG[name].stage, session, out, force=True)}") from None


def read_or_none(name: str, out: Path, session: Session, task: str | None = None) -> Any:
    """A dataset through its reader (a table, a quality report), None when there is none."""
    reader, target = CATALOG[name].read, path(name, out, session, task)
    assert reader is not None, f"{name} has no reader"
    return reader(target) if target.is_file() else None


def segment_context(out: Path, session: Session, task: str,
                    meta: dict[str, str] | None = None) -> tuple[dict | None, int | None]:
    """What segmenting a recording needs besides its detections: detect's quality report and
    the time of the recording's first frame (video_time 0), from the MCAP's metadata `meta`
    (read here when not given)."""
    detect_quality = read_or_none("detect_quality", out, session, task)
    if meta is None:
        mcap = path("mcap", out, session, task)
        meta = read_recording_metadata(mcap) if mcap.is_file() else {}
    return detect_quality, int(meta.get("t0_ns", meta.get("start_time_ns"))) if meta else None


def review_sources(out: Path, session: Session) -> list[Path]:
    """The files a session's review.rrd is made from (those that exist or may)."""
    per_task = [path(name, out, session, task) for task in session.recordings
                for name in ("mcap", "detections", "actions")]
    return per_task + [path(name, out, session) for name in REVIEW_TABLES]


def review_path(out: Path, session: Session) -> Path:
    return path("review", out, session)
