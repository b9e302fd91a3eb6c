"""`pipeline correct`: a reviewer's change to one step, written into corrections.toml.

`edit_corrections` takes a step number as the actions table and the review show it
(after earlier corrections; while the file holds changes the table does not show yet,
as the sequence the file now gives), translates it to the automatic numbering of
`pipeline.segment.corrections`, merges with an earlier entry for the same step, and
keeps every hand-written entry and comment (tomlkit).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import tomlkit
import tomlkit.exceptions
import tomlkit.items

from pipeline.model.errors import InputError
from pipeline.model.study import Study, TaskSpec
from pipeline.model.tasks import Feasibility, is_feasible
from pipeline.model.tomlfile import loads_toml
from pipeline.segment.corrections import Correction, apply_corrections, parse_corrections
from pipeline.segment.decode import Step
from pipeline.segment.tracks import Timeline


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
