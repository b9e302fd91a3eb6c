"""Demonstrations from the published layout or a per-session CSV, checked for feasibility.

Published layout: no header, one row per step, one column per participant, in
the questionnaire's row order. Per-session CSV: a header with `step, action`
(id or name) and optional `t_start, t_end` in seconds.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.model.errors import InputError
from pipeline.model.inputs import open_regular_text
from pipeline.model.study import TaskSpec
from pipeline.model.tasks import is_feasible

_ID = re.compile(r"[0-9]+")  # ASCII only: str.isdigit() also takes '²', which int() refuses
_INTEGER = re.compile(r"-?[0-9]+")

COLUMNS = ["participant", "task", "step", "action_id", "action", "source", "t_start", "t_end",
           "start_time", "end_time", "duration"]
# UTC times need the recording's MCAP log time: only demonstrations segmented from video have them.
_NO_TIMES = {"start_time": "datetime64[ns, UTC]", "end_time": "datetime64[ns, UTC]",
             "duration": "timedelta64[ns]"}


def _read_rows(path: Path) -> list[tuple[int, list[str]]]:
    """(file line where the row starts, cells) of every non-blank row."""
    try:
        with open_regular_text(path, newline="", encoding="utf-8-sig") as handle:
            return _numbered(csv.reader(handle))
    except OSError as exc:
        raise InputError(path, None, f"cannot read demonstrations ({exc.strerror})") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"not a readable CSV file: {exc}") from None


def _numbered(reader: Any) -> list[tuple[int, list[str]]]:
    rows, start = [], 1
    for row in reader:
        if any(cell.strip() for cell in row):
            rows.append((start, row))
        start = reader.line_num + 1  # a quoted cell may span lines
    return rows


def check_feasible(path: Path, task: TaskSpec, participant: str, *, sequence: Sequence[int],
                   where: str = "") -> None:
    """Raise InputError naming participant, step, action and the unmet precondition."""
    result = is_feasible(task, sequence)
    if result:
        return
    location = f"{where}participant {participant}, step {result.step}"
    if result.action is None:
        raise InputError(path, location, f"infeasible {task.key} demonstration: {result.reason}")
    name = task.actions[result.action].name if 0 <= result.action < task.n_actions else "?"
    raise InputError(path, f"{location}, action {result.action} '{name}'",
                     f"infeasible {task.key} demonstration: {result.reason}")


def _table(task: TaskSpec, participant: str, sequence: Sequence[int], source: str,
           t_start: Sequence[float | None] | None = None,
           t_end: Sequence[float | None] | None = None) -> pd.DataFrame:
    n = len(sequence)
    return pd.DataFrame({
        "participant": [participant] * n,
        "task": [task.key] * n,
        "step": range(n),
        "action_id": list(sequence),
        "action": [task.actions[a].name for a in sequence],
        "source": [source] * n,
        "t_start": list(t_start) if t_start is not None else [None] * n,
        "t_end": list(t_end) if t_end is not None else [None] * n,
        **{column: pd.Series([None] * n, dtype=dtype) for column, dtype in _NO_TIMES.items()},
    }, columns=COLUMNS).astype({"t_start": "Float64", "t_end": "Float64"})


def read_published_demonstrations(path: str | Path, task: TaskSpec,
                                  participants: Sequence[str]) -> pd.DataFrame:
    """The authors' layout: rows = steps, columns = participants in survey row order."""
    path = Path(path)
    rows = [row for _, row in _read_rows(path)]
    if len(rows) != task.n_steps:
        raise InputError(path, None, f"expected {task.n_steps} rows (steps of the {task.key} task), "
                         f"got {len(rows)}")
    frames = []
    for column, participant in enumerate(participants):
        sequence = []
        for step, row in enumerate(rows):
            where = f"row {step + 1}, column {column + 1}, participant {participant}"
            if column >= len(row):
                raise InputError(path, where, f"missing: expected one column per participant "
                                 f"({len(participants)}), got {len(row)}")
            cell = row[column].strip()
            action = task.resolve_action(cell) if _ID.fullmatch(cell) else None
            if action is None:
                raise InputError(path, where, f"expected an action id 0-{task.n_actions - 1} of "
                                 f"the {task.key} task, got '{cell}'")
            sequence.append(action)
        check_feasible(path, task, participant, sequence=sequence)
        frames.append(_table(task, participant, sequence, "published"))
    extra = max(len(row) for row in rows) - len(participants)
    if extra > 0:
        raise InputError(path, None, f"{len(participants) + extra} columns but the questionnaire "
                         f"has {len(participants)} participants")
    return pd.concat(frames, ignore_index=True)


def _parse_seconds(path: Path, where: str, value: str) -> float | None:
    if not value.strip():
        return None
    try:
        seconds = float(value)
    except ValueError:
        raise InputError(path, where, f"expected seconds, got '{value}'") from None
    if not math.isfinite(seconds):  # float() reads inf, nan and 1e400 (= inf) too
        raise InputError(path, where, f"expected a finite number of seconds, got '{value.strip()}'")
    if seconds < 0:
        raise InputError(path, where, f"expected seconds >= 0, got {seconds}")
    return seconds


def read_session_demonstration(path: str | Path, task: TaskSpec, participant: str,
                               *, source: str = "annotation") -> pd.DataFrame:
    """A tidy per-session CSV: `step, action[, t_start, t_end]`."""
    path = Path(path)
    numbered = _read_rows(path)
    rows = [row for _, row in numbered]
    if not rows:
        raise InputError(path, None, "empty file: expected a header 'step,action[,t_start,t_end]'")
    header = [h.strip().casefold() for h in rows[0]]
    for required in ("step", "action"):
        if required not in header:
            raise InputError(path, "header", f"missing column '{required}' "
                             "(expected step,action[,t_start,t_end])")
    col = {name: header.index(name) for name in header}
    records = []
    for line, row in numbered[1:]:
        cells = row + [""] * (len(header) - len(row))
        step_text = cells[col["step"]].strip()
        if not _INTEGER.fullmatch(step_text):
            raise InputError(path, f"line {line}, column step", f"expected an integer, got '{step_text}'")
        token = cells[col["action"]].strip()
        action = task.resolve_action(token)
        if action is None:
            names = ", ".join(f"'{a.name}'" for a in task.actions)
            raise InputError(path, f"line {line}, participant {participant}, column action",
                             f"unknown action '{token}' for the {task.key} task (ids 0-"
                             f"{task.n_actions - 1} or names {names})")
        t_start = _parse_seconds(path, f"line {line}, column t_start",
                                 cells[col["t_start"]]) if "t_start" in col else None
        t_end = _parse_seconds(path, f"line {line}, column t_end",
                               cells[col["t_end"]]) if "t_end" in col else None
        if t_start is not None and t_end is not None and t_end < t_start:
            raise InputError(path, f"line {line}", f"t_end {t_end} is before t_start {t_start}")
        records.append((int(step_text), action, t_start, t_end, line))
    records.sort()
    steps = [r[0] for r in records]
    first = steps[0] if steps else 0
    if steps != list(range(first, first + len(steps))) or first not in (0, 1):
        raise InputError(path, "column step", f"expected consecutive steps from 0 or 1, got {steps}")
    sequence = [r[1] for r in records]
    check_feasible(path, task, participant, sequence=sequence)
    return _table(task, participant, sequence, source, [r[2] for r in records],
                  [r[3] for r in records])
