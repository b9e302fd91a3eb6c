"""A study run's status: OUT/study/status.parquet, one row per task (`Outcome`), in session-folder
order; what `study status` reads back and summarises."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa

from pipeline.io.outputs import read_marker, recorded_write, staged_directory
from pipeline.io.provenance import provenance
from pipeline.io.tables import write_table
from pipeline.jobs import catalog
from pipeline.jobs.catalog import STUDY_STATUS
from pipeline.jobs.cluster import ClusterInfo
from pipeline.jobs.outcome import DONE, FAILED, STATES, SUCCEEDED, Options, Outcome
from pipeline.jobs.plan import RECORDING_STAGES, STAGES, SessionPlan
from pipeline.jobs.study_tables import STUDY_RUN
from pipeline.model.errors import InputError


@dataclass(frozen=True)
class StatusSummary:
    counts: dict[str, int]                  # state -> tasks
    sessions: int
    in_tables: list[str]                    # participants whose rows are in the study tables
    left_out: list[tuple[str, str]]         # (session, why)
    tables_written: bool

    @property
    def exit_code(self) -> int:
        return 1 if self.counts.get(FAILED, 0) else 0

    def line(self) -> str:
        tasks = sum(self.counts.values())
        states = ", ".join(f"{self.counts[s]} {s}" for s in STATES if self.counts.get(s))
        tables = (f"study tables over {len(self.in_tables)} of {self.sessions} sessions"
                  if self.tables_written else "no study tables")
        left = ("; left out: " + "; ".join(f"{who} ({why})" for who, why in self.left_out)
                if self.left_out else "")
        return f"{tasks} tasks: {states}. {tables}{left}"


@dataclass(frozen=True)
class StatusReport:
    path: Path
    frame: pd.DataFrame
    summary: StatusSummary

def in_status_order(plans: Sequence[SessionPlan], known: Sequence[Outcome],
                     ran: Sequence[Outcome]) -> list[Outcome]:
    """Session-folder order; within a session load and render, each recording's stages in
    manifest order, then transfer and review; the study tables last."""
    folders = {plan.folder: i for i, plan in enumerate(plans)}
    tasks = {plan.folder: list(plan.session.recordings) if plan.session else [] for plan in plans}

    def key(r: Outcome) -> tuple[int, int, int, int]:
        if r.folder is None:
            return (len(plans), 0, 0, 0)
        group = 1 if r.stage in RECORDING_STAGES else 0 if r.stage in ("load", "render") else 2
        recording = tasks[r.folder].index(r.recording) if r.recording in tasks[r.folder] else 0
        return (folders[r.folder], group, recording, STAGES.index(r.stage))
    return sorted([*known, *ran], key=key)

STATUS_COLUMNS = ("session", "participant", "recording", "stage", "state", "error", "detail", "start",
                  "end", "duration_s", "duration", "cpu_s", "worker")


def status_frame(records: Sequence[Outcome]) -> pd.DataFrame:
    frame = pd.DataFrame({
        "session": [r.folder for r in records], "participant": [r.participant for r in records],
        "recording": [r.recording for r in records], "stage": [r.stage for r in records],
        "state": [r.state for r in records], "error": [r.error for r in records],
        "detail": [r.detail for r in records],
        "start": pd.to_datetime([r.start for r in records], utc=True).floor("ms"),
        "end": pd.to_datetime([r.end for r in records], utc=True).floor("ms"),
        "duration_s": [r.duration_s for r in records],
        "duration": pd.to_timedelta([r.duration_s for r in records], unit="s").round("ms"),
        "cpu_s": [r.cpu_s for r in records], "worker": [r.worker for r in records]},
        columns=list(STATUS_COLUMNS))
    return frame.astype({"duration_s": "float64", "cpu_s": "float64"})


def write_status(out: Path, records: Sequence[Outcome], plans: Sequence[SessionPlan], *,
                 options: Options, cluster: ClusterInfo) -> StatusReport:
    """OUT/study/status.parquet, written after the study task swapped OUT/study/ in."""
    path = catalog.path("study/status", out)
    manifests = {f"session_{i}": plan.session.manifest for i, plan in enumerate(plans)
                 if plan.session is not None}
    record = provenance(manifests, {"workers": cluster.workers, "scheduler": options.scheduler,
                                    "force": options.force, "salvage": options.salvage,
                                    "transfer": options.transfer.as_dict()}, "study run")
    frame = status_frame(records)
    if read_marker(path.parent) is None and not (path.parent.is_dir() and any(path.parent.iterdir())):
        with staged_directory(path.parent, command=STUDY_RUN):
            pass  # the study task made no folder (it failed): the status is this run's only file there
    with recorded_write(path) as tmp:  # OUT/study's record lists it: the next run may replace it
        write_table(frame, STUDY_STATUS, tmp, provenance=record)
    return StatusReport(path, frame, summarise_status(frame))


def read_status(out: Path) -> StatusReport:
    """OUT/study/status.parquet of the last `study run` into OUT."""
    path = catalog.path("study/status", out)
    if not path.is_file():
        raise InputError(path, None, "missing: run `pipeline study run SESSIONS_DIR --out OUT` first")
    try:
        frame = pd.read_parquet(path)
    except (OSError, pa.ArrowException) as exc:
        raise InputError(path, None, f"cannot read the status table: {exc}") from None
    return StatusReport(path, frame, summarise_status(frame))


def summarise_status(frame: pd.DataFrame) -> StatusSummary:
    """Counts per state; which sessions the study tables hold, which were left out and why."""
    counts = {state: int((frame.state == state).sum()) for state in STATES}
    sessions = frame[frame.session.notna()]
    in_tables, left_out = [], []
    for folder, rows in sessions.groupby("session", sort=False):
        who = str(rows.participant.dropna().iloc[0]) if rows.participant.notna().any() else str(folder)
        transfer = rows[rows.stage == "transfer"]
        if len(transfer) and transfer.state.iloc[0] in SUCCEEDED:
            in_tables.append(who)
            continue
        failed = rows[rows.state == FAILED]
        reason = rows[rows.stage.isin(("load", "transfer"))]
        if len(failed):
            row = failed.iloc[0]
            where = " ".join(str(p) for p in (row.stage, row.recording) if isinstance(p, str))
            left_out.append((who, f"{where} failed: {row.error}"))
        elif len(reason):
            left_out.append((who, str(reason.error.iloc[0])))
    study = frame[frame.stage == "study"]
    written = bool(len(study)) and study.state.iloc[0] == DONE
    return StatusSummary(counts, int(sessions.session.nunique()), in_tables if written else [], left_out,
                         written)
