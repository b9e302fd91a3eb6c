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

`pipeline correct` edits the file for a reviewer (`edit_corrections`): it takes a step
number as the actions table and the review show it (after earlier corrections; while
the file holds changes the table does not show yet, as the sequence the file now gives),
translates it to the automatic numbering above, merges with an earlier entry for the
same step, and keeps every hand-written entry and comment (tomlkit).
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pandas as pd
import tomlkit
import tomlkit.exceptions
import tomlkit.items

from pipeline.model.errors import InputError
from pipeline.model.inputs import read_regular
from pipeline.model.schemas import validate
from pipeline.model.study import Study, TaskSpec
from pipeline.model.tasks import Feasibility, is_feasible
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


# --------------------------------------------------------------------------- pipeline correct


@dataclass(frozen=True)
class Change:
    """A reviewer's change to one step, numbered as the actions table and the review show it."""

    task: str
    step: int
    op: str  # replace | insert | delete | adjust
    action: str | None = None  # name or id, as the reviewer typed it
    t_start: float | None = None
    t_end: float | None = None

    @staticmethod
    def from_options(task: str, step: int, *, action: str | None = None, insert: bool = False,
                     delete: bool = False, t_start: float | None = None,
                     t_end: float | None = None) -> Change:
        """The change the command-line options describe; InputError naming the option if they
        do not make one."""
        timed = t_start is not None or t_end is not None
        if delete and (action is not None or timed):
            raise InputError(None, "--delete", "a delete takes no --action, --t-start or --t-end")
        if insert and action is None:
            raise InputError(None, "--insert", "give the --action to insert")
        if not (delete or insert or action is not None or timed):
            raise InputError(None, "--step", "nothing to change: give --action, --t-start/--t-end, "
                                             "--insert --action or --delete")
        for flag, value in (("--t-start", t_start), ("--t-end", t_end)):
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise InputError(None, flag, f"{value} is not a time in seconds from the first frame (>= 0)")
        if t_start is not None and t_end is not None and t_end < t_start:
            raise InputError(None, "--t-end", f"{t_end} is before --t-start {t_start}")
        op = "delete" if delete else "insert" if insert else "replace" if action is not None else "adjust"
        return Change(task, step, op, action, t_start, t_end)


@dataclass(frozen=True)
class Edited:
    """What `edit_corrections` made: the new file text, a line saying what changed, and the
    corrected sequence with its feasibility (an edit may leave it infeasible until the
    reviewer fixes the steps it depends on, e.g. the second half of a swap)."""

    path: Path
    text: str
    summary: str
    steps: list[Step]
    feasible: Feasibility
    task: TaskSpec
    renumbered: bool = False      # an insert or delete: later steps moved
    table_current: bool = True    # the actions table showed what the file gave before the change

    def numbered(self) -> list[str]:
        """The corrected sequence, one line per step with the number `pipeline correct` takes."""
        return [f"{k:3d}  {self.task.actions[s.action].name} ({s.t_start:.2f}-{s.t_end:.2f} s)"
                + ("  [corrected]" if s.corrected else "") for k, s in enumerate(self.steps)]

    @property
    def pending(self) -> str | None:
        """Why the corrected sequence is not feasible yet (None when it is)."""
        if self.feasible:
            return None
        f = self.feasible
        at = f"step {f.step} ('{self.task.actions[f.action].name}')" if f.action is not None else "the end"
        return f"at {at}: {f.reason}"


def origins(n_auto: int, entries: Sequence[Correction]) -> list[tuple[str, int]]:
    """Where each step of the corrected sequence comes from, in `apply_corrections` order:
    ("auto", j) for automatic step j (kept, replaced or adjusted), ("insert", i) for the
    entry at index i of the task's array. Deleted steps have none."""
    deleted = {e.step for e in entries if e.op == "delete"}
    inserts: dict[int, list[int]] = {}
    for entry in entries:
        if entry.op == "insert":
            inserts.setdefault(entry.step, []).append(entry.index)
    out: list[tuple[str, int]] = []
    for k in range(n_auto + 1):
        out += [("insert", i) for i in inserts.get(k, [])]
        if k < n_auto and k not in deleted:
            out.append(("auto", k))
    return out


def check_numbering(actions: pd.DataFrame, auto: Sequence[Step], entries: Sequence[Correction],
                    actions_file: Path, corrections_file: Path, segment_command: str) -> None:
    """Refuse when an actions table made from corrections.toml as it is numbers the steps
    otherwise than the file and the automatic segmentation give (the detections or the
    segmentation changed since): a step number typed from it would name another step."""
    layout = origins(len(auto), entries)
    edited = {e.step for e in entries if e.op != "insert"}
    rows = actions.sort_values("step", kind="stable")
    same = len(rows) == len(layout)
    for (kind, ref), row in zip(layout, rows.itertuples(index=False), strict=False):
        if not same:
            break
        if kind == "insert":
            same = bool(row.corrected)
            continue
        step = auto[ref]
        unchanged = (int(row.action_id) == step.action
                     and math.isclose(row.t_start, step.t_start, abs_tol=1e-6)
                     and math.isclose(row.t_end, step.t_end, abs_tol=1e-6))
        same = unchanged or (ref in edited and bool(row.corrected))
    if not same:
        raise InputError(actions_file, None, f"numbers the steps otherwise than {corrections_file} and "
                         f"the automatic segmentation give (the segmentation changed since): run "
                         f"`{segment_command}` first, then take the step number from the new table")


def edit_corrections(text: str | None, path: Path, study: Study, change: Change, auto: Sequence[Step],
                     timeline: Timeline, actions: pd.DataFrame, *, table_current: bool,
                     actions_file: Path, segment_command: str) -> Edited:
    """Apply a reviewer's change to the text of corrections.toml (None: no file yet).

    `auto` is the automatic segmentation (no corrections), `actions` the actions table as
    the reviewer sees it and `table_current` whether it was made from the file as it is;
    if not (a change since is not applied yet), steps are numbered as the file now gives
    them. Refuses (InputError, nothing to write) an unknown action, a step out of range, a
    changed step whose own preconditions are not met where it stands, and anything
    `parse_corrections` or `apply_corrections` refuse (the `was` guards included).
    """
    if change.task not in study.tasks:
        raise InputError(None, "--task", f"unknown task '{change.task}' (tasks: {', '.join(study.tasks)})")
    task = study.tasks[change.task]
    doc = _document(text, path)
    current = parse_corrections(doc.unwrap(), study, path)
    entries = current.for_task(task.key)
    if table_current:
        check_numbering(actions, auto, entries, actions_file, path, segment_command)
    layout = origins(len(auto), entries)
    limit = len(layout) if change.op == "insert" else len(layout) - 1
    if not 0 <= change.step <= limit:
        also = f"; with --insert, {len(layout)} appends" if change.op == "insert" else ""
        raise InputError(None, "--step", f"step {change.step} is out of range: the actions table of "
                         f"'{task.key}' has {len(layout)} steps (0..{len(layout) - 1}{also})")
    end = float(timeline.t[-1]) if timeline.n_frames else 0.0
    for flag, value in (("--t-start", change.t_start), ("--t-end", change.t_end)):
        if value is not None and value > end + 1e-9:
            raise InputError(None, flag, f"{value} s is after the end of the recording ({end:.3f} s)")
    name = None
    if change.action is not None:
        action = task.resolve_action(change.action)
        if action is None:
            names = ", ".join(f"'{a.name}'" for a in task.actions)
            raise InputError(None, "--action", f"unknown action {change.action!r} for task '{task.key}' "
                                               f"(actions: {names})")
        name = task.actions[action].name
    # the sequence as the file has it
    before = apply_corrections(auto, task, entries, path=path, timeline=timeline, check=False)
    origin, how = _apply(_entries(doc, task.key, path), change, layout, auto, task, name)
    new_text = tomlkit.dumps(doc)
    try:  # the file was valid before (checked above): what fails now is the change's doing
        new = parse_corrections(tomllib.loads(new_text), study, path)
        steps = apply_corrections(auto, task, new.for_task(task.key), path=path, timeline=timeline,
                                  check=False)
    except InputError as exc:
        field = (exc.where or "").rsplit(".", 1)[-1]
        option = {"t_start": "--t-start", "t_end": "--t-end", "action": "--action"}.get(field, "--step")
        raise InputError(None, option, f"{exc.message} ({path.name} is left as it was)") from None
    feasible = is_feasible(task, [s.action for s in steps])
    if (change.op in ("replace", "insert") and not feasible and feasible.step is not None
            and feasible.step <= change.step):
        raise InputError(None, "--action", f"'{name}' cannot be step {change.step} of '{task.key}': "
                                           f"{feasible.reason}")
    k = change.step
    if change.op == "insert":
        summary = f"'{task.key}': {_describe(steps[k], task)} inserted as step {k} ({origin}; {how})"
    elif change.op == "delete":
        summary = f"'{task.key}' step {k} ({origin}): {_describe(before[k], task)} deleted ({how})"
    else:
        summary = (f"'{task.key}' step {k} ({origin}): {_describe(before[k], task)} -> "
                   f"{_describe(steps[k], task)} ({how})")
    return Edited(path, new_text, summary, steps, feasible, task, change.op in ("insert", "delete"),
                  table_current)


HEADER = ("Corrections of the automatic segmentation (schemas/corrections.schema.json).",
          "Written by `pipeline correct`; hand-written entries and comments are kept.")


def _document(text: str | None, path: Path) -> tomlkit.TOMLDocument:
    if text is None:
        doc = tomlkit.document()
        for line in HEADER:
            doc.add(tomlkit.comment(line))
        doc.add(tomlkit.nl())
        return doc
    loads_toml(text, path)  # nesting tomlkit would recurse into is refused first, as bad input
    try:
        return tomlkit.parse(text)
    except tomlkit.exceptions.ParseError as exc:
        raise InputError(path, None, f"not valid TOML: {exc}") from None


def _entries(doc: tomlkit.TOMLDocument, key: str, path: Path) -> tomlkit.items.AoT:
    if key not in doc:
        doc.append(key, tomlkit.aot())
    array = doc[key]
    if not isinstance(array, tomlkit.items.AoT):
        raise InputError(path, key, f"written as an inline array: `pipeline correct` edits [[{key}]] "
                                    "tables (rewrite it so, or edit it by hand)")
    return array


def _entry_for(array: tomlkit.items.AoT, step: int) -> tomlkit.items.Table | None:
    """The replace/adjust/delete entry of an automatic step (at most one: parse_corrections)."""
    for table in array:
        if table.get("op", "") != "insert" and int(table["step"]) == step:
            return table
    return None


def _apply(array: tomlkit.items.AoT, change: Change, layout: list[tuple[str, int]], auto: Sequence[Step],
           task: TaskSpec, name: str | None) -> tuple[str, str]:
    """Edit the task's array of tables in place; returns where the step comes from and how
    the entry was made, in words."""
    times = {k: v for k, v in (("t_start", change.t_start), ("t_end", change.t_end)) if v is not None}
    k = change.step
    if change.op == "insert":
        if k == len(layout):
            step, at, where = len(auto), len(array), "at the end"
        elif layout[k][0] == "auto":  # after the inserts already before that step: they come first
            step, at, where = layout[k][1], len(array), f"before automatic step {layout[k][1]}"
        else:
            before = layout[k][1]
            step, at, where = int(array[before]["step"]), before, f"before the step inserted as {k}"
        table = tomlkit.table()
        table.update({"op": "insert", "step": step, "action": name, **times})
        table.add(tomlkit.nl())
        array.insert(at, table)
        return where, "new entry"
    kind, ref = layout[k]
    if kind == "insert":  # a step a correction inserted: edit (or drop) that entry itself
        table = array[ref]
        if change.op == "delete":
            del array[ref]
            return "an inserted step", "its insert entry removed"
        origin, how = "an inserted step", "merged into its insert entry"
    else:
        existing = _entry_for(array, ref)
        origin, how = f"automatic step {ref}", "merged with the earlier entry" if existing else "new entry"
        table = existing if existing is not None else tomlkit.table()
        if existing is None:
            table.add("step", ref)
        if change.op == "delete":
            for key in ("action", "t_start", "t_end"):
                if key in table:
                    del table[key]
            table["op"] = "delete"
        elif change.op == "replace" and table.get("op") == "adjust":
            table["op"] = "replace"
    if name is not None:
        table["action"] = name
    for key, value in times.items():
        table[key] = value
    if kind == "auto" and "was" not in table:
        table["was"] = task.actions[auto[ref].action].name  # the guard: what the segmentation had
    if kind == "auto" and _entry_for(array, ref) is None:
        table.add(tomlkit.nl())
        array.append(table)
    return origin, how


def _describe(step: Step, task: TaskSpec) -> str:
    return f"'{task.actions[step.action].name}' ({step.t_start:.2f}-{step.t_end:.2f} s)"
