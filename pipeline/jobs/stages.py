"""Every stage declared once for `make` (pipeline/jobs/make.py): its unit, the catalog datasets
it reads and writes, its parameters (pipeline/jobs/keys.py), its up-to-date check and the call
into its stage package.

| stage    | unit      | reads (catalog)               | writes (catalog)                       |
|----------|-----------|-------------------------------|----------------------------------------|
| ingest   | recording | (the session's video)         | mcap                                   |
| detect   | recording | mcap                          | detect_quality, detections (+ mcap)    |
| segment  | recording | detections (detect_quality)   | quality, actions (+ mcap)              |
| transfer | session   | actions or the session's CSVs | features, the study tables (per session) |
| review   | session   | all of the above that exist   | review                                 |
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
from mcap.exceptions import McapError

from pipeline.detect import detect_recording, write_detections
from pipeline.ingest import ingest_recording, source_sha256
from pipeline.io.layout import ANNOTATIONS_TOPIC, DETECTIONS_TOPIC, SEGMENTS_TOPIC
from pipeline.io.mcap_rewrite import topics as mcap_topics
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.io.provenance import sha256_file
from pipeline.io.tables import read_provenance
from pipeline.jobs import catalog
from pipeline.jobs.catalog import FEATURES_TABLE, HYPERPARAMETERS, RECORDING, SESSION, STUDY_TABLES
from pipeline.jobs.demonstrations import join_session, transfer_sources
from pipeline.jobs.keys import (
    detect_parameters,
    ingest_key,
    ingest_parameters,
    matches,
    mcap_provenance,
    segment_parameters,
    transfer_parameters,
)
from pipeline.jobs.make import Context, Key, Made, Sources, Stage, base, declare
from pipeline.jobs.outcome import DONE, NO_VIDEO, UP_TO_DATE, Outcome
from pipeline.jobs.reproduce import study_frames
from pipeline.model.errors import InputError
from pipeline.model.session import Session
from pipeline.review import RecordingInputs, ReviewInputs, write_review
from pipeline.segment import (
    DETECTION_COLUMNS,
    Corrections,
    load_corrections,
    segment_recording,
    write_segmentation,
)
from pipeline.transfer import TransferTables, transfer_study

_MCAP_ERRORS = (InputError, OSError, ValueError, KeyError, McapError)  # an unreadable old output is redone


def _done(key: Key, stage: str, output: Path | None, detail: str | None = None, **more: Any) -> Outcome:
    return replace(base(stage, key), state=DONE, output=output, detail=detail, **more)


def _up_to_date(key: Key, stage: str, output: Path, **more: Any) -> Outcome:
    return replace(base(stage, key), state=UP_TO_DATE, output=output, **more)


def _inputs(sources: Sources) -> dict[str, str]:
    return {name: value[1] for name, value in sources.items() if isinstance(value, tuple)}


def _record_inputs(record: dict[str, Any]) -> dict[str, str]:
    return {name: entry["sha256"] for name, entry in record["inputs"].items()}


def is_current(target: Path, record: dict[str, Any], *, mcap: Path | None = None,
               topics_needed: tuple[str, ...] = ()) -> bool:
    """An output is current when its provenance names the same input digests and parameters
    (pipeline/jobs/keys.py), and the channels the stage adds to the recording's MCAP are
    there (`pipeline ingest --force` makes a new MCAP without them)."""
    if not target.is_file():
        return False
    try:
        made = read_provenance(target)
    except (OSError, pa.ArrowException, KeyError, json.JSONDecodeError):
        return False  # not Parquet, or without (readable) provenance: an old or foreign file is redone
    if not matches(made, _record_inputs(record), record["parameters"]):
        return False
    if mcap is None or not topics_needed:
        return True
    try:
        return set(topics_needed) <= mcap_topics(mcap)
    except _MCAP_ERRORS:
        return False


def _recording(key: Key) -> str:
    assert key.recording is not None
    return key.recording


def _progress(context: Context, label: str) -> Any:
    return context.progress(label) if context.progress else None


# ---------------------------------------------------------------- ingest


def _no_video(context: Context, key: Key) -> Outcome | None:
    recording = key.session.recordings[_recording(key)]
    if recording.video is not None:
        return None
    return replace(base("ingest", key), state=NO_VIDEO, output=recording.demonstration,
                   detail="hand-annotated demonstration")


def _video_sources(context: Context, key: Key) -> Sources:
    """source_sha256, once per file and run (two clips of one video share it)."""
    video = key.session.recordings[_recording(key)].video
    assert video is not None
    stat = video.stat()
    memo = (video.resolve(), stat.st_size, stat.st_mtime_ns)
    if memo not in context.memo:
        context.memo[memo] = source_sha256(video)
    return {"video": (video, context.memo[memo])}


def ingest_is_current(target: Path, record: dict[str, Any], salvage: bool) -> bool:
    """An MCAP made from the same video with the same parameters (and, unless salvaging now,
    not salvaged) needs no rework."""
    if not target.is_file():
        return False
    try:
        made = mcap_provenance(target)
        meta = read_recording_metadata(target)
    except _MCAP_ERRORS:
        return False
    return matches(made, _record_inputs(record), record["parameters"]) and (
        salvage or meta.get("salvaged") != "true")


def _ingest_current(context: Context, key: Key, record: dict[str, Any]) -> Outcome | None:
    target = catalog.path("mcap", context.out, key.session, key.recording)
    current = ingest_is_current(target, record, context.options.salvage)
    return _up_to_date(key, "ingest", target) if current else None


def _ingest(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
    session, task = key.session, _recording(key)
    recording = session.recordings[task]
    assert recording.video is not None
    target = catalog.path("mcap", context.out, session, task)
    result = ingest_recording(
        recording.video, target, participant=session.participant, task=task,
        start_time_ns=recording.start_time_ns, intrinsics=session.camera,
        image_fps=recording.fps or 30.0, salvage=context.options.salvage, clip=recording.clip,
        provenance=record, progress=_progress(context, f"{session.participant} {task}"))
    detail = (f"{result.frames} frames, {result.duration_s:.1f} s, {result.codec} "
              f"{result.width}x{result.height}, {result.mcap_bytes / 1e6:.1f} MB"
              + (f", transcoded ({result.transcode_reason})" if result.transcoded else ", remuxed")
              + "".join(f"; warning: {w}" for w in result.warnings))
    return _done(key, "ingest", target, detail)


INGEST = declare(Stage(
    "ingest", RECORDING, inputs=(), outputs=("mcap",),
    parameters=lambda c, k: ingest_parameters(k.session, _recording(k), k.session.recordings[_recording(k)]),
    sources=_video_sources, current=_ingest_current, run=_ingest, skip=_no_video,
    refuse_outputs=False,  # ingest_recording refuses them itself, after its up-to-date check
    sources_are_input=True))


# ---------------------------------------------------------------- detect


def _require_rig(context: Context, session: Session) -> None:
    context.require_study().require_rig()


def _detect_sources(context: Context, key: Key) -> Sources:
    mcap = catalog.path("mcap", context.out, key.session, key.recording)
    return {"recording": (mcap, ingest_key(mcap))}  # the MCAP gains channels: its video's key stands for it


def _detect_current(context: Context, key: Key, record: dict[str, Any]) -> Outcome | None:
    target = catalog.path("detections", context.out, key.session, key.recording)
    mcap = catalog.path("mcap", context.out, key.session, key.recording)
    if is_current(target, record, mcap=mcap, topics_needed=(DETECTIONS_TOPIC, ANNOTATIONS_TOPIC)):
        return _up_to_date(key, "detect", target)
    return None


def _damage_note(quality: dict[str, Any]) -> str:
    damage = quality.get("video_damage") or {}
    bad, concealed = damage.get("undecodable_frames", 0), damage.get("concealed_frames", 0)
    return (f"; video damage: {bad} undecodable, {concealed} concealed frame(s)"
            if bad or concealed else "")


def _detect(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
    session, task, out = key.session, _recording(key), context.out
    mcap = catalog.path("mcap", out, session, task)
    target = catalog.path("detections", out, session, task)
    study = context.require_study()
    result = detect_recording(mcap, study, task=task, participant=session.participant,
                              config=study.detector, workers=context.workers, runner=context.runner,
                              spill_dir=mcap.parent,  # chunk results on disk
                              progress=_progress(context, f"detect {session.participant} {task}"))
    try:
        catalog.write("detect_quality", result.quality, out, session, task)
        write_detections(mcap, result, target, provenance=record,  # the table the check reads: last
                         workers=context.workers)
    finally:
        result.close()
    accepted = result.quality["accepted"]
    return _done(key, "detect", target, f"{accepted} detections kept, "
                 f"{result.quality['detections'] - accepted} rejected, {len(result.homographies)} homography "
                 "segment(s)" + (" (camera bumped)" if len(result.homographies) > 1 else "")
                 + _damage_note(result.quality))


DETECT = declare(Stage(
    "detect", RECORDING, inputs=("mcap",), outputs=("mcap", "detect_quality", "detections"),
    parameters=lambda c, k: detect_parameters(c.require_study(), _recording(k)),
    sources=_detect_sources, current=_detect_current, run=_detect, prepare=_require_rig))


# ---------------------------------------------------------------- segment


def corrections(context: Context, session: Session) -> Corrections | None:
    """The session's corrections.toml, read once per run (bad: raised, the session's bad input)."""
    if ("corrections", session.root) not in context.memo:
        context.memo["corrections", session.root] = load_corrections(session.root, context.require_study())
    return context.memo["corrections", session.root]


def _segment_prepare(context: Context, session: Session) -> None:
    context.require_study().require_rig()
    corrections(context, session)


def _segment_sources(context: Context, key: Key) -> Sources:
    out, session, task = context.out, key.session, key.recording
    detections = catalog.path("detections", out, session, task)
    quality = catalog.path("detect_quality", out, session, task)
    mcap = catalog.path("mcap", out, session, task)
    sources: Sources = {"detections": (detections, sha256_file(detections))}
    if quality.is_file():
        sources["detect_quality"] = (quality, sha256_file(quality))
    if mcap.is_file():
        sources["recording"] = (mcap, ingest_key(mcap))  # an unreadable MCAP fails this recording
    found = corrections(context, session)
    if found:
        sources["corrections"] = (found.path, found.sha256)
    return sources


def _segment_parameters(context: Context, key: Key) -> dict[str, Any]:
    found = corrections(context, key.session)
    return segment_parameters(context.require_study(), _recording(key), found.sha256 if found else None)


def _segment_current(context: Context, key: Key, record: dict[str, Any]) -> Outcome | None:
    target = catalog.path("actions", context.out, key.session, key.recording)
    mcap = catalog.path("mcap", context.out, key.session, key.recording)
    if is_current(target, record, mcap=mcap if mcap.is_file() else None, topics_needed=(SEGMENTS_TOPIC,)):
        return _up_to_date(key, "segment", target,
                           report=catalog.read_or_none("quality", context.out, key.session, key.recording))
    return None


def _segment(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
    session, task, out = key.session, _recording(key), context.out
    mcap = catalog.path("mcap", out, session, task)
    target = catalog.path("actions", out, session, task)
    quality_path = catalog.path("quality", out, session, task)
    detect_quality, t0 = catalog.segment_context(out, session, task)
    detections = catalog.read_table("detections", out, session, task, columns=DETECTION_COLUMNS)
    seg = segment_recording(detections, context.require_study(), task=task, participant=session.participant,
                            corrections=corrections(context, session), detect_quality=detect_quality,
                            t0_ns=t0)
    write_segmentation(mcap if mcap.is_file() else None, seg, target, quality_path=quality_path,
                       provenance=record)
    flagged = int(seg.actions["flags"].map(len).gt(0).sum())
    return _done(key, "segment", target, f"{len(seg.actions)} steps, {flagged} flagged",
                 report=json.loads(quality_path.read_text()))


def _corrections_at_fault(context: Context, key: Key, exc: InputError) -> bool:
    """The lab's corrections file is bad input of the session, not a bad recording."""
    found = corrections(context, key.session)
    return found is not None and exc.file == str(found.path)


SEGMENT = declare(Stage(
    "segment", RECORDING, inputs=("detections",), outputs=("mcap", "quality", "actions"),
    parameters=_segment_parameters, sources=_segment_sources, current=_segment_current, run=_segment,
    prepare=_segment_prepare, fatal=_corrections_at_fault))


# ---------------------------------------------------------------- transfer


# In the order written: the last is what the up-to-date check reads (renamed last).
TRANSFER_OUTPUTS = (FEATURES_TABLE, *STUDY_TABLES[:-1], HYPERPARAMETERS, STUDY_TABLES[-1])


def transfer_label(context: Context) -> str:
    return f"{context.require_study().canonical_task}+{context.require_study().actual_task}"


def _transfer_current(context: Context, key: Key, record: dict[str, Any]) -> Outcome | None:
    out, session = context.out, key.session
    last = catalog.path(TRANSFER_OUTPUTS[-1], out, session)
    if not (catalog.path(FEATURES_TABLE, out, session).is_file() and is_current(last, record)):
        return None
    read = {name: pd.read_parquet(catalog.path(name, out, session))
            for name in ("weights", "predictions", "summary", "tests")}
    return _up_to_date(key, "transfer", catalog.participant_dir(out, session.participant),
                       subject=transfer_label(context), tables=TransferTables(participants=[], **read))


def _transfer(context: Context, key: Key, record: dict[str, Any]) -> Made:
    """Join the session's ratings and demonstrations, transfer: the features and the study
    tables' rows, which `make` writes (and removes an earlier run's hyperparameters)."""
    out, session, config = context.out, key.session, context.options.transfer
    joined = join_session(context.require_study(), session, out)
    tables = transfer_study(context.require_study(), joined, config)
    made = {FEATURES_TABLE: tables.features, **study_frames(joined, tables)}
    folder = catalog.participant_dir(out, session.participant)
    return Made(_done(key, "transfer", folder, f"{len(made)} tables", subject=transfer_label(context),
                      tables=tables), made)


TRANSFER = declare(Stage(
    "transfer", SESSION, inputs=(), outputs=TRANSFER_OUTPUTS,
    parameters=lambda c, k: transfer_parameters(c.require_study(), c.options.transfer.as_dict()),
    sources=lambda c, k: transfer_sources(c.require_study(), k.session, c.out),
    current=_transfer_current, run=_transfer))


# ---------------------------------------------------------------- review


def review_inputs(context: Context, session: Session) -> ReviewInputs:
    out = context.out
    recordings = {}
    for task in session.recordings:
        mcap = catalog.path("mcap", out, session, task)
        recordings[task] = RecordingInputs(
            task, mcap if mcap.is_file() else None, catalog.read_or_none("detections", out, session, task),
            catalog.read_or_none("actions", out, session, task))
    return ReviewInputs(context.require_study(), session.participant, recordings,
                        **{name: catalog.read_or_none(name, out, session) for name in catalog.REVIEW_TABLES})


def _review(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
    target = catalog.path("review", context.out, key.session)
    result = write_review(review_inputs(context, key.session), target)
    return _done(key, "review", result.path, "; ".join(result.warnings) or None,
                 warnings=tuple(result.warnings))


REVIEW = declare(Stage(
    "review", SESSION, inputs=(), outputs=("review",),
    parameters=lambda c, k: {}, sources=lambda c, k: {},
    current=lambda c, k, r: None,  # always rewritten: it shows whatever the tree holds now
    run=_review, refuse_outputs=False))  # write_review refuses them itself
