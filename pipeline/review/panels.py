"""What a review recording shows beside the video: each task's segments, the predictions,
weights and canonical features of the transfer stage, the participant's ratings and
explanations, the notes; and the study-level accuracy and weights of `study.rrd`."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import rerun as rr

from pipeline.model.study import TaskSpec
from pipeline.review.contents import (
    BARS,
    CORRECTED_RGBA,
    DOCUMENT,
    END_RGBA,
    EXPECTED_METHODS,
    FLAGGED_RGBA,
    PLAIN_RGBA,
    SCALARS,
    STATE,
    STEP,
    TEXT_LOG,
    VALUES,
    VIDEO_TIME,
    Log,
    ReviewInputs,
    is_empty,
    present_methods,
    role_of,
    seconds_ns,
    video_time_column,
)
from pipeline.transfer import FEATURE_NAMES

# --------------------------------------------------------------------------- segments


def _flags(row: Any) -> list[str]:
    return [str(f) for f in (row.flags if row.flags is not None else [])]


def step_label(step: int, action: str, flags: list[str]) -> str:
    """A span's label: the step, its action and, when flagged, the flags (corrected included)."""
    return f"{step}: {action}" + (f" [{', '.join(flags)}]" if flags else "")


def log_segments(log: Log, role: str, actions: pd.DataFrame) -> None:
    """Each step as a span: log lines at start (WARN when flagged) and end, a StateChange
    lane labelled and coloured by its flags, confidence."""
    entity = f"/{role}/segments"
    steps = actions.sort_values("step", kind="stable").reset_index(drop=True)
    k = steps["step"].to_numpy(dtype=np.int64)
    start, end = seconds_ns(steps["t_start"]), seconds_ns(steps["t_end"])
    # Interleave start/end per step so a next step starting at this one's end wins the tie.
    times = np.stack([start, end], axis=1).reshape(-1)
    step_index = np.stack([k, k + 1], axis=1).reshape(-1)
    texts, levels, colors, states = [], [], [], []
    labels, label_colors = [], []
    for row in steps.itertuples(index=False):
        corrected = bool(row.corrected)
        flags = _flags(row)
        if corrected and "corrected" not in flags:
            flags.append("corrected")
        label = step_label(row.step, row.action, flags)
        note = _segment_note(row.confidence, flags, corrected)
        texts += [f"start step {row.step} · {row.action} (id {row.action_id}) · {note}",
                  f"end step {row.step} · {row.action}"]
        levels += ["WARN" if flags else "INFO", "INFO"]
        color = CORRECTED_RGBA if corrected else (FLAGGED_RGBA if flags else PLAIN_RGBA)
        colors += [color, END_RGBA]
        states += [label, ""]
        if flags:
            labels.append(label)
            label_colors.append(color)
    log.contents.flagged[role] = len(labels)
    indexes = [video_time_column(times), rr.TimeColumn(STEP, sequence=step_index)]
    log.columns(entity, indexes, rr.TextLog.columns(
        text=texts, level=levels, color=np.asarray(colors, dtype=np.uint32)), TEXT_LOG)
    log.columns(f"{entity}/action", indexes, rr.StateChange.columns(state=states), STATE)
    if labels:  # flagged spans stand out in the state lane too
        log.rec.log(f"{entity}/action", rr.StateConfiguration(
            values=labels, colors=np.asarray(label_colors, dtype=np.uint32)), static=True, strict=True)
    log.columns(f"{entity}/confidence", [video_time_column(start), rr.TimeColumn(STEP, sequence=k)],
                rr.Scalars.columns(scalars=steps["confidence"].to_numpy(float)), SCALARS)
    log.columns(f"{entity}/steps_done", [video_time_column(end), rr.TimeColumn(STEP, sequence=k + 1)],
                rr.Scalars.columns(scalars=(k + 1).astype(float)), SCALARS)


def _segment_note(confidence: float, flags: list[str], corrected: bool) -> str:
    parts = [f"confidence {float(confidence):.2f}"]
    if flags:
        parts.insert(0, "FLAGGED " + ", ".join(flags))
    if corrected:
        parts.append("corrected by a person")
    return " · ".join(parts)


# --------------------------------------------------------------------------- predictions


def _participant_rows(frame: pd.DataFrame | None, participant: str) -> pd.DataFrame | None:
    if frame is None or frame.empty:
        return None
    rows = frame[frame["participant"] == participant]
    return None if rows.empty else rows


def log_predictions(log: Log, inputs: ReviewInputs, actual_actions: pd.DataFrame | None,
                     warnings: list[str]) -> None:
    rows = _participant_rows(inputs.predictions, inputs.participant)
    if rows is None:
        warnings.append("predictions: none for this participant yet (Q-values and accuracy absent)")
        return
    task = inputs.study.actual
    starts = _step_times(actual_actions, "t_start")
    for method in present_methods([*EXPECTED_METHODS, *rows["method"]]):
        method_rows = rows[rows["method"] == method].sort_values("step", kind="stable")
        if method_rows.empty:
            warnings.append(f"predictions: no '{method}' rows")
            continue
        _log_method(log, f"/predictions/{method}", method_rows, task, starts)


def _step_times(actions: pd.DataFrame | None, column: str) -> dict[int, int]:
    """Step -> its start or end on video_time (ns), from a task's segmentation."""
    if is_empty(actions):
        return {}
    return dict(zip(actions["step"].astype(int), seconds_ns(actions[column]).tolist(), strict=True))


def _log_method(log: Log, entity: str, rows: pd.DataFrame, task: TaskSpec,
                starts: dict[int, int]) -> None:
    steps = rows["step"].to_numpy(dtype=np.int64)
    on_video = bool(starts) and all(int(s) in starts for s in steps)
    indexes = [rr.TimeColumn(STEP, sequence=steps)]
    if on_video:
        indexes.append(video_time_column([starts[int(s)] for s in steps]))
    predicted = [[int(a) for a in p] for p in rows["predicted_action_ids"]]
    true = rows["true_action_id"].to_numpy(dtype=np.int64)
    correct = [int(t) in p for t, p in zip(true, predicted, strict=True)]
    accuracy = rows["accuracy"].to_numpy(dtype=float)
    running = np.cumsum(accuracy) / np.arange(1, len(accuracy) + 1)
    log.columns(f"{entity}/accuracy", indexes, rr.Scalars.columns(scalars=running), SCALARS)
    log.columns(f"{entity}/row", indexes, rr.AnyValues.columns(
        true_action=true, true_action_name=[task.actions[t].name for t in true], predicted=predicted,
        correct=correct, accuracy=accuracy, running_accuracy=running), VALUES)
    log.columns(f"{entity}/log", indexes, rr.TextLog.columns(
        text=[_prediction_line(task, s, t, p, c, a, r)
              for s, t, p, c, a, r in zip(steps, true, predicted, correct, accuracy, running, strict=True)],
        level=["INFO" if c else "WARN" for c in correct]), TEXT_LOG)
    _log_q_values(log, f"{entity}/q_values", rows, steps, starts if on_video else {})


def _prediction_line(task: TaskSpec, step: int, true: int, predicted: list[int], correct: bool,
                     accuracy: float, running: float) -> str:
    names = ", ".join(f"{a} {task.actions[a].name}" for a in predicted)
    verdict = "correct" if correct else "wrong"
    return (f"step {step} · true {true} {task.actions[true].name} · predicted {{{names}}} · {verdict} "
            f"(accuracy {accuracy:.2f}, running {running:.2f})")


def _log_q_values(log: Log, entity: str, rows: pd.DataFrame, steps: np.ndarray,
                  starts: dict[int, int]) -> None:
    """Bars of the feasible actions only (abscissa = action id; each row's `q_values` is
    (n_actions,), non-finite where infeasible, or missing); the count varies by step,
    which send_columns cannot batch for BarChart, hence one log call per step (~20)."""
    for step, q in zip(steps, rows["q_values"], strict=True):
        if q is None or (isinstance(q, float) and np.isnan(q)):
            continue  # random_actions has no Q-values
        q = np.asarray(q, dtype=float)
        feasible = np.flatnonzero(np.isfinite(q))
        log.rec.set_time(STEP, sequence=int(step))
        if starts:
            log.rec.set_time(VIDEO_TIME, duration=np.timedelta64(starts[int(step)], "ns"))
        log.log(entity, rr.BarChart(q[feasible], abscissa=feasible.astype(np.float64)), BARS)
    log.rec.reset_time()


# --------------------------------------------------------------------------- weights, features


def log_weights(log: Log, inputs: ReviewInputs, warnings: list[str]) -> None:
    rows = _participant_rows(inputs.weights, inputs.participant)
    if rows is None:
        warnings.append("weights: none for this participant yet (weight bars absent)")
        return
    for row in rows.itertuples(index=False):
        for i, name in enumerate(FEATURE_NAMES):
            # One entity per feature: the bar chart's legend then names every bar.
            log.log(f"/weights/{row.method}/{name}",
                    rr.BarChart([float(getattr(row, name))], abscissa=[float(i)]), BARS, static=True)
    log.log("/weights/table", rr.TextDocument(weights_markdown(rows), media_type="text/markdown"),
            DOCUMENT, static=True, title="weights table")


def weights_markdown(weights: pd.DataFrame) -> str:
    header = "| participant | method | " + " | ".join(FEATURE_NAMES) + " | iterations | converged |"
    lines = [header, "|" + "---|" * (len(FEATURE_NAMES) + 4)]
    for row in weights.sort_values(["participant", "method"], kind="stable").itertuples(index=False):
        values = " | ".join(f"{getattr(row, n):.3f}" for n in FEATURE_NAMES)
        lines.append(f"| {row.participant} | {row.method} | {values} | {row.iterations} | {row.converged} |")
    return "\n".join(lines)


def log_canonical_features(log: Log, inputs: ReviewInputs, canonical_actions: pd.DataFrame | None,
                            warnings: list[str]) -> None:
    """The six features of each state the canonical demonstration visits (the transfer stage's
    `features` table), step by step and, when the canonical video is segmented, at each step's
    end on video_time; with the learned weights, the reward of each state."""
    study = inputs.study
    rows = _participant_rows(inputs.features, inputs.participant)
    rows = None if rows is None else rows[rows["task"] == study.canonical_task].sort_values("step")
    if is_empty(rows):
        warnings.append("canonical features: no `features` rows for this participant yet (absent)")
        return
    assert rows is not None
    phi = rows[list(FEATURE_NAMES)].to_numpy(dtype=float)
    steps = rows["step"].to_numpy(dtype=np.int64)
    indexes = [rr.TimeColumn(STEP, sequence=steps)]
    ends = _step_times(canonical_actions, "t_end")
    if ends and all(int(s) in ends for s in steps):
        indexes.append(video_time_column([ends[int(s)] for s in steps]))
    for i, name in enumerate(FEATURE_NAMES):
        log.columns(f"/canonical/features/{name}", indexes, rr.Scalars.columns(scalars=phi[:, i]), SCALARS)
    weights = _participant_rows(inputs.weights, inputs.participant)
    for row in [] if weights is None else weights.itertuples(index=False):
        w = np.array([getattr(row, n) for n in FEATURE_NAMES], dtype=float)
        log.columns(f"/canonical/features/reward/{row.method}", indexes,
                    rr.Scalars.columns(scalars=phi @ w), SCALARS)


# --------------------------------------------------------------------------- participant context


def log_ratings(log: Log, inputs: ReviewInputs, warnings: list[str]) -> None:
    rows = _participant_rows(inputs.ratings, inputs.participant)
    if rows is None:
        warnings.append("ratings: none for this participant (effort ratings absent)")
        return
    for task in (inputs.study.canonical_task, inputs.study.actual_task):
        role = role_of(inputs.study, task)
        task_rows = rows[rows["task"] == task].sort_values("action_id", kind="stable")
        if task_rows.empty:
            continue
        ids = task_rows["action_id"].to_numpy(dtype=float)
        # Grouped bars: the three kinds side by side around each action id.
        for offset, kind in zip((-0.25, 0.0, 0.25), ("physical", "mental", "familiarity"), strict=True):
            values = task_rows[kind].to_numpy(dtype=float, na_value=np.nan)
            if np.isnan(values).all():
                continue
            log.log(f"/participant/ratings/{role}/{kind}",
                    rr.BarChart(np.nan_to_num(values), abscissa=ids + offset, widths=np.full(len(ids), 0.25)),
                    BARS, static=True)
        log.log(f"/participant/ratings/{role}/table",
                rr.TextDocument(_ratings_markdown(task, task_rows), media_type="text/markdown"),
                DOCUMENT, static=True, title=f"ratings table: {role}")


def _ratings_markdown(task: str, rows: pd.DataFrame) -> str:
    lines = [f"### Effort ratings: {task}", "", "| id | action | physical | mental | familiarity |",
             "|---|---|---|---|---|"]
    for row in rows.itertuples(index=False):
        familiarity = "" if pd.isna(row.familiarity) else int(row.familiarity)
        lines.append(f"| {row.action_id} | {row.action} | {row.physical} | {row.mental} | {familiarity} |")
    return "\n".join(lines)


def log_explanations(log: Log, inputs: ReviewInputs, warnings: list[str]) -> None:
    """Every free-text answer in one document (a text-document view shows exactly one)."""
    rows = _participant_rows(inputs.explanations, inputs.participant)
    if rows is None:
        warnings.append("explanations: none for this participant (free-text answers absent)")
        return
    order = {inputs.study.canonical_task: 0, inputs.study.actual_task: 1}
    sections = []
    for task, task_rows in sorted(rows.groupby("task", sort=True), key=lambda g: order.get(str(g[0]), 2)):
        answers = "\n\n".join(f"**{r.question_id}** · {r.question}\n\n> {r.answer}"
                              for r in task_rows.itertuples(index=False))
        sections.append(f"### {task}\n\n{answers}")
    log.log("/participant/explanations",
            rr.TextDocument("## Explanations\n\n" + "\n\n".join(sections), media_type="text/markdown"),
            DOCUMENT, static=True, title="explanations")


def log_notes(log: Log, inputs: ReviewInputs, warnings: list[str]) -> None:
    """What this recording holds, and (when anything is) a list of what is absent."""
    study = inputs.study
    notes = (f"### {inputs.participant} · {study.name}\n\n"
             f"Canonical task `{study.canonical_task}` under `/canonical`, actual task "
             f"`{study.actual_task}` under `/actual`. Scrub `video_time` (seconds from each "
             "recording's first frame); `step` counts steps done. Green outlines: accepted tags; "
             "red: rejected. A step in [brackets] is flagged: `corrected` by a person (amber), or "
             "unsure (`inferred`, `changed`, `low_confidence`; yellow); the `flagged steps` log "
             "lists them.")
    log.log("/review/notes", rr.TextDocument(notes, media_type="text/markdown"), DOCUMENT, static=True,
            title="review notes")
    if warnings:
        missing = "### Absent from this review\n\n" + "\n".join(f"- {w}" for w in warnings)
        log.log("/review/missing", rr.TextDocument(missing, media_type="text/markdown"), DOCUMENT,
                static=True, title="absent")


# --------------------------------------------------------------------------- study level


def log_study_accuracy(log: Log, method: str, rows: pd.DataFrame) -> None:
    for participant, p_rows in rows.groupby("participant", sort=True):
        p_rows = p_rows.sort_values("step", kind="stable")
        log.columns(f"/accuracy/{method}/{participant}",
                    [rr.TimeColumn(STEP, sequence=p_rows["step"].to_numpy(dtype=np.int64))],
                    rr.Scalars.columns(scalars=p_rows["accuracy"].to_numpy(float)), SCALARS)
    mean = rows.groupby("step", sort=True)["accuracy"].mean()
    log.columns(f"/accuracy/{method}/mean",
                [rr.TimeColumn(STEP, sequence=mean.index.to_numpy(dtype=np.int64))],
                rr.Scalars.columns(scalars=mean.to_numpy(float)), SCALARS)


def log_study_weights(log: Log, method: str, rows: pd.DataFrame) -> None:
    """Grouped bars: participant i at x = i, its six features side by side, one entity each."""
    rows = rows.sort_values("participant", kind="stable")
    x = np.arange(len(rows), dtype=float)
    width = 1.0 / (len(FEATURE_NAMES) + 1)
    for i, name in enumerate(FEATURE_NAMES):
        log.log(f"/weights/{method}/{name}",
                rr.BarChart(rows[name].to_numpy(float), abscissa=x + i * width,
                            widths=np.full(len(rows), width)), BARS, static=True)
    key = ", ".join(f"{i}: {p}" for i, p in enumerate(rows["participant"]))
    log.log(f"/tables/participants/{method}", rr.TextDocument(f"x axis of the '{method}' weight bars: {key}"),
            DOCUMENT, static=True, title=f"x axis: {method}")
