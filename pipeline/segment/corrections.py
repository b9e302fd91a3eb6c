"""Lab staff fixes to a segmentation: `corrections.toml` in the session folder.

Format (validated by `schemas/corrections.schema.json`), one array of tables
per task key. Steps are numbered as in the automatic actions table, so entries
never shift each other:

    reviewer = "J. Doe"                  # optional

    [[canonical]]
    step = 3
    action = "screw long bolt"           # replace step 3 (op defaults to "replace")
    was = "screw short bolt"             # optional guard: what the automatic step 3 was

    [[canonical]]
    op = "insert"                        # insert before automatic step 2
    step = 2                             # (step = number of steps appends)
    action = "insert short wire"         # name or id
    t_start = 12.5                       # optional: else between its neighbours
    t_end = 14.0

    [[canonical]]
    op = "delete"
    step = 5

    [[actual]]
    step = 0
    t_start = 3.2                        # times only: op defaults to "adjust"

The corrected sequence must be feasible for the task, and its steps must not overlap
(a step ends no later than the next one starts); otherwise InputError names the file,
the entry and the unmet precondition or the overlapping step. A time a person gives is
exact (its interval is that time); an entry that retimes an automatic step accepts the
time it leaves as well, so `uncertain_time` is then dropped.

`pipeline correct` edits the file: `pipeline.segment.editing`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.model.errors import InputError
from pipeline.model.inputs import read_regular
from pipeline.model.schemas import validate
from pipeline.model.study import Study, TaskSpec
from pipeline.model.tasks import is_feasible
from pipeline.model.tomlfile import loads_toml
from pipeline.segment.decode import Step, fill_inferred, flag_time
from pipeline.segment.tracks import Timeline

FILENAME = "corrections.toml"
META_KEYS = ("reviewer", "note")


@dataclass(frozen=True)
class Correction:
    """One entry; `index` is its position in the task's array (for messages)."""

    task: str
    index: int
    op: str  # replace | insert | delete | adjust
    step: int
    action: int | None = None
    t_start: float | None = None
    t_end: float | None = None
    note: str | None = None
    was: int | None = None  # guard: the automatic action expected at `step`

    @property
    def where(self) -> str:
        return f"{self.task}[{self.index}]"


@dataclass(frozen=True)
class Corrections:
    path: Path
    entries: dict[str, tuple[Correction, ...]]
    reviewer: str | None = None
    sha256: str = ""

    def for_task(self, task: str) -> tuple[Correction, ...]:
        return self.entries.get(task, ())


def load_corrections(session_dir: Path, study: Study) -> Corrections | None:
    """The session's corrections.toml, validated against the study; None when there is none."""
    path = Path(session_dir) / FILENAME
    if not path.exists():
        return None
    try:
        data = read_regular(path)  # a FIFO here is refused, not taken for "no corrections"
        text = data.decode("utf-8")
    except OSError as exc:
        raise InputError(path, None, f"cannot read corrections ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise InputError(path, None, f"not valid TOML: {exc}") from None
    document = loads_toml(text, path)
    return parse_corrections(document, study, path, sha256=hashlib.sha256(data).hexdigest())


def parse_corrections(document: dict[str, Any], study: Study, path: Path,
                      *, sha256: str = "") -> Corrections:
    """Schema first, then task keys and action names against the study."""
    validate(document, "corrections.schema.json", path)
    entries: dict[str, tuple[Correction, ...]] = {}
    for key, items in document.items():
        if key in META_KEYS:
            continue
        if key not in study.tasks:
            raise InputError(path, key, f"unknown task '{key}' (tasks: {sorted(study.tasks)})")
        task = study.tasks[key]
        parsed = [_entry(task, i, item, path) for i, item in enumerate(items)]
        seen: dict[int, Correction] = {}
        for entry in parsed:
            if entry.op == "insert":
                continue
            if entry.step in seen:
                raise InputError(path, entry.where, f"step {entry.step} is already corrected by "
                                                    f"{seen[entry.step].where}; combine them")
            seen[entry.step] = entry
        entries[key] = tuple(parsed)
    return Corrections(path, entries, document.get("reviewer"), sha256)


def _entry(task: TaskSpec, index: int, item: dict[str, Any], path: Path) -> Correction:
    where = f"{task.key}[{index}]"
    op = item.get("op") or ("replace" if "action" in item else "adjust")
    timed = [k for k in ("t_start", "t_end") if k in item]
    if op == "delete" and ("action" in item or timed):
        key = "action" if "action" in item else timed[0]
        raise InputError(path, f"{where}.{key}", "a delete takes only 'step' (and 'note')")
    if op == "adjust" and "action" in item:
        raise InputError(path, f"{where}.action",
                         "op 'adjust' changes times only; use op 'replace' to change the action")
    if op == "adjust" and not timed:
        raise InputError(path, where, "nothing to correct: give 'action' (replace), 't_start'/'t_end' "
                                      "(adjust), or op = 'delete'")
    action = None
    if "action" in item:
        action = task.resolve_action(item["action"])
        if action is None:
            names = ", ".join(f"'{a.name}'" for a in task.actions)
            raise InputError(path, f"{where}.action",
                             f"unknown action {item['action']!r} for task '{task.key}' (actions: {names})")
    was = None
    if "was" in item:
        if op == "insert":
            raise InputError(path, f"{where}.was", "an insert has no automatic step to check")
        was = task.resolve_action(item["was"])
        if was is None:
            raise InputError(path, f"{where}.was", f"unknown action {item['was']!r} for task '{task.key}'")
    t_start, t_end = item.get("t_start"), item.get("t_end")
    if t_start is not None and t_end is not None and t_end < t_start:
        raise InputError(path, f"{where}.t_end", f"t_end {t_end} is before t_start {t_start}")
    return Correction(task.key, index, op, int(item["step"]), action,
                      None if t_start is None else float(t_start),
                      None if t_end is None else float(t_end), item.get("note"), was)


def apply_corrections(steps: Sequence[Step], task: TaskSpec, entries: Sequence[Correction], *, path: Path,
                      timeline: Timeline, check: bool = True) -> list[Step]:
    """The corrected steps; InputError (naming `path` and the entry) if the result is infeasible
    (`check=False` returns an infeasible result instead: `pipeline correct` reports it)."""
    n = len(steps)
    by_step: dict[int, Correction] = {}
    inserts: dict[int, list[Correction]] = {}
    for entry in entries:
        limit = n if entry.op == "insert" else n - 1
        if not 0 <= entry.step <= limit:
            append = f", or {n} to append" if entry.op == "insert" else ""
            raise InputError(path, f"{entry.where}.step",
                             f"step {entry.step} is out of range: the segmentation of '{task.key}' has "
                             f"{n} steps (0..{n - 1}{append})")
        if entry.was is not None and steps[entry.step].action != entry.was:
            raise InputError(path, f"{entry.where}.was",
                             f"step {entry.step} is now '{task.actions[steps[entry.step].action].name}', not "
                             f"'{task.actions[entry.was].name}': the segmentation changed since this "
                             "correction was written")
        if entry.op == "insert":
            inserts.setdefault(entry.step, []).append(entry)
        else:
            by_step[entry.step] = entry

    out: list[Step | None] = []
    origin: list[Correction | None] = []
    pending: list[tuple[int, Correction]] = []  # inserts without both times: placed after the loop
    deleted: list[tuple[Correction, int]] = []
    for k in range(n + 1):
        for entry in inserts.get(k, []):
            if entry.t_start is not None and entry.t_end is not None:
                out.append(_inserted(entry, entry.t_start, entry.t_end, timeline))
            else:
                out.append(None)
                pending.append((len(out) - 1, entry))
            origin.append(entry)
        if k == n:
            break
        entry = by_step.get(k)
        if entry is None:
            out.append(steps[k])
            origin.append(None)
        elif entry.op == "delete":
            deleted.append((entry, steps[k].action))
        else:
            out.append(_corrected(steps[k], entry, timeline, path))
            origin.append(entry)

    if pending:
        actions = [s.action if s is not None else e.action for s, e in
                   zip(out, origin, strict=True)]  # type: ignore[misc]
        end = float(timeline.t[-1]) if timeline.n_frames else 0.0
        filled = fill_inferred(out, actions, timeline, t_begin=0.0, t_finish=end, confidence=1.0,
                               flags=("corrected",))
        for i, entry in pending:
            # a single given time still wins over the interpolated one
            filled[i] = _retime(replace(filled[i], corrected=True), entry, timeline, path, inserted=True)
        result = filled
    else:
        result = [s for s in out if s is not None]
    result = [flag_time(s) for s in result]
    _refuse_overlaps(result, origin, task, path)

    feasible = is_feasible(task, [s.action for s in result])
    if check and not feasible:
        blame = _blame(origin, feasible.step, feasible.action, deleted, task)
        at = (f"step {feasible.step} ('{task.actions[feasible.action].name}')"
              if feasible.action is not None else "the end")
        raise InputError(path, blame.where if blame else task.key, f"after corrections the '{task.key}' "
                         f"sequence is infeasible at {at}: {feasible.reason}")
    return result


def _inserted(entry: Correction, t_start: float, t_end: float, timeline: Timeline) -> Step:
    assert entry.action is not None  # the schema requires an action for inserts
    return Step(entry.action, t_start, t_end, 1.0, ("corrected",), (), timeline.frame_at(t_start),
                timeline.frame_at(t_end), True, None)


def _corrected(step: Step, entry: Correction, timeline: Timeline, path: Path) -> Step:
    # a person checked the step: it is no longer low-confidence, earlier flags stay for the record
    flags = tuple(f for f in step.flags if f != "low_confidence")
    flags = flags if "corrected" in flags else (*flags, "corrected")
    new = replace(step, action=entry.action if entry.action is not None else step.action,
                  confidence=1.0, flags=flags, corrected=True)
    return _retime(new, entry, timeline, path)


def _refuse_overlaps(steps: Sequence[Step], origin: Sequence[Correction | None], task: TaskSpec,
                     path: Path) -> None:
    """InputError naming the entry whose times make a step overlap its neighbour."""
    for k in range(len(steps) - 1):
        a, b = steps[k], steps[k + 1]
        if a.t_end <= b.t_start + 1e-9:
            continue
        # the entry that gave the time in conflict; automatic steps never overlap each other
        late, early = origin[k], origin[k + 1]
        if early is not None and (early.t_start is not None or late is None or late.t_end is None):
            where = f"{early.where}.t_start" if early.t_start is not None else early.where
        elif late is not None:
            where = f"{late.where}.t_end" if late.t_end is not None else late.where
        else:  # pragma: no cover - the decoder never makes an overlap (check_steps)
            raise AssertionError(f"automatic steps {k} and {k + 1} overlap")
        raise InputError(path, where, f"after corrections step {k + 1} ('{task.actions[b.action].name}') "
                         f"would start at {b.t_start:.3f} s, before step {k} "
                         f"('{task.actions[a.action].name}') ends at {a.t_end:.3f} s: steps must not overlap")


def _retime(step: Step, entry: Correction, timeline: Timeline, path: Path, *, inserted: bool = False) -> Step:
    t_start = entry.t_start if entry.t_start is not None else step.t_start
    t_end = entry.t_end if entry.t_end is not None else step.t_end
    if t_end < t_start:
        field = "t_end" if entry.t_end is not None else "t_start"
        raise InputError(path, f"{entry.where}.{field}",
                         f"step would end ({t_end:.3f} s) before it starts ({t_start:.3f} s)")
    if entry.t_start is not None or entry.t_end is not None:
        # times a person gives are exact; retiming a step they see accepts its other time too
        # (an insert's missing time is only interpolated: its interval stays the gap)
        step = replace(step, t_start=t_start, t_end=t_end,
                       start_bounds=None if entry.t_start is not None or not inserted else step.start_bounds,
                       end_bounds=None if entry.t_end is not None or not inserted else step.end_bounds)
        if entry.t_start is not None:
            step = replace(step, frame_start=timeline.frame_at(t_start))
        if entry.t_end is not None:
            step = replace(step, frame_end=timeline.frame_at(t_end))
    return step


def _blame(origin: Sequence[Correction | None], step: int | None, action: int | None,
           deleted: Sequence[tuple[Correction, int]], task: TaskSpec) -> Correction | None:
    """The entry behind the failing step; else a delete that removed what it needs; else the
    nearest correction before it."""
    if step is not None and step < len(origin) and origin[step] is not None:
        return origin[step]
    if deleted:
        needs = {r.action for r in task.actions[action].requires} if action is not None else set()
        for entry, removed in deleted:
            if action is None or removed in needs:
                return entry
    upto = len(origin) if step is None else min(step, len(origin))
    for k in range(upto - 1, -1, -1):
        if origin[k] is not None:
            return origin[k]
    return deleted[0][0] if deleted else None
