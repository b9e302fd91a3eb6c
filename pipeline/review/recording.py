"""Writing the review recordings: one `review.rrd` per participant and a `study.rrd`.

What they hold (entities, timelines, kinds) is described in `contents`; the video and tags
are logged by `video`, everything else by `panels`; the layout saved into the file is built
from what was logged (`blueprint`), so no view points at something the recording does not hold.
"""

from __future__ import annotations

import contextlib
import errno
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

import pandas as pd
import rerun as rr

from pipeline.io.atomic import atomic_path
from pipeline.review.blueprint import participant_blueprint, study_blueprint
from pipeline.review.contents import (
    APPLICATION_ID,
    DOCUMENT,
    STEP,
    VIDEO_TIME,
    Log,
    RecordingInputs,
    ReviewInputs,
    ReviewResult,
    is_empty,
    present_methods,
    role_of,
)
from pipeline.review.panels import (
    log_canonical_features,
    log_explanations,
    log_notes,
    log_predictions,
    log_ratings,
    log_segments,
    log_study_accuracy,
    log_study_weights,
    log_weights,
    weights_markdown,
)
from pipeline.review.video import log_tags, log_video

# --------------------------------------------------------------------------- public API


def write_review(inputs: ReviewInputs, out_rrd: Path) -> ReviewResult:
    """Write one participant's review recording atomically; missing parts become warnings.

    The layout saved with it is built from what was logged."""
    out_rrd = Path(out_rrd)
    warnings: list[str] = []
    samples: dict[str, int] = {}
    study = inputs.study
    with atomic_path(out_rrd) as tmp, _recording(inputs.participant, tmp) as rec:
        log = Log(rec)
        rec.send_recording_name(f"{study.name} · {inputs.participant} · review")
        _send_properties(rec, inputs)
        actions: dict[str, pd.DataFrame | None] = {"canonical": None, "actual": None}
        for task in sorted(set(inputs.recordings) - set(study.tasks)):
            warnings.append(f"recording for unknown task '{task}' ignored (tasks: {sorted(study.tasks)})")
        for task in (study.canonical_task, study.actual_task):
            role = role_of(study, task)
            recording = inputs.recordings.get(task)
            if recording is None:
                warnings.append(f"{role}: no recording for task '{task}' (video, tags and segments absent)")
                continue
            samples[task] = _log_recording(log, role, recording, warnings)
            actions[role] = recording.actions
        log_predictions(log, inputs, actions["actual"], warnings)
        log_weights(log, inputs, warnings)
        log_canonical_features(log, inputs, actions["canonical"], warnings)
        log_ratings(log, inputs, warnings)
        log_explanations(log, inputs, warnings)
        log_notes(log, inputs, warnings)
        rec.send_blueprint(participant_blueprint(log.contents, VIDEO_TIME), make_active=True,
                           make_default=True)
    return ReviewResult(out_rrd, tuple(warnings), samples, out_rrd.stat().st_size, log.contents)


def write_study_review(predictions: pd.DataFrame, weights: pd.DataFrame, out_rrd: Path) -> Path:
    """Write `study.rrd`: accuracy per step of every participant and method, and all weights."""
    out_rrd = Path(out_rrd)
    methods = present_methods(predictions["method"])
    weight_methods = present_methods(weights["method"])
    with atomic_path(out_rrd) as tmp, _recording("study", tmp) as rec:
        log = Log(rec)
        rec.send_recording_name("study · all participants")
        for method in methods:
            log_study_accuracy(log, method, predictions[predictions["method"] == method])
        for method in weight_methods:
            log_study_weights(log, method, weights[weights["method"] == method])
        log.log("/tables/weights", rr.TextDocument(weights_markdown(weights), media_type="text/markdown"),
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
            flush_written(rec, path)
        except RuntimeError:  # "File-writer thread shut down prematurely": a write failed
            _close_abandoned(rec)
            if not failed:  # else the block's own error is the one to report
                _raise_write_error(path)
        except BaseException:  # Ctrl-C while flushing: the writer is alive, close it
            rec.disconnect()
            raise
        else:
            rec.disconnect()


# Rerun 0.41's flush, and its disconnect, can wait forever once the file writer has died of an
# OS error (1 `review` in 60 under RLIMIT_FSIZE beside two busy loops) instead of raising.
# The flush is waited for in slices, and a file that stops growing for FLUSH_STALL_S while it
# waits counts as that death; the stream is then closed from a thread of its own.
FLUSH_SLICE_S = 1.0
FLUSH_STALL_S = 30.0
CLOSE_WAIT_S = 5.0
_ABANDONED: list[rr.RecordingStream] = []   # never collected here: its drop could wait too


def flush_written(rec: rr.RecordingStream, path: Path) -> None:
    """`rec.flush()` until everything logged is in `path`; RuntimeError when the writer stopped
    (Rerun's own error, or no byte written to `path` for FLUSH_STALL_S)."""
    size, since = -1, time.monotonic()
    while True:
        try:
            rec.flush(timeout_sec=FLUSH_SLICE_S)
            return
        except RuntimeError as exc:
            if "timed out" not in str(exc):
                raise
        now_size = path.stat().st_size if path.exists() else 0
        if now_size != size:
            size, since = now_size, time.monotonic()
        elif time.monotonic() - since > FLUSH_STALL_S:
            raise RuntimeError(f"Rerun's file writer wrote nothing to {path} for {FLUSH_STALL_S:.0f} s")


def _close_abandoned(rec: rr.RecordingStream) -> None:
    """Close a stream whose writer died; one that does not close in CLOSE_WAIT_S is left to
    its thread, and Rerun's at-exit shutdown, which would wait on it, is unregistered (every
    other recording here is flushed and closed by the code that wrote it)."""
    _ABANDONED.append(rec)
    closing = threading.Thread(target=rec.disconnect, name="rerun-disconnect", daemon=True)
    closing.start()
    closing.join(CLOSE_WAIT_S)
    if closing.is_alive():
        rr.unregister_shutdown()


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


def _send_properties(rec: rr.RecordingStream, inputs: ReviewInputs) -> None:
    study = inputs.study
    rec.send_property("participant", rr.AnyValues(
        participant=inputs.participant, study=study.name, canonical_task=study.canonical_task,
        actual_task=study.actual_task, study_sha256=study.sha256 or "unknown"))



# --------------------------------------------------------------------------- one recording


def _log_recording(log: Log, role: str, recording: RecordingInputs, warnings: list[str]) -> int:
    """Video, tags and segments of one task; returns the video samples logged."""
    video = None
    if recording.mcap is None or not Path(recording.mcap).exists():
        where = "" if recording.mcap is None else f" ({recording.mcap} not found)"
        warnings.append(f"{role}: no video MCAP{where}")
    else:
        video = log_video(log, f"/{role}/video", Path(recording.mcap))
    if is_empty(recording.detections):
        warnings.append(f"{role}: no detections (tag overlays absent)")
    else:
        log_tags(log, f"/{role}/video/tags", recording.detections, video, role, warnings)
    if is_empty(recording.actions):
        warnings.append(f"{role}: no actions (segments absent)")
    else:
        log_segments(log, role, recording.actions)
    return video.samples if video else 0

