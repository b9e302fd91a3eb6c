"""Rerun review recordings: one `review.rrd` per participant and a `study.rrd`.

Entity layout of a participant's recording (application id `assembly-study`, recording
id = participant):

    /{canonical,actual}/video              VideoStream: the MCAP's H.264 samples, as they are
    /{canonical,actual}/video/tags         LineStrips2D: tag outlines + id labels (rejected red)
    /{canonical,actual}/segments           TextLog at each step's start and end
    /{canonical,actual}/segments/action    StateChange: the step's label as a span
    /{canonical,actual}/segments/confidence, steps_done   Scalars
    /canonical/features/{feature}          Scalars: the canonical demonstration's features
    /canonical/features/reward/{method}    Scalars: its reward under the learned weights
    /predictions/{method}/q_values         BarChart: Q of every feasible action
    /predictions/{method}/accuracy         Scalars: running accuracy
    /predictions/{method}/row, log         AnyValues (true, predicted, correct) and TextLog
    /weights/{method}/{feature}            BarChart: one named bar per feature
    /participant/ratings/{role}/...        BarCharts per rating kind, Markdown table
    /participant/explanations/{role}       TextDocument: the free-text answers
    /review/notes, /review/missing         TextDocuments: what is here, what is absent

Timelines: `video_time` (duration from each recording's first frame: the reference of
`actions.t_start`/`t_end`) is shared by both tasks, so one timeline drives every view
and the layout opens on it; each task keeps its own entity root. `frame` is the MCAP
frame index. `step` counts steps done: a step's start entry is at `step = k`, its end
at `k + 1`; predictions for step k sit at `step = k` and, when the actual task is
segmented, at that step's start on `video_time` too, so the Q-value bars follow the video.

Rerun's SDK and CLI send anonymous usage data unless the environment variable `CI` is
set (or analytics are turned off with `rerun analytics disable`); this module leaves that
choice to the user: run `CI=1 pipeline ...` to opt out.
"""

from __future__ import annotations

import contextlib
import os
import queue
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import rerun as rr
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from rerun.components import LineStrip2DBatch, VideoSampleBatch

from pipeline.io.annexb import is_keyframe
from pipeline.io.atomic import atomic_path
from pipeline.io.mcap_video import iter_video_messages
from pipeline.model.errors import InputError
from pipeline.model.study import Study, TaskSpec
from pipeline.model.tasks import build_task_graph
from pipeline.review_blueprint import participant_blueprint, study_blueprint
from pipeline.transfer import FEATURE_NAMES, state_features

APPLICATION_ID = "assembly-study"
VIDEO_TIME, FRAME, STEP = "video_time", "frame", "step"
# Display order; any other method present in the tables follows, by name. Every method
# present is shown, none is required beyond the paper's four (a missing one is reported).
METHODS = ("paper", "maxent", "random_actions", "random_weights", "oracle", "adaptive", "hindsight")
EXPECTED_METHODS = METHODS[:4]

CODECS = {"h264": rr.VideoCodec.H264, "h265": rr.VideoCodec.H265}
ACCEPTED_RGBA = 0x20DC5AFF  # green
REJECTED_RGBA = 0xF03C3CFF  # red
CORRECTED_RGBA = 0xFFB020FF  # amber: a person edited this step
# Bounded chunks keep memory flat on long recordings and let the viewer load lazily.
VIDEO_CHUNK_BYTES = 8 * 1024 * 1024
VIDEO_CHUNK_SAMPLES = 600
TAG_CHUNK_FRAMES = 1800
_NS = 1_000_000_000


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
    demonstrations: pd.DataFrame | None = None


@dataclass(frozen=True)
class ReviewResult:
    path: Path
    warnings: tuple[str, ...]
    video_samples: dict[str, int]  # task key -> samples logged
    bytes: int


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


# --------------------------------------------------------------------------- public API


def write_review(inputs: ReviewInputs, out_rrd: Path) -> ReviewResult:
    """Write one participant's review recording atomically; missing parts become warnings."""
    out_rrd = Path(out_rrd)
    warnings: list[str] = []
    samples: dict[str, int] = {}
    study = inputs.study
    q_methods = _q_methods(inputs.predictions, inputs.participant)
    with atomic_path(out_rrd) as tmp, _recording(inputs.participant, tmp) as rec:
        rec.send_recording_name(f"{study.name} · {inputs.participant} · review")
        rec.send_blueprint(participant_blueprint(q_methods, VIDEO_TIME), make_active=True,
                           make_default=True)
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
            samples[task] = _log_recording(rec, role, recording, warnings)
            actions[role] = recording.actions
        _log_predictions(rec, inputs, actions["actual"], warnings)
        _log_weights(rec, inputs, warnings)
        _log_canonical_features(rec, inputs, actions["canonical"], warnings)
        _log_ratings(rec, inputs, warnings)
        _log_explanations(rec, inputs, warnings)
        _log_notes(rec, inputs, warnings)
    return ReviewResult(out_rrd, tuple(warnings), samples, out_rrd.stat().st_size)


def write_study_review(predictions: pd.DataFrame, weights: pd.DataFrame, out_rrd: Path) -> Path:
    """Write `study.rrd`: accuracy per step of every participant and method, and all weights."""
    out_rrd = Path(out_rrd)
    methods = present_methods(predictions["method"])
    weight_methods = present_methods(weights["method"])
    with atomic_path(out_rrd) as tmp, _recording("study", tmp) as rec:
        rec.send_recording_name("study · all participants")
        rec.send_blueprint(study_blueprint(methods, weight_methods, STEP), make_active=True,
                           make_default=True)
        for method in methods:
            _log_study_accuracy(rec, method, predictions[predictions["method"] == method])
        for method in weight_methods:
            _log_study_weights(rec, method, weights[weights["method"] == method])
        rec.log("/tables/weights", rr.TextDocument(_weights_markdown(weights), media_type="text/markdown"),
                static=True, strict=True)
    return out_rrd


# --------------------------------------------------------------------------- viewer helpers


def rerun_binary() -> str | None:
    """The `rerun` CLI beside this interpreter (same version as the SDK that wrote the file),
    else the one on PATH."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else shutil.which("rerun")


def has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_viewer(path: Path) -> str:
    """Spawn the native viewer on `path` if there is one and a display; else say how to open it."""
    binary = rerun_binary()
    if binary and has_display():
        process = subprocess.Popen([binary, str(path)], stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True)
        return f"opened {path} in the Rerun viewer (pid {process.pid})"
    from pipeline.report import hints  # the rerun beside this interpreter, not on PATH

    command = hints.command

    reason = "no display (DISPLAY/WAYLAND_DISPLAY unset)" if binary else "no `rerun` binary found"
    return (f"{reason}: open it with `{command('rerun', path, '--bind', '127.0.0.1')}` on a machine "
            f"with a display, or serve the web viewer with "
            f"`{command('rerun', '--serve-web', '--bind', '127.0.0.1', path)}` "
            "(set CI=1 to keep Rerun from sending usage data)")


@dataclass
class ServedViewer:
    """A web viewer serving one file on loopback; stop() it (or use it as a context manager)."""

    url: str
    process: subprocess.Popen[str]

    def stop(self, timeout: float = 5.0) -> None:
        """End the server's own process group (the `rerun` wrapper script and the viewer it runs)."""
        _signal_group(self.process, signal.SIGTERM)
        if not _wait_group(self.process, timeout):
            _signal_group(self.process, getattr(signal, "SIGKILL", signal.SIGTERM))
            _wait_group(self.process, timeout)

    def __enter__(self) -> ServedViewer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def serve(path: Path, *, web_port: int = 0, grpc_port: int = 0, timeout: float = 20.0,
          env: dict[str, str] | None = None) -> ServedViewer:
    """Serve `path` in the web viewer on 127.0.0.1 only; returns once the URL is known.

    Port 0 picks free ports. The caller owns the server: `stop()` it when done.
    """
    binary = rerun_binary()
    if binary is None:
        raise InputError(None, None, "no `rerun` binary found (install rerun-sdk)")
    if not Path(path).is_file():
        raise InputError(path, None, "recording not found")
    command = [binary, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
               "--port", str(grpc_port), str(path)]
    # A new session: the `rerun` on PATH may be a wrapper script that runs the real binary as a
    # child, so stop() must end the whole group, not just the wrapper.
    process = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=_drain, args=(process.stderr, lines), daemon=True).start()
    try:
        url = _wait_for_url(process, lines, timeout)
    except BaseException:
        ServedViewer("", process).stop()
        raise
    return ServedViewer(url, process)


def _signal_group(process: subprocess.Popen[str], sig: int) -> None:
    """Signal the group `serve` created for this server (its pid is the group id)."""
    if hasattr(os, "killpg"):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
    else:
        process.send_signal(sig)


def _wait_group(process: subprocess.Popen[str], timeout: float) -> bool:
    """Wait until the wrapper is reaped and no process of its group is left."""
    deadline = _now() + timeout
    while _now() < deadline:
        if process.poll() is not None and not _group_alive(process.pid):
            return True
        time.sleep(0.05)
    return False


def _group_alive(pgid: int) -> bool:
    if not hasattr(os, "killpg"):
        return False
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def _drain(stream: Any, lines: queue.Queue[str]) -> None:
    """Keep reading the server's log so its pipe never fills and blocks it."""
    for line in stream:
        lines.put(line)


def _wait_for_url(process: subprocess.Popen[str], lines: queue.Queue[str], timeout: float) -> str:
    marker = "connect at "
    seen: list[str] = []
    deadline = _now() + timeout
    while _now() < deadline:
        try:
            line = lines.get(timeout=0.2)
        except queue.Empty:
            if process.poll() is not None:
                break
            continue
        seen.append(line)
        if marker in line:
            return line.split(marker, 1)[1].split()[0]
    tail = "".join(seen[-5:]).strip()
    raise InputError(None, None, f"the Rerun web viewer did not start within {timeout:.0f} s: {tail}")


def _now() -> float:
    return time.monotonic()


# --------------------------------------------------------------------------- the stream


@contextlib.contextmanager
def _recording(recording_id: str, path: Path) -> Iterator[rr.RecordingStream]:
    """A RecordingStream saving to `path`, flushed and closed however the block ends."""
    # send_properties=False: the automatic start time is the wall clock, which would make
    # two runs on the same inputs differ; we send the name and our properties ourselves.
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id, send_properties=False)
    rec.set_log_time_enabled(False)  # wall-clock again; only our own timelines go in the file
    rec.save(path)
    try:
        yield rec
    finally:
        rec.flush()
        rec.disconnect()


def _role(study: Study, task: str) -> str:
    return "canonical" if task == study.canonical_task else "actual"


def _duration(ns: np.ndarray) -> rr.TimeColumn:
    return rr.TimeColumn(VIDEO_TIME, duration=np.asarray(ns, dtype=np.int64).astype("timedelta64[ns]"))


def _seconds_ns(seconds: Any) -> np.ndarray:
    return np.round(np.asarray(seconds, dtype=float) * _NS).astype(np.int64)


def _send_properties(rec: rr.RecordingStream, inputs: ReviewInputs) -> None:
    study = inputs.study
    rec.send_property("participant", rr.AnyValues(
        participant=inputs.participant, study=study.name, canonical_task=study.canonical_task,
        actual_task=study.actual_task, study_sha256=study.sha256 or "unknown"))


# --------------------------------------------------------------------------- one recording


def _log_recording(rec: rr.RecordingStream, role: str, recording: RecordingInputs,
                   warnings: list[str]) -> int:
    """Video, tags and segments of one task; returns the video samples logged."""
    video = None
    if recording.mcap is None or not Path(recording.mcap).exists():
        where = "" if recording.mcap is None else f" ({recording.mcap} not found)"
        warnings.append(f"{role}: no video MCAP{where}")
    else:
        video = _log_video(rec, f"/{role}/video", Path(recording.mcap))
    if _empty(recording.detections):
        warnings.append(f"{role}: no detections (tag overlays absent)")
    else:
        _log_tags(rec, f"/{role}/video/tags", recording.detections, video, role, warnings)
    if _empty(recording.actions):
        warnings.append(f"{role}: no actions (segments absent)")
    else:
        _log_segments(rec, f"/{role}/segments", recording.actions)
    return video.samples if video else 0


def _empty(frame: pd.DataFrame | None) -> bool:
    return frame is None or frame.empty


def _video_messages(mcap: Path) -> Iterator[tuple[int, Any]]:
    """The MCAP's video messages; anything unreadable is the user's file, so InputError."""
    try:
        yield from iter_video_messages(mcap)
    except (McapError, DecodeError, struct.error, EOFError, ValueError, OSError) as exc:
        raise InputError(mcap, None, f"not a readable video MCAP ({type(exc).__name__}: {exc})") from None


def _log_video(rec: rr.RecordingStream, entity: str, mcap: Path) -> _Video:
    """Log every video message as one VideoStream sample, in bounded send_columns batches."""
    times: list[int] = []
    batch = _Batch()
    codec = None
    t0 = 0
    for log_time, message in _video_messages(mcap):
        if codec is None:
            codec = _codec(message.format, mcap)
            rec.log(entity, rr.VideoStream(codec=codec), static=True, strict=True)
            t0 = log_time
        data = bytes(message.data)
        batch.add(log_time - t0, data, is_keyframe(data, message.format.lower() or "h264"))
        times.append(log_time - t0)
        if batch.full:
            _send_samples(rec, entity, batch, len(times) - len(batch.data))
            batch = _Batch()
    if codec is None:
        raise InputError(mcap, None,
                         "no video messages (expected foxglove.CompressedVideo on /overhead/video)")
    if batch.data:
        _send_samples(rec, entity, batch, len(times) - len(batch.data))
    return _Video(np.asarray(times, dtype=np.int64), len(times))


def _codec(name: str, mcap: Path) -> rr.VideoCodec:
    codec = CODECS.get(name.lower())
    if codec is None:
        raise InputError(mcap, "/overhead/video",
                         f"unsupported video format '{name}' (expected h264 or h265)")
    return codec


def _send_samples(rec: rr.RecordingStream, entity: str, batch: _Batch, first_frame: int) -> None:
    # Build the Arrow list<uint8> directly from the bytes: no per-sample Python conversion.
    lengths = np.fromiter((len(d) for d in batch.data), dtype=np.int32, count=len(batch.data))
    offsets = np.concatenate(([0], np.cumsum(lengths, dtype=np.int32))).astype(np.int32)
    values = pa.array(np.frombuffer(b"".join(batch.data), dtype=np.uint8))
    samples = pa.ListArray.from_arrays(pa.array(offsets), values, type=VideoSampleBatch._ARROW_DATATYPE)
    frames = np.arange(first_frame, first_frame + len(batch.data))
    rec.send_columns(entity, indexes=[_duration(batch.times), rr.TimeColumn(FRAME, sequence=frames)],
                     columns=rr.VideoStream.columns(sample=samples, is_keyframe=batch.keys), strict=True)


# --------------------------------------------------------------------------- tags


def _log_tags(rec: rr.RecordingStream, entity: str, detections: pd.DataFrame, video: _Video | None,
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
    rec.log(entity, rr.LineStrips2D.from_fields(show_labels=True, radii=-1.5), static=True, strict=True)
    ends = np.concatenate(([0], np.cumsum(counts)))
    for lo in range(0, len(frame_index), TAG_CHUNK_FRAMES):
        hi = min(lo + TAG_CHUNK_FRAMES, len(frame_index))
        a, b = int(ends[lo]), int(ends[hi])
        columns = rr.LineStrips2D.columns(strips=strips[a:b], colors=colors[a:b], labels=labels[a:b])
        indexes = [_duration(times[lo:hi]), rr.TimeColumn(FRAME, sequence=frame_index[lo:hi])]
        rec.send_columns(entity, indexes=indexes, columns=columns.partition(counts[lo:hi]), strict=True)


def _strips(corners: pd.Series) -> pa.Array:
    """Closed 5-point outlines as Arrow list<[f32; 2]>, built in one piece."""
    xy = np.stack(corners.to_numpy()).astype(np.float32).reshape(-1, 4, 2)
    closed = np.concatenate([xy, xy[:, :1]], axis=1).reshape(-1)
    point_type = LineStrip2DBatch._ARROW_DATATYPE.value_type
    points = pa.FixedSizeListArray.from_arrays(pa.array(closed), type=point_type)
    offsets = pa.array(np.arange(0, 5 * len(xy) + 1, 5, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, points, type=LineStrip2DBatch._ARROW_DATATYPE)


def _tag_labels(det: pd.DataFrame, accepted: np.ndarray) -> pa.Array:
    ids = det["tag_id"].astype("int64").astype(str).to_numpy(dtype=object)
    reasons = det["reject_reason"].fillna("rejected").astype(str).to_numpy(dtype=object)
    labels = np.where(accepted, ids, ids + " ✗ " + reasons)
    return pa.array(labels.tolist(), type=pa.utf8())


# --------------------------------------------------------------------------- segments


def _log_segments(rec: rr.RecordingStream, entity: str, actions: pd.DataFrame) -> None:
    """Each step as a span: log lines at start and end, a StateChange lane, confidence."""
    steps = actions.sort_values("step", kind="stable").reset_index(drop=True)
    k = steps["step"].to_numpy(dtype=np.int64)
    start, end = _seconds_ns(steps["t_start"]), _seconds_ns(steps["t_end"])
    # Interleave start/end per step so a next step starting at this one's end wins the tie.
    times = np.stack([start, end], axis=1).reshape(-1)
    step_index = np.stack([k, k + 1], axis=1).reshape(-1)
    texts, levels, colors, states = [], [], [], []
    for row in steps.itertuples(index=False):
        flags = [str(f) for f in (row.flags if row.flags is not None else [])]
        corrected = bool(row.corrected)
        note = _segment_note(row.confidence, flags, corrected)
        label = f"{row.step}: {row.action}" + (" ✎" if corrected else "")
        texts += [f"start step {row.step} · {row.action} (id {row.action_id}) · {note}",
                  f"end step {row.step} · {row.action}"]
        level = "WARN" if corrected or flags else "INFO"
        levels += [level, "INFO"]
        color = CORRECTED_RGBA if corrected else (0xE0E0E0FF if not flags else 0xF0C040FF)
        colors += [color, 0x909090FF]
        states += [label, ""]
    indexes = [_duration(times), rr.TimeColumn(STEP, sequence=step_index)]
    rec.send_columns(entity, indexes=indexes, strict=True, columns=rr.TextLog.columns(
        text=texts, level=levels, color=np.asarray(colors, dtype=np.uint32)))
    rec.send_columns(f"{entity}/action", indexes=indexes, strict=True,
                     columns=rr.StateChange.columns(state=states))
    rec.send_columns(f"{entity}/confidence", indexes=[_duration(start), rr.TimeColumn(STEP, sequence=k)],
                     columns=rr.Scalars.columns(scalars=steps["confidence"].to_numpy(float)), strict=True)
    rec.send_columns(f"{entity}/steps_done", indexes=[_duration(end), rr.TimeColumn(STEP, sequence=k + 1)],
                     columns=rr.Scalars.columns(scalars=(k + 1).astype(float)), strict=True)


def _segment_note(confidence: float, flags: list[str], corrected: bool) -> str:
    parts = [f"confidence {float(confidence):.2f}"]
    if flags:
        parts.append("flags: " + ", ".join(flags))
    if corrected:
        parts.append("corrected by a person")
    return " · ".join(parts)


# --------------------------------------------------------------------------- predictions


def _participant_rows(frame: pd.DataFrame | None, participant: str) -> pd.DataFrame | None:
    if frame is None or frame.empty:
        return None
    rows = frame[frame["participant"] == participant]
    return None if rows.empty else rows


def _q_methods(predictions: pd.DataFrame | None, participant: str) -> list[str]:
    rows = _participant_rows(predictions, participant)
    if rows is None:
        return []
    with_q = rows[rows["q_values"].notna()]
    return present_methods(with_q["method"])


def _log_predictions(rec: rr.RecordingStream, inputs: ReviewInputs, actual_actions: pd.DataFrame | None,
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
        _log_method(rec, f"/predictions/{method}", method_rows, task, starts)


def _step_times(actions: pd.DataFrame | None, column: str) -> dict[int, int]:
    """Step -> its start or end on video_time (ns), from a task's segmentation."""
    if _empty(actions):
        return {}
    return dict(zip(actions["step"].astype(int), _seconds_ns(actions[column]).tolist(), strict=True))


def _log_method(rec: rr.RecordingStream, entity: str, rows: pd.DataFrame, task: TaskSpec,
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
    rec.send_columns(f"{entity}/accuracy", indexes=indexes, strict=True,
                     columns=rr.Scalars.columns(scalars=running))
    rec.send_columns(f"{entity}/row", indexes=indexes, strict=True, columns=rr.AnyValues.columns(
        true_action=true, true_action_name=[task.actions[t].name for t in true], predicted=predicted,
        correct=correct, accuracy=accuracy, running_accuracy=running))
    rec.send_columns(f"{entity}/log", indexes=indexes, strict=True, columns=rr.TextLog.columns(
        text=[_prediction_line(task, s, t, p, c, a, r)
              for s, t, p, c, a, r in zip(steps, true, predicted, correct, accuracy, running, strict=True)],
        level=["INFO" if c else "WARN" for c in correct]))
    _log_q_values(rec, f"{entity}/q_values", rows, steps, starts if on_video else {})


def _prediction_line(task: TaskSpec, step: int, true: int, predicted: list[int], correct: bool,
                     accuracy: float, running: float) -> str:
    names = ", ".join(f"{a} {task.actions[a].name}" for a in predicted)
    verdict = "correct" if correct else "wrong"
    return (f"step {step} · true {true} {task.actions[true].name} · predicted {{{names}}} · {verdict} "
            f"(accuracy {accuracy:.2f}, running {running:.2f})")


def _log_q_values(rec: rr.RecordingStream, entity: str, rows: pd.DataFrame, steps: np.ndarray,
                  starts: dict[int, int]) -> None:
    """Bars of the feasible actions only (abscissa = action id); the count varies by step,
    which send_columns cannot batch for BarChart, hence one log call per step (~20)."""
    for step, q in zip(steps, rows["q_values"], strict=True):
        if q is None or (isinstance(q, float) and np.isnan(q)):
            continue  # random_actions has no Q-values
        q = np.asarray(q, dtype=float)
        feasible = np.flatnonzero(np.isfinite(q))
        rec.set_time(STEP, sequence=int(step))
        if starts:
            rec.set_time(VIDEO_TIME, duration=np.timedelta64(starts[int(step)], "ns"))
        rec.log(entity, rr.BarChart(q[feasible], abscissa=feasible.astype(np.float64)), strict=True)
    rec.reset_time()


# --------------------------------------------------------------------------- weights, features


def _log_weights(rec: rr.RecordingStream, inputs: ReviewInputs, warnings: list[str]) -> None:
    rows = _participant_rows(inputs.weights, inputs.participant)
    if rows is None:
        warnings.append("weights: none for this participant yet (weight bars absent)")
        return
    for row in rows.itertuples(index=False):
        for i, name in enumerate(FEATURE_NAMES):
            # One entity per feature: the bar chart's legend then names every bar.
            rec.log(f"/weights/{row.method}/{name}",
                    rr.BarChart([float(getattr(row, name))], abscissa=[float(i)]), static=True, strict=True)
    rec.log("/weights/table", rr.TextDocument(_weights_markdown(rows), media_type="text/markdown"),
            static=True, strict=True)


def _weights_markdown(weights: pd.DataFrame) -> str:
    header = "| participant | method | " + " | ".join(FEATURE_NAMES) + " | iterations | converged |"
    lines = [header, "|" + "---|" * (len(FEATURE_NAMES) + 4)]
    for row in weights.sort_values(["participant", "method"], kind="stable").itertuples(index=False):
        values = " | ".join(f"{getattr(row, n):.3f}" for n in FEATURE_NAMES)
        lines.append(f"| {row.participant} | {row.method} | {values} | {row.iterations} | {row.converged} |")
    return "\n".join(lines)


def _log_canonical_features(rec: rr.RecordingStream, inputs: ReviewInputs,
                            canonical_actions: pd.DataFrame | None, warnings: list[str]) -> None:
    """The six features of each state the canonical demonstration visits, step by step
    (and, when the canonical video is segmented, at each step's end on video_time)."""
    study = inputs.study
    demo = _participant_rows(inputs.demonstrations, inputs.participant)
    ratings = _participant_rows(inputs.ratings, inputs.participant)
    demo = None if demo is None else demo[demo["task"] == study.canonical_task].sort_values("step")
    ratings = None if ratings is None else ratings[ratings["task"] == study.canonical_task]
    if _empty(demo) or _empty(ratings):
        warnings.append("canonical features: need the canonical demonstration and ratings (absent)")
        return
    graph = build_task_graph(study.canonical)
    table = ratings.set_index("action_id").reindex(range(study.canonical.n_actions))
    if table[["physical", "mental"]].isna().any().any():
        warnings.append("canonical features: ratings incomplete (absent)")
        return
    try:
        path = graph.path(demo["action_id"].astype(int).tolist())
    except ValueError as exc:
        warnings.append(f"canonical features: demonstration infeasible ({exc}) (absent)")
        return
    phi = state_features(graph, table[["physical", "mental"]].to_numpy(float))[path[1:]]
    steps = demo["step"].to_numpy(dtype=np.int64)
    indexes = [rr.TimeColumn(STEP, sequence=steps)]
    ends = _step_times(canonical_actions, "t_end")
    if ends and all(int(s) in ends for s in steps):
        indexes.append(_duration([ends[int(s)] for s in steps]))
    for i, name in enumerate(FEATURE_NAMES):
        rec.send_columns(f"/canonical/features/{name}", indexes=indexes,
                         columns=rr.Scalars.columns(scalars=phi[:, i]), strict=True)
    weights = _participant_rows(inputs.weights, inputs.participant)
    for row in [] if weights is None else weights.itertuples(index=False):
        w = np.array([getattr(row, n) for n in FEATURE_NAMES], dtype=float)
        rec.send_columns(f"/canonical/features/reward/{row.method}", indexes=indexes,
                         columns=rr.Scalars.columns(scalars=phi @ w), strict=True)


# --------------------------------------------------------------------------- participant context


def _log_ratings(rec: rr.RecordingStream, inputs: ReviewInputs, warnings: list[str]) -> None:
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
            rec.log(f"/participant/ratings/{role}/{kind}",
                    rr.BarChart(np.nan_to_num(values), abscissa=ids + offset, widths=np.full(len(ids), 0.25)),
                    static=True, strict=True)
        rec.log(f"/participant/ratings/{role}/table",
                rr.TextDocument(_ratings_markdown(task, task_rows), media_type="text/markdown"),
                static=True, strict=True)


def _ratings_markdown(task: str, rows: pd.DataFrame) -> str:
    lines = [f"### Effort ratings: {task}", "", "| id | action | physical | mental | familiarity |",
             "|---|---|---|---|---|"]
    for row in rows.itertuples(index=False):
        familiarity = "" if pd.isna(row.familiarity) else int(row.familiarity)
        lines.append(f"| {row.action_id} | {row.action} | {row.physical} | {row.mental} | {familiarity} |")
    return "\n".join(lines)


def _log_explanations(rec: rr.RecordingStream, inputs: ReviewInputs, warnings: list[str]) -> None:
    rows = _participant_rows(inputs.explanations, inputs.participant)
    if rows is None:
        warnings.append("explanations: none for this participant (free-text answers absent)")
        return
    for task, task_rows in rows.groupby("task", sort=True):
        role = _role(inputs.study, str(task))
        text = "\n\n".join(f"**{r.question_id}** · {r.question}\n\n> {r.answer}"
                           for r in task_rows.itertuples(index=False))
        rec.log(f"/participant/explanations/{role}",
                rr.TextDocument(f"### Explanations: {task}\n\n{text}", media_type="text/markdown"),
                static=True, strict=True)


def _log_notes(rec: rr.RecordingStream, inputs: ReviewInputs, warnings: list[str]) -> None:
    """What this recording holds, and (when anything is) a list of what is absent."""
    study = inputs.study
    notes = (f"### {inputs.participant} · {study.name}\n\n"
             f"Canonical task `{study.canonical_task}` under `/canonical`, actual task "
             f"`{study.actual_task}` under `/actual`. Scrub `video_time` (seconds from each "
             "recording's first frame); `step` counts steps done. Green outlines: accepted tags; "
             "red: rejected. ✎ marks steps a person corrected.")
    rec.log("/review/notes", rr.TextDocument(notes, media_type="text/markdown"), static=True, strict=True)
    if warnings:
        missing = "### Absent from this review\n\n" + "\n".join(f"- {w}" for w in warnings)
        rec.log("/review/missing", rr.TextDocument(missing, media_type="text/markdown"), static=True,
                strict=True)


# --------------------------------------------------------------------------- study level


def _log_study_accuracy(rec: rr.RecordingStream, method: str, rows: pd.DataFrame) -> None:
    for participant, p_rows in rows.groupby("participant", sort=True):
        p_rows = p_rows.sort_values("step", kind="stable")
        rec.send_columns(f"/accuracy/{method}/{participant}",
                         indexes=[rr.TimeColumn(STEP, sequence=p_rows["step"].to_numpy(dtype=np.int64))],
                         columns=rr.Scalars.columns(scalars=p_rows["accuracy"].to_numpy(float)), strict=True)
    mean = rows.groupby("step", sort=True)["accuracy"].mean()
    rec.send_columns(f"/accuracy/{method}/mean",
                     indexes=[rr.TimeColumn(STEP, sequence=mean.index.to_numpy(dtype=np.int64))],
                     columns=rr.Scalars.columns(scalars=mean.to_numpy(float)), strict=True)


def _log_study_weights(rec: rr.RecordingStream, method: str, rows: pd.DataFrame) -> None:
    """Grouped bars: participant i at x = i, its six features side by side, one entity each."""
    rows = rows.sort_values("participant", kind="stable")
    x = np.arange(len(rows), dtype=float)
    width = 1.0 / (len(FEATURE_NAMES) + 1)
    for i, name in enumerate(FEATURE_NAMES):
        rec.log(f"/weights/{method}/{name}",
                rr.BarChart(rows[name].to_numpy(float), abscissa=x + i * width,
                            widths=np.full(len(rows), width)), static=True, strict=True)
    key = ", ".join(f"{i}: {p}" for i, p in enumerate(rows["participant"]))
    rec.log(f"/weights/{method}/participants", rr.TextDocument(f"x axis: {key}"), static=True, strict=True)
