"""What a review recording holds: one `review.rrd` per participant and a `study.rrd`.

Entity layout of a participant's recording (application id `assembly-study`, recording
id = participant):

    /{canonical,actual}/video              VideoStream: the MCAP's H.264 samples, as they are
    /{canonical,actual}/video/tags         LineStrips2D: tag outlines + id labels (rejected red)
    /{canonical,actual}/segments           TextLog at each step's start (WARN when flagged) and end
    /{canonical,actual}/segments/action    StateChange: the step's label (and flags) as a span
    /{canonical,actual}/segments/confidence, steps_done   Scalars
    /canonical/features/{feature}          Scalars: the canonical demonstration's features
    /canonical/features/reward/{method}    Scalars: its reward under the learned weights
    /predictions/{method}/q_values         BarChart: Q of every feasible action
    /predictions/{method}/accuracy         Scalars: running accuracy
    /predictions/{method}/row, log         AnyValues (true, predicted, correct) and TextLog
    /weights/{method}/{feature}            BarChart: one named bar per feature
    /weights/table                         TextDocument: the weights as a table
    /participant/ratings/{role}/{kind}     BarCharts per rating kind
    /participant/ratings/{role}/table      TextDocument: the ratings as a table
    /participant/explanations              TextDocument: every free-text answer
    /review/notes, /review/missing         TextDocuments: what is here, what is absent

Timelines: `video_time` (duration from each recording's first frame: the reference of
`actions.t_start`/`t_end`) is shared by both tasks, so one timeline drives every view
and the layout opens on it; each task keeps its own entity root. `frame` is the MCAP
frame index. `step` counts steps done: a step's start entry is at `step = k`, its end
at `k + 1`; predictions for step k sit at `step = k` and, when the actual task is
segmented, at that step's start on `video_time` too, so the Q-value bars follow the video.

Every entity logged is noted in a `Contents`, and the layout saved into the file is built
from it (`blueprint.py`), so no view points at something the recording does not hold.
The canonical features come from the transfer stage's `features` table; nothing here
recomputes the method.
"""

from __future__ import annotations

import contextlib
import errno
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import pandas as pd
import pyarrow as pa
import rerun as rr
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError

from pipeline.io.annexb import is_keyframe
from pipeline.io.atomic import atomic_path
from pipeline.io.layout import RERUN_APPLICATION_ID
from pipeline.io.mcap_video import iter_video_messages
from pipeline.model.errors import InputError
from pipeline.model.study import Study, TaskSpec
from pipeline.transfer import FEATURE_NAMES

APPLICATION_ID = RERUN_APPLICATION_ID  # what the output guard recognises as the pipeline's
VIDEO_TIME, FRAME, STEP = "video_time", "frame", "step"
# Display order; any other method present in the tables follows, by name. Every method
# present is shown, none is required beyond the paper's four (a missing one is reported).
METHODS = ("paper", "maxent", "random_actions", "random_weights", "oracle", "adaptive", "hindsight")
EXPECTED_METHODS = METHODS[:4]
ROLES = ("actual", "canonical")  # the actual task is the one predicted: it comes first
CODECS = {"h264": rr.VideoCodec.H264, "h265": rr.VideoCodec.H265}
ACCEPTED_RGBA = 0x20DC5AFF  # green
REJECTED_RGBA = 0xF03C3CFF  # red
CORRECTED_RGBA = 0xFFB020FF  # amber: a person edited this step
FLAGGED_RGBA = 0xF0C040FF   # yellow: the segmentation is unsure of this step
PLAIN_RGBA = 0xE0E0E0FF
END_RGBA = 0x909090FF
# Bounded chunks keep memory flat on long recordings and let the viewer load lazily.
VIDEO_CHUNK_BYTES = 8 * 1024 * 1024
VIDEO_CHUNK_SAMPLES = 600
TAG_CHUNK_FRAMES = 1800
_NS = 1_000_000_000

# The Arrow types of Rerun's VideoSample (bytes) and LineStrip2D (list of [x, y]) components,
# declared here: tests/test_review.py checks them against what the SDK's public API produces.
VIDEO_SAMPLE_TYPE = pa.list_(pa.field("item", pa.uint8(), nullable=False))
POINT2D_TYPE = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
LINE_STRIP2D_TYPE = pa.list_(pa.field("item", POINT2D_TYPE, nullable=False))

# Archetype kinds a `Contents` records (the names Rerun gives them in a chunk's columns).
VIDEO, LINES, TEXT_LOG, STATE = "VideoStream", "LineStrips2D", "TextLog", "StateChange"
SCALARS, BARS, DOCUMENT, VALUES = "Scalars", "BarChart", "TextDocument", "AnyValues"


def present_methods(values: Any) -> list[str]:
    """The distinct methods in `values`, in display order."""
    present = set(values)
    return [m for m in METHODS if m in present] + sorted(present - set(METHODS))


@dataclass(frozen=True)
class RecordingInputs:
    """One task's recording: its video MCAP and the stage outputs derived from it."""

    task: str
    mcap: Path | None
    detections: pd.DataFrame | None
    actions: pd.DataFrame | None


@dataclass(frozen=True)
class ReviewInputs:
    """Everything shown in one participant's review; any table may be missing (None)."""

    study: Study
    participant: str
    recordings: dict[str, RecordingInputs]  # task key -> recording
    predictions: pd.DataFrame | None = None
    weights: pd.DataFrame | None = None
    ratings: pd.DataFrame | None = None
    explanations: pd.DataFrame | None = None
    features: pd.DataFrame | None = None  # the transfer stage's `features` table


@dataclass
class Contents:
    """What a recording holds: entity path -> the archetype logged there, in logging order;
    `titles` names the documents; `flagged` counts flagged steps per role."""

    entities: dict[str, str] = field(default_factory=dict)
    titles: dict[str, str] = field(default_factory=dict)
    flagged: dict[str, int] = field(default_factory=dict)

    def add(self, path: str, kind: str, title: str | None = None) -> None:
        self.entities[path] = kind
        if title is not None:
            self.titles[path] = title

    def paths(self, kind: str, under: str = "/") -> list[str]:
        """Entities of `kind` at `under` or below it."""
        prefix = under.rstrip("/") + "/"
        return [p for p, k in self.entities.items() if k == kind and (p == under or p.startswith(prefix))]

    def methods(self, kind: str, root: str, leaf: str | None = None) -> list[str]:
        """The methods logged as `root/{method}/...` (only `root/{method}/{leaf}` when given),
        in display order: whatever the tables held, `oracle` and `adaptive` included."""
        prefix = root.rstrip("/") + "/"
        found = [p[len(prefix):].split("/") for p in self.paths(kind, root)]
        return present_methods(parts[0] for parts in found
                               if parts[0] and (leaf is None or parts[1:] == [leaf]))


@dataclass(frozen=True)
class ReviewResult:
    path: Path
    warnings: tuple[str, ...]
    video_samples: dict[str, int]  # task key -> samples logged
    bytes: int
    contents: Contents = field(default_factory=Contents, repr=False)


@dataclass
class _Video:
    """What the video pass learned: frame times (ns from the first frame)."""

    times_ns: np.ndarray
    samples: int


@dataclass
class _Batch:
    times: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    keys: list[bool] = field(default_factory=list)
    size: int = 0

    def add(self, t_ns: int, data: bytes, key: bool) -> None:
        self.times.append(t_ns)
        self.data.append(data)
        self.keys.append(key)
        self.size += len(data)

    @property
    def full(self) -> bool:
        return self.size >= VIDEO_CHUNK_BYTES or len(self.data) >= VIDEO_CHUNK_SAMPLES


class _Log:
    """A RecordingStream that notes every entity it writes into a `Contents`."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.contents = Contents()

    def log(self, entity: str, archetype: Any, kind: str, *, static: bool = False,
            title: str | None = None) -> None:
        self.rec.log(entity, archetype, static=static, strict=True)
        self.contents.add(entity, kind, title)

    def columns(self, entity: str, indexes: list[rr.TimeColumn], columns: Any, kind: str) -> None:
        self.rec.send_columns(entity, indexes=indexes, columns=columns, strict=True)
        self.contents.add(entity, kind)


# --------------------------------------------------------------------------- public API


def write_review(inputs: ReviewInputs, out_rrd: Path) -> ReviewResult:
    """Write one participant's review recording atomically; missing parts become warnings.

    The layout saved with it is built from what was logged."""
    from pipeline.review.blueprint import participant_blueprint

    out_rrd = Path(out_rrd)
    warnings: list[str] = []
    samples: dict[str, int] = {}
    study = inputs.study
    with atomic_path(out_rrd) as tmp, _recording(inputs.participant, tmp) as rec:
        log = _Log(rec)
        rec.send_recording_name(f"{study.name} · {inputs.participant} · review")
        _send_properties(rec, inputs)
        actions: dict[str, pd.DataFrame | None] = {"canonical": None, "actual": None}
        for task in sorted(set(inputs.recordings) - set(study.tasks)):
            warnings.append(f"recording for unknown task '{task}' ignored (tasks: {sorted(study.tasks)})")
        for task in (study.canonical_task, study.actual_task):
            role = _role(study, task)
            recording = inputs.recordings.get(task)
            if recording is None:
                warnings.append(f"{role}: no recording for task '{task}' (video, tags and segments absent)")
                continue
            samples[task] = _log_recording(log, role, recording, warnings)
            actions[role] = recording.actions
        _log_predictions(log, inputs, actions["actual"], warnings)
        _log_weights(log, inputs, warnings)
        _log_canonical_features(log, inputs, actions["canonical"], warnings)
        _log_ratings(log, inputs, warnings)
        _log_explanations(log, inputs, warnings)
        _log_notes(log, inputs, warnings)
        rec.send_blueprint(participant_blueprint(log.contents, VIDEO_TIME), make_active=True,
                           make_default=True)
    return ReviewResult(out_rrd, tuple(warnings), samples, out_rrd.stat().st_size, log.contents)


def write_study_review(predictions: pd.DataFrame, weights: pd.DataFrame, out_rrd: Path) -> Path:
    """Write `study.rrd`: accuracy per step of every participant and method, and all weights."""
    from pipeline.review.blueprint import study_blueprint

    out_rrd = Path(out_rrd)
    methods = present_methods(predictions["method"])
    weight_methods = present_methods(weights["method"])
    with atomic_path(out_rrd) as tmp, _recording("study", tmp) as rec:
        log = _Log(rec)
        rec.send_recording_name("study · all participants")
        for method in methods:
            _log_study_accuracy(log, method, predictions[predictions["method"] == method])
        for method in weight_methods:
            _log_study_weights(log, method, weights[weights["method"] == method])
        log.log("/tables/weights", rr.TextDocument(_weights_markdown(weights), media_type="text/markdown"),
                DOCUMENT, static=True, title="weights table")
        rec.send_blueprint(study_blueprint(log.contents, STEP), make_active=True, make_default=True)
    return out_rrd


# --------------------------------------------------------------------------- the stream


@contextlib.contextmanager
def _recording(recording_id: str, path: Path) -> Iterator[rr.RecordingStream]:
    """A RecordingStream saving to `path`, flushed and closed however the block ends."""
    # send_properties=False: the automatic start time is the wall clock, which would make
    # two runs on the same inputs differ; we send the name and our properties ourselves.
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)  # wall-clock again; only our own timelines go in the file
    rec.save(path)
    failed = False
    try:
        yield rec
    except BaseException:
        failed = True
        raise
    finally:
        try:
            rec.flush()
        except RuntimeError:  # "File-writer thread shut down prematurely": a write failed
            if not failed:  # else the block's own error is the one to report
                _raise_write_error(path)
        finally:
            rec.disconnect()


def _raise_write_error(path: Path) -> NoReturn:
    """Rerun's file writer only logs the OS error that stopped it: write to the file once more
    to meet that error as an OSError (disk full, file too large), which `atomic_path` reports
    as one line naming the output; an EIO if the write goes through after all."""
    try:
        with path.open("ab") as handle:
            handle.write(bytes(1 << 16))
            handle.flush()
            os.fsync(handle.fileno())
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    raise OSError(errno.EIO, "Rerun's file writer stopped", str(path))


def _role(study: Study, task: str) -> str:
    return "canonical" if task == study.canonical_task else "actual"


def _duration(ns: Any) -> rr.TimeColumn:
    return rr.TimeColumn(VIDEO_TIME, duration=np.asarray(ns, dtype=np.int64).astype("timedelta64[ns]"))


def _seconds_ns(seconds: Any) -> np.ndarray:
    return np.round(np.asarray(seconds, dtype=float) * _NS).astype(np.int64)


def _send_properties(rec: rr.RecordingStream, inputs: ReviewInputs) -> None:
    study = inputs.study
    rec.send_property("participant", rr.AnyValues(
        participant=inputs.participant, study=study.name, canonical_task=study.canonical_task,
        actual_task=study.actual_task, study_sha256=study.sha256 or "unknown"))


def _empty(frame: pd.DataFrame | None) -> bool:
    return frame is None or frame.empty


# --------------------------------------------------------------------------- one recording


def _log_recording(log: _Log, role: str, recording: RecordingInputs, warnings: list[str]) -> int:
    """Video, tags and segments of one task; returns the video samples logged."""
    video = None
    if recording.mcap is None or not Path(recording.mcap).exists():
        where = "" if recording.mcap is None else f" ({recording.mcap} not found)"
        warnings.append(f"{role}: no video MCAP{where}")
    else:
        video = _log_video(log, f"/{role}/video", Path(recording.mcap))
    if _empty(recording.detections):
        warnings.append(f"{role}: no detections (tag overlays absent)")
    else:
        _log_tags(log, f"/{role}/video/tags", recording.detections, video, role, warnings)
    if _empty(recording.actions):
        warnings.append(f"{role}: no actions (segments absent)")
    else:
        _log_segments(log, role, recording.actions)
    return video.samples if video else 0


def _video_messages(mcap: Path) -> Iterator[tuple[int, Any]]:
    """The MCAP's video messages; anything unreadable is the user's file, so InputError."""
    try:
        yield from iter_video_messages(mcap)
    except (McapError, DecodeError, struct.error, EOFError, ValueError, OSError) as exc:
        raise InputError(mcap, None, f"not a readable video MCAP ({type(exc).__name__}: {exc})") from None


def _log_video(log: _Log, entity: str, mcap: Path) -> _Video:
    """Log every video message as one VideoStream sample, in bounded send_columns batches."""
    times: list[int] = []
    batch = _Batch()
    codec = None
    t0 = 0
    for log_time, message in _video_messages(mcap):
        if codec is None:
            codec = _codec(message.format, mcap)
            log.log(entity, rr.VideoStream(codec=codec), VIDEO, static=True)
            t0 = log_time
        data = bytes(message.data)
        batch.add(log_time - t0, data, is_keyframe(data, message.format.lower() or "h264"))
        times.append(log_time - t0)
        if batch.full:
            _send_samples(log, entity, batch, len(times) - len(batch.data))
            batch = _Batch()
    if codec is None:
        raise InputError(mcap, None,
                         "no video messages (expected foxglove.CompressedVideo on /overhead/video)")
    if batch.data:
        _send_samples(log, entity, batch, len(times) - len(batch.data))
    return _Video(np.asarray(times, dtype=np.int64), len(times))


def _codec(name: str, mcap: Path) -> rr.VideoCodec:
    codec = CODECS.get(name.lower())
    if codec is None:
        raise InputError(mcap, "/overhead/video",
                         f"unsupported video format '{name}' (expected h264 or h265)")
    return codec


def _send_samples(log: _Log, entity: str, batch: _Batch, first_frame: int) -> None:
    # Build the Arrow list<uint8> directly from the bytes: no per-sample Python conversion.
    lengths = np.fromiter((len(d) for d in batch.data), dtype=np.int32, count=len(batch.data))
    offsets = np.concatenate(([0], np.cumsum(lengths, dtype=np.int32))).astype(np.int32)
    values = pa.array(np.frombuffer(b"".join(batch.data), dtype=np.uint8))
    samples = pa.ListArray.from_arrays(pa.array(offsets), values, type=VIDEO_SAMPLE_TYPE)
    frames = np.arange(first_frame, first_frame + len(batch.data))
    log.columns(entity, [_duration(batch.times), rr.TimeColumn(FRAME, sequence=frames)],
                rr.VideoStream.columns(sample=samples, is_keyframe=batch.keys), VIDEO)


# --------------------------------------------------------------------------- tags


def _log_tags(log: _Log, entity: str, detections: pd.DataFrame, video: _Video | None,
              role: str, warnings: list[str]) -> None:
    """One row per video frame (empty where nothing was seen, so stale outlines clear)."""
    det = detections.sort_values(["frame", "tag_id"], kind="stable")
    frames = det["frame"].to_numpy(dtype=np.int64)
    if video is not None:
        keep = (frames >= 0) & (frames < video.samples)
        if not keep.all():
            warnings.append(f"{role}: {int((~keep).sum())} detections name frames outside the video; dropped")
            det, frames = det[keep], frames[keep]
        frame_index = np.arange(video.samples)
        times = video.times_ns
    else:
        frame_index, first = np.unique(frames, return_index=True)
        t_ns = det["t_ns"].to_numpy(dtype=np.int64)
        times = t_ns[first] - t_ns.min()  # no MCAP: times relative to the first detection
    counts = np.bincount(np.searchsorted(frame_index, frames), minlength=len(frame_index))
    strips = _strips(det["corners"])
    accepted = det["accepted"].to_numpy(dtype=bool)
    colors = np.where(accepted, ACCEPTED_RGBA, REJECTED_RGBA).astype(np.uint32)
    labels = _tag_labels(det, accepted)
    log.log(entity, rr.LineStrips2D.from_fields(show_labels=True, radii=-1.5), LINES, static=True)
    ends = np.concatenate(([0], np.cumsum(counts)))
    for lo in range(0, len(frame_index), TAG_CHUNK_FRAMES):
        hi = min(lo + TAG_CHUNK_FRAMES, len(frame_index))
        a, b = int(ends[lo]), int(ends[hi])
        columns = rr.LineStrips2D.columns(strips=strips[a:b], colors=colors[a:b], labels=labels[a:b])
        indexes = [_duration(times[lo:hi]), rr.TimeColumn(FRAME, sequence=frame_index[lo:hi])]
        log.columns(entity, indexes, columns.partition(counts[lo:hi]), LINES)


def _strips(corners: pd.Series) -> pa.Array:
    """Closed 5-point outlines as Arrow list<[f32; 2]>, built in one piece."""
    xy = np.stack(corners.to_numpy()).astype(np.float32).reshape(-1, 4, 2)
    closed = np.concatenate([xy, xy[:, :1]], axis=1).reshape(-1)
    points = pa.FixedSizeListArray.from_arrays(pa.array(closed), type=POINT2D_TYPE)
    offsets = pa.array(np.arange(0, 5 * len(xy) + 1, 5, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, points, type=LINE_STRIP2D_TYPE)


def _tag_labels(det: pd.DataFrame, accepted: np.ndarray) -> pa.Array:
    ids = det["tag_id"].astype("int64").astype(str).to_numpy(dtype=object)
    reasons = det["reject_reason"].fillna("rejected").astype(str).to_numpy(dtype=object)
    labels = np.where(accepted, ids, ids + " ✗ " + reasons)
    return pa.array(labels.tolist(), type=pa.utf8())


# --------------------------------------------------------------------------- segments


def _flags(row: Any) -> list[str]:
    return [str(f) for f in (row.flags if row.flags is not None else [])]


def step_label(step: int, action: str, flags: list[str]) -> str:
    """A span's label: the step, its action and, when flagged, the flags (corrected included)."""
    return f"{step}: {action}" + (f" [{', '.join(flags)}]" if flags else "")


def _log_segments(log: _Log, role: str, actions: pd.DataFrame) -> None:
    """Each step as a span: log lines at start (WARN when flagged) and end, a StateChange
    lane labelled and coloured by its flags, confidence."""
    entity = f"/{role}/segments"
    steps = actions.sort_values("step", kind="stable").reset_index(drop=True)
    k = steps["step"].to_numpy(dtype=np.int64)
    start, end = _seconds_ns(steps["t_start"]), _seconds_ns(steps["t_end"])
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
    indexes = [_duration(times), rr.TimeColumn(STEP, sequence=step_index)]
    log.columns(entity, indexes, rr.TextLog.columns(
        text=texts, level=levels, color=np.asarray(colors, dtype=np.uint32)), TEXT_LOG)
    log.columns(f"{entity}/action", indexes, rr.StateChange.columns(state=states), STATE)
    if labels:  # flagged spans stand out in the state lane too
        log.rec.log(f"{entity}/action", rr.StateConfiguration(
            values=labels, colors=np.asarray(label_colors, dtype=np.uint32)), static=True, strict=True)
    log.columns(f"{entity}/confidence", [_duration(start), rr.TimeColumn(STEP, sequence=k)],
                rr.Scalars.columns(scalars=steps["confidence"].to_numpy(float)), SCALARS)
    log.columns(f"{entity}/steps_done", [_duration(end), rr.TimeColumn(STEP, sequence=k + 1)],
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


def _log_predictions(log: _Log, inputs: ReviewInputs, actual_actions: pd.DataFrame | None,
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
    if _empty(actions):
        return {}
    return dict(zip(actions["step"].astype(int), _seconds_ns(actions[column]).tolist(), strict=True))


def _log_method(log: _Log, entity: str, rows: pd.DataFrame, task: TaskSpec,
                starts: dict[int, int]) -> None:
    steps = rows["step"].to_numpy(dtype=np.int64)
    on_video = bool(starts) and all(int(s) in starts for s in steps)
    indexes = [rr.TimeColumn(STEP, sequence=steps)]
    if on_video:
        indexes.append(_duration([starts[int(s)] for s in steps]))
    predicted = [[int(a) for a in p] for p in rows["predicted"]]
    true = rows["true_action"].to_numpy(dtype=np.int64)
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


def _log_q_values(log: _Log, entity: str, rows: pd.DataFrame, steps: np.ndarray,
                  starts: dict[int, int]) -> None:
    """Bars of the feasible actions only (abscissa = action id); the count varies by step,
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


def _log_weights(log: _Log, inputs: ReviewInputs, warnings: list[str]) -> None:
    rows = _participant_rows(inputs.weights, inputs.participant)
    if rows is None:
        warnings.append("weights: none for this participant yet (weight bars absent)")
        return
    for row in rows.itertuples(index=False):
        for i, name in enumerate(FEATURE_NAMES):
            # One entity per feature: the bar chart's legend then names every bar.
            log.log(f"/weights/{row.method}/{name}",
                    rr.BarChart([float(getattr(row, name))], abscissa=[float(i)]), BARS, static=True)
    log.log("/weights/table", rr.TextDocument(_weights_markdown(rows), media_type="text/markdown"),
            DOCUMENT, static=True, title="weights table")


def _weights_markdown(weights: pd.DataFrame) -> str:
    header = "| participant | method | " + " | ".join(FEATURE_NAMES) + " | iterations | converged |"
    lines = [header, "|" + "---|" * (len(FEATURE_NAMES) + 4)]
    for row in weights.sort_values(["participant", "method"], kind="stable").itertuples(index=False):
        values = " | ".join(f"{getattr(row, n):.3f}" for n in FEATURE_NAMES)
        lines.append(f"| {row.participant} | {row.method} | {values} | {row.iterations} | {row.converged} |")
    return "\n".join(lines)


def _log_canonical_features(log: _Log, inputs: ReviewInputs, canonical_actions: pd.DataFrame | None,
                            warnings: list[str]) -> None:
    """The six features of each state the canonical demonstration visits (the transfer stage's
    `features` table), step by step and, when the canonical video is segmented, at each step's
    end on video_time; with the learned weights, the reward of each state."""
    study = inputs.study
    rows = _participant_rows(inputs.features, inputs.participant)
    rows = None if rows is None else rows[rows["task"] == study.canonical_task].sort_values("step")
    if _empty(rows):
        warnings.append("canonical features: no `features` rows for this participant yet (absent)")
        return
    assert rows is not None
    phi = rows[list(FEATURE_NAMES)].to_numpy(dtype=float)
    steps = rows["step"].to_numpy(dtype=np.int64)
    indexes = [rr.TimeColumn(STEP, sequence=steps)]
    ends = _step_times(canonical_actions, "t_end")
    if ends and all(int(s) in ends for s in steps):
        indexes.append(_duration([ends[int(s)] for s in steps]))
    for i, name in enumerate(FEATURE_NAMES):
        log.columns(f"/canonical/features/{name}", indexes, rr.Scalars.columns(scalars=phi[:, i]), SCALARS)
    weights = _participant_rows(inputs.weights, inputs.participant)
    for row in [] if weights is None else weights.itertuples(index=False):
        w = np.array([getattr(row, n) for n in FEATURE_NAMES], dtype=float)
        log.columns(f"/canonical/features/reward/{row.method}", indexes,
                    rr.Scalars.columns(scalars=phi @ w), SCALARS)


# --------------------------------------------------------------------------- participant context


def _log_ratings(log: _Log, inputs: ReviewInputs, warnings: list[str]) -> None:
    rows = _participant_rows(inputs.ratings, inputs.participant)
    if rows is None:
        warnings.append("ratings: none for this participant (effort ratings absent)")
        return
    for task in (inputs.study.canonical_task, inputs.study.actual_task):
        role = _role(inputs.study, task)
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


def _log_explanations(log: _Log, inputs: ReviewInputs, warnings: list[str]) -> None:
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


def _log_notes(log: _Log, inputs: ReviewInputs, warnings: list[str]) -> None:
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


def _log_study_accuracy(log: _Log, method: str, rows: pd.DataFrame) -> None:
    for participant, p_rows in rows.groupby("participant", sort=True):
        p_rows = p_rows.sort_values("step", kind="stable")
        log.columns(f"/accuracy/{method}/{participant}",
                    [rr.TimeColumn(STEP, sequence=p_rows["step"].to_numpy(dtype=np.int64))],
                    rr.Scalars.columns(scalars=p_rows["accuracy"].to_numpy(float)), SCALARS)
    mean = rows.groupby("step", sort=True)["accuracy"].mean()
    log.columns(f"/accuracy/{method}/mean",
                [rr.TimeColumn(STEP, sequence=mean.index.to_numpy(dtype=np.int64))],
                rr.Scalars.columns(scalars=mean.to_numpy(float)), SCALARS)


def _log_study_weights(log: _Log, method: str, rows: pd.DataFrame) -> None:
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
