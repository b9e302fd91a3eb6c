"""Tag detections -> the action sequence of one recording (the segment stage).

`segment_recording` is pure: detections in, a `Segmentation` out (actions
table rows, raw events, quality report). `write_segmentation` is the thin
writer: actions.parquet, the `/segments/actions` MCAP channel, quality JSON.

Events follow the rig contract (`[rig]` of study.toml, thresholds from the Rig):
- place O -> A: O rests in storage, leaves it, and comes to rest (a stillness of at
  least `still_min_s`) on the workbench within `place_radius_cm` of A. Span: leaving
  the storage rest .. the start of that stillness.
- tool T @ X: T stays within `tool_radius_cm` of X's last known position for at least
  `tool_dwell_s` (gaps up to `max_gap_s`). Span: the dwell.

Each event's start and end come with the interval the evidence leaves them (between the
last sighting that says "not yet" and the first that says "by now"); steps never overlap
(`check_steps` when the table is written), and a step whose times may be more than 0.5 s
off gets the flag `uncertain_time`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.io.atomic import write_text_atomic
from pipeline.io.layout import SEGMENTS_TOPIC
from pipeline.io.mcap_rewrite import json_channel, rewrite_mcap
from pipeline.io.tables import table_schema, to_arrow, write_table
from pipeline.model.errors import InputError
from pipeline.model.rig import Rig, RigTask
from pipeline.model.study import Study, TaskSpec
from pipeline.model.tasks import build_task_graph, is_feasible
from pipeline.segment.corrections import Corrections, apply_corrections
from pipeline.segment.decode import (
    Alignment,
    DecodeParams,
    Step,
    centre_times,
    decode,
    fill_inferred,
    flag_time,
    separate,
)
from pipeline.segment.events import Event, detect_events
from pipeline.segment.tracks import Timeline, Track, build_timeline, build_track

SEGMENT_SCHEMA = "action_segment"

REQUIRED_COLUMNS = ("frame", "t_ns", "tag_id", "table_x_cm", "table_y_cm", "accepted")


# what segmenting reads of detections.parquet: not the corners, the largest column in memory
DETECTION_COLUMNS = (*REQUIRED_COLUMNS, "reject_reason")


@dataclass(frozen=True)
class Segmentation:
    actions: pd.DataFrame  # the actions table rows
    events: list[Event]    # raw events before decoding
    quality: dict[str, Any]
    t0_ns: int = 0
    steps: tuple[Step, ...] = ()


def build_tracks(detections: pd.DataFrame, timeline: Timeline, tags: Sequence[int],
                 rig: Rig) -> dict[int, Track]:
    """One track per task tag from the accepted detections with table positions."""
    th = rig.thresholds
    ok = _usable(detections)
    frame = detections["frame"].to_numpy(np.int64)[ok]
    tag_id = detections["tag_id"].to_numpy(np.int64)[ok]
    xy = np.stack([detections["table_x_cm"].to_numpy(np.float64)[ok],
                   detections["table_y_cm"].to_numpy(np.float64)[ok]], axis=1)
    tracks = {}
    for tag in tags:
        mine = tag_id == tag
        tracks[int(tag)] = build_track(int(tag), frame[mine], xy[mine], timeline,
                                       still_speed_cm_s=th.still_speed_cm_s, still_min_s=th.still_min_s)
    return tracks


def _usable(detections: pd.DataFrame) -> np.ndarray:
    accepted = detections["accepted"].fillna(False).to_numpy(bool)
    x = pd.to_numeric(detections["table_x_cm"], errors="coerce").to_numpy(np.float64)
    y = pd.to_numeric(detections["table_y_cm"], errors="coerce").to_numpy(np.float64)
    return accepted & np.isfinite(x) & np.isfinite(y)


def steps_from_alignment(alignment: Alignment, events: Sequence[Event], timeline: Timeline,
                         *, params: DecodeParams) -> list[Step]:
    """Steps of the decoded sequence; inferred steps share the time between their neighbours.
    A time in a short interval moves to where it cannot be more than 0.5 s off (`centre_times`);
    steps never overlap (`separate`); times that may still be more than 0.5 s off are flagged."""
    steps: list[Step | None] = []
    for item in alignment.steps:
        if item.event is None:
            steps.append(None)
            continue
        event = events[item.event]
        tags = next((c.tags for c in event.candidates if c.action == item.action), event.tags)
        steps.append(Step(item.action, event.t_start, event.t_end, item.confidence,
                          ("changed",) if item.changed else (), tags, event.frame_start,
                          event.frame_end, False, item.event, event.start_bounds, event.end_bounds))
        steps[-1] = centre_times(steps[-1], timeline)
    kept = iter(separate([s for s in steps if s is not None], timeline))
    steps = [None if s is None else next(kept) for s in steps]
    actions = [s.action for s in alignment.steps]
    end_time = float(timeline.t[-1]) if timeline.n_frames else 0.0
    out = fill_inferred(steps, actions, timeline, t_begin=0.0, t_finish=end_time,
                        confidence=params.inferred_confidence)
    return [flag_time(_flag_low(s, params.low_confidence)) for s in out]


def _flag_low(step: Step, threshold: float) -> Step:
    if step.confidence < threshold and "low_confidence" not in step.flags:
        return replace(step, flags=(*step.flags, "low_confidence"))
    return step


def actions_frame(steps: Sequence[Step], task: TaskSpec, participant: str, *, t0_ns: int = 0) -> pd.DataFrame:
    """The actions table rows (columns exactly as schemas/arrow/actions.json); `t0_ns` is the
    recording's first MCAP log time, which the UTC times count from."""
    def utc(seconds: list[float]) -> pd.DatetimeIndex:
        ns = np.round(np.asarray(seconds, np.float64) * 1e9).astype(np.int64)
        return pd.to_datetime(np.int64(t0_ns) + ns, unit="ns", utc=True)

    rows = {
        "participant": [participant] * len(steps),
        "task": [task.key] * len(steps),
        "step": list(range(len(steps))),
        "action_id": [s.action for s in steps],
        "action": [task.actions[s.action].name for s in steps],
        "t_start": [float(s.t_start) for s in steps],
        "t_end": [float(s.t_end) for s in steps],
        "start_time": (start := utc([s.t_start for s in steps])),
        "end_time": (end := utc([s.t_end for s in steps])),
        "duration": end - start,
        **{name: [float(s.bounds()[i]) for s in steps] for i, name in enumerate(BOUND_COLUMNS)},
        "confidence": [float(s.confidence) for s in steps],
        "flags": [list(s.flags) for s in steps],
        "evidence_tags": [[int(x) for x in s.evidence_tags] for s in steps],
        "frame_start": [int(s.frame_start) for s in steps],
        "frame_end": [int(s.frame_end) for s in steps],
        "corrected": [bool(s.corrected) for s in steps],
    }
    frame = pd.DataFrame(rows, columns=table_schema("actions").names)
    return frame.astype({"step": "int64", "action_id": "int64", "frame_start": "int64",
                         "frame_end": "int64", "t_start": "float64", "t_end": "float64",
                         **dict.fromkeys(BOUND_COLUMNS, "float64"),
                         "confidence": "float64", "corrected": "bool"})


BOUND_COLUMNS = ("t_start_lo", "t_start_hi", "t_end_lo", "t_end_hi")


def check_steps(actions: pd.DataFrame) -> None:
    """The actions table's invariants: no step ends after the next one starts, and each time
    lies in its interval. A violation is a bug in segmenting (corrections that would make one
    are refused as bad input before), never a result to write."""
    rows = actions.sort_values("step", kind="stable")
    start, end = rows["t_start"].to_numpy(np.float64), rows["t_end"].to_numpy(np.float64)
    bad = np.flatnonzero(end[:-1] > start[1:] + 1e-9)
    if bad.size:
        k = int(rows["step"].iloc[bad[0]])
        raise AssertionError(f"steps {k} and {k + 1} overlap: step {k} ends at {end[bad[0]]:.3f} s, "
                             f"step {k + 1} starts at {start[bad[0] + 1]:.3f} s")
    lo_s, hi_s, lo_e, hi_e = (rows[c].to_numpy(np.float64) for c in BOUND_COLUMNS)
    outside = ~((lo_s <= start + 1e-9) & (start <= hi_s + 1e-9) & (lo_e <= end + 1e-9) & (end <= hi_e + 1e-9))
    if outside.any():
        k = int(rows["step"].iloc[int(np.flatnonzero(outside)[0])])
        raise AssertionError(f"step {k}: a time outside its interval")


def recording_timeline(detections: pd.DataFrame, t0_ns: int | None = None,
                       frame_times_ns: np.ndarray | None = None) -> Timeline:
    """The frame grid a segmentation (and its corrections) is timed on."""
    if frame_times_ns is not None and len(frame_times_ns):
        times = np.asarray(frame_times_ns, dtype=np.int64)
        return build_timeline(np.arange(times.size), times, t0_ns)
    return build_timeline(detections["frame"].to_numpy(np.int64),
                          detections["t_ns"].to_numpy(np.int64), t0_ns)


def segment_recording(detections: pd.DataFrame, study: Study, *, task: str, participant: str,
                      corrections: Corrections | None = None, detect_quality: dict | None = None,
                      t0_ns: int | None = None, params: DecodeParams | None = None,
                      frame_times_ns: np.ndarray | None = None) -> Segmentation:
    """Detections of one recording -> its feasible, corrected action sequence (pure).

    `frame_times_ns` (detect's `DetectResult.frame_times_ns`, one per video frame) gives the
    exact frame grid; without it, frames are those seen in the detections (gaps interpolated).
    """
    rig = study.require_rig()
    params = params or DecodeParams()
    spec = study.tasks[task]
    rig_task = rig.for_task(task)
    where = f"detections of {participant}/{task}"
    missing = [c for c in REQUIRED_COLUMNS if c not in detections.columns]
    if missing:
        raise InputError(None, where, f"missing column(s) {missing}")
    tag_ids = rig_task.tag_ids
    usable = _usable(detections) & detections["tag_id"].isin(tag_ids).to_numpy()
    if not usable.any():
        raise InputError(None, where, f"none of the task's tags {sorted(tag_ids)} was detected "
                                      "(wrong task, or no table homography?)")
    timeline = recording_timeline(detections, t0_ns, frame_times_ns)
    tracks = build_tracks(detections, timeline, tag_ids, rig)
    events = detect_events(tracks, timeline, rig, task_key=task)

    graph = build_task_graph(spec)
    end_time = float(timeline.t[-1])
    bounds = [0.0] + [x for e in events for x in (e.t_start, e.t_end)] + [end_time]
    gaps = [bounds[2 * i + 1] - bounds[2 * i] for i in range(len(events) + 1)]
    alignment = decode(graph, [[(c.action, c.confidence) for c in e.candidates] for e in events],
                       params, gaps_s=gaps)
    steps = steps_from_alignment(alignment, events, timeline, params=params)
    applied = 0
    if corrections is not None:
        entries = corrections.for_task(task)
        if entries:
            steps = apply_corrections(steps, spec, entries, path=corrections.path, timeline=timeline)
            applied = len(entries)
    feasible = is_feasible(spec, [s.action for s in steps])
    if not feasible:  # pragma: no cover - decoding and corrections both guarantee feasibility
        raise AssertionError(f"infeasible segmentation: {feasible.reason}")
    actions = actions_frame(steps, spec, participant, t0_ns=timeline.t0_ns)
    # every task of the study in its order, so each recording's file declares the same ENUM
    actions["task"] = pd.Categorical(actions.task, categories=list(study.tasks), ordered=True)
    quality = quality_report(detections, tracks, timeline, rig_task=rig_task, events=events,
                             alignment=alignment, steps=steps, spec=spec,
                             participant=participant, detect_quality=detect_quality,
                             corrections=corrections, applied=applied)
    return Segmentation(actions, events, quality, timeline.t0_ns, tuple(steps))


def quality_report(detections: pd.DataFrame, tracks: dict[int, Track], timeline: Timeline,
                   *, rig_task: RigTask, events: Sequence[Event], alignment: Alignment,
                   steps: Sequence[Step], spec: TaskSpec, participant: str,
                   detect_quality: dict | None, corrections: Corrections | None,
                   applied: int) -> dict[str, Any]:
    """A short JSON-able summary: tag visibility, detect's numbers, what decoding changed."""
    n = max(timeline.n_frames, 1)
    visibility = {str(tag): {"name": rig_task.name_of(tag), "frames_seen": track.n_observed,
                             "visible_fraction": round(track.n_observed / n, 4)}
                  for tag, track in sorted(tracks.items())}
    detect_quality = dict(detect_quality or {})
    rejected = detect_quality.get("rejected")
    if rejected is None and "reject_reason" in detections.columns:
        refused = detections.loc[~detections["accepted"].fillna(False).astype(bool), "reject_reason"]
        rejected = {str(k): int(v) for k, v in refused.fillna("unknown").value_counts().sort_index().items()}
    homography = _homography_summary(detect_quality)
    return {
        "participant": participant,
        "task": spec.key,
        "t0_ns": timeline.t0_ns,
        "frames": timeline.n_frames,
        "duration_s": round(float(timeline.t[-1]) if timeline.n_frames else 0.0, 3),
        "tag_visibility": visibility,
        "rejected_detections": rejected or {},
        "homography": homography,
        "events": len(events),
        "raw_sequence": [e.action for e in events],
        "raw_feasible": bool(is_feasible(spec, [e.action for e in events])),
        "decode_cost": round(alignment.cost, 4),
        "dropped_events": [{"event": i, "action_id": events[i].action,
                            "action": spec.actions[events[i].action].name,
                            "t_start": round(events[i].t_start, 3), "t_end": round(events[i].t_end, 3),
                            "confidence": round(events[i].confidence, 4),
                            "tags": list(events[i].tags)} for i in alignment.dropped],
        "corrections_file": str(corrections.path) if corrections is not None and applied else None,
        "corrections_applied": applied,
        "flagged_steps": [{"step": k, "action_id": s.action, "action": spec.actions[s.action].name,
                           "flags": list(s.flags), "confidence": round(s.confidence, 4)}
                          for k, s in enumerate(steps) if s.flags],
    }


def _homography_summary(detect_quality: dict[str, Any]) -> dict[str, Any] | None:
    """Detect's homography error (and bumps), without its per-segment detail."""
    value = detect_quality.get("homography")
    if isinstance(value, dict):
        return {k: value[k] for k in ("reprojection_error_px", "bumps") if k in value}
    flat = {k: v for k, v in sorted(detect_quality.items()) if "homography" in k}
    return flat or None


def format_quality(quality: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = [f"{quality['participant']}/{quality['task']}: {quality['events']} events -> "
             f"{quality['events'] - len(quality['dropped_events'])} kept, "
             f"{len(quality['dropped_events'])} dropped, {len(quality['flagged_steps'])} flagged step(s)"]
    hidden = [f"{v['name']} ({tag}) {v['visible_fraction']:.0%}"
              for tag, v in quality["tag_visibility"].items() if v["visible_fraction"] < 0.5]
    if hidden:
        lines.append("  mostly hidden tags: " + ", ".join(hidden))
    for s in quality["flagged_steps"]:
        flags = ", ".join(s["flags"])
        lines.append(f"  step {s['step']}: {s['action']} [{flags}] conf {s['confidence']:.2f}")
    return "\n".join(lines)


def segment_messages(seg: Segmentation) -> list[tuple[int, dict[str, Any]]]:
    """One `/segments/actions` message per step, logged at the step's end."""
    out = []
    for row in seg.actions.itertuples(index=False):
        message = {
            "participant": row.participant, "task": row.task, "step": int(row.step),
            "action_id": int(row.action_id), "action": row.action,
            "t_start": float(row.t_start), "t_end": float(row.t_end),
            "confidence": float(row.confidence), "flags": [str(f) for f in row.flags],
            "corrected": bool(row.corrected), "evidence_tags": [int(x) for x in row.evidence_tags],
            "frame_start": int(row.frame_start), "frame_end": int(row.frame_end),
        }
        out.append((seg.t0_ns + max(0, round(float(row.t_end) * 1e9)), message))
    return sorted(out, key=lambda m: (m[0], m[1]["step"]))


def write_segmentation(mcap_path: Path | None, seg: Segmentation, parquet_path: Path, *, quality_path: Path,
                       provenance: dict) -> None:
    """Quality JSON, the MCAP channel (if an MCAP is given), then actions.parquet (schema-checked
    first): the table the up-to-date check reads is committed last, after everything else of
    the stage is in place, so a failure on the way is redone by the next run."""
    to_arrow(seg.actions, "actions")
    check_steps(seg.actions)
    write_text_atomic(quality_path, json.dumps(seg.quality, indent=2, sort_keys=True, default=_jsonable)
                      + "\n")
    if mcap_path is not None:
        rewrite_mcap(mcap_path, add=[json_channel(SEGMENTS_TOPIC, SEGMENT_SCHEMA, segment_messages(seg))])
    write_table(seg.actions, "actions", parquet_path, provenance=provenance)


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
