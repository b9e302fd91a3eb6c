"""Per-session jobs: run the stages over every recording of a session, resumably.

Outputs go to `OUT/<participant>/<task>.<kind>`. A recording whose output
already exists and was made from the same source bytes with the same
parameters is skipped, so an interrupted `pipeline run` picks up where it
stopped.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.errors import InputError
from pipeline.io.atomic import write_text_atomic
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.io.provenance import provenance, sha256_file
from pipeline.io.tables import read_provenance, write_table
from pipeline.join import JoinedStudy
from pipeline.session import MANIFEST, Recording, Session
from pipeline.study import Study
from pipeline.transfer.stage import TransferConfig, TransferTables

Progress = Callable[[int, int | None], None]
ProgressFactory = Callable[[str], Progress]


@dataclass(frozen=True)
class RecordingOutcome:
    task: str
    output: Path | None
    status: str  # "written" | "up to date" | "no video" | "failed"
    detail: str = ""
    error: InputError | None = None
    stage: str = "ingest"


def recording_dir(out_dir: Path, session: Session) -> Path:
    return out_dir / session.participant


def mcap_path(out_dir: Path, session: Session, task: str) -> Path:
    return recording_dir(out_dir, session) / f"{task}.mcap"


def output_path(out_dir: Path, session: Session, task: str, kind: str) -> Path:
    """OUT/<participant>/<task>.<kind>, e.g. kind = "detections.parquet"."""
    return recording_dir(out_dir, session) / f"{task}.{kind}"


def ingest_is_current(target: Path, recording: Recording, salvage: bool) -> bool:
    """An MCAP from the same source bytes and start time needs no rework."""
    if not target.is_file() or recording.video is None:
        return False
    from pipeline.video.ingest import source_sha256

    try:
        meta = read_recording_metadata(target)
    except Exception:  # an unreadable old output is simply redone
        return False
    return (meta.get("source_sha256") == source_sha256(recording.video)
            and meta.get("start_time_ns") == str(recording.start_time_ns)
            and (salvage or meta.get("salvaged") != "true"))


def ingest_session(session: Session, out_dir: Path, *, salvage: bool = False, force: bool = False,
                   progress: ProgressFactory | None = None) -> list[RecordingOutcome]:
    """Ingest every video recording; a failing recording does not stop the others."""
    from pipeline.video.ingest import Intrinsics, ingest_recording

    outcomes = []
    for task, recording in session.recordings.items():
        if recording.video is None:
            outcomes.append(RecordingOutcome(task, recording.demonstration, "no video",
                                             "hand-annotated demonstration"))
            continue
        target = mcap_path(out_dir, session, task)
        if not force and ingest_is_current(target, recording, salvage):
            outcomes.append(RecordingOutcome(task, target, "up to date"))
            continue
        camera = session.camera
        try:
            result = ingest_recording(
                recording.video, target, participant=session.participant, task=task,
                start_time_ns=recording.start_time_ns,
                intrinsics=Intrinsics(camera.fx, camera.fy, camera.cx, camera.cy,
                                      camera.distortion, camera.distortion_model)
                if camera else None,
                image_fps=recording.fps or 30.0, salvage=salvage,
                progress=progress(f"{session.participant} {task}") if progress else None)
        except InputError as exc:
            outcomes.append(RecordingOutcome(task, None, "failed", str(exc), exc))
            continue
        detail = (f"{result.frames} frames, {result.duration_s:.1f} s, {result.codec} "
                  f"{result.width}x{result.height}, {result.mcap_bytes / 1e6:.1f} MB"
                  + (f", transcoded ({result.transcode_reason})" if result.transcoded else
                     ", remuxed")
                  + "".join(f"; warning: {w}" for w in result.warnings))
        outcomes.append(RecordingOutcome(task, target, "written", detail))
    return outcomes


# ---------------------------------------------------------------- detect and segment


def _require(path: Path, stage: str) -> Path:
    if not path.is_file():
        raise InputError(path, None, f"missing: run `pipeline {stage} SESSION` first")
    return path


def _is_current(target: Path, inputs: dict[str, str], parameters: dict[str, Any]) -> bool:
    """An output is current when its provenance names the same input digests and parameters."""
    if not target.is_file():
        return False
    try:
        record = read_provenance(target)
    except Exception:  # an old or foreign file is simply redone
        return False
    digests = {name: entry.get("sha256") for name, entry in record.get("inputs", {}).items()}
    return digests == inputs and record.get("parameters") == json.loads(json.dumps(parameters))


def _parameters(output: Path) -> dict[str, Any]:
    """The parameters an output's provenance records ({} for an old or foreign file)."""
    try:
        return dict(read_provenance(output).get("parameters", {}))
    except Exception:
        return {}


def _video_tasks(session: Session) -> list[str]:
    return [task for task, rec in session.recordings.items() if rec.video is not None]


def detect_session(study: Study, session: Session, out_dir: Path, *, force: bool = False,
                   workers: int = 2, progress: ProgressFactory | None = None) -> list[RecordingOutcome]:
    from pipeline.rig import load_rig
    from pipeline.video.detect import detect_recording, load_detector_config, write_detections

    rig, config = load_rig(study), load_detector_config(study)
    outcomes = []
    for task in _video_tasks(session):
        mcap = _require(mcap_path(out_dir, session, task), "ingest")
        source = read_recording_metadata(mcap).get("source_sha256", "")
        target = output_path(out_dir, session, task, "detections.parquet")
        parameters = config.as_dict()
        if not force and _is_current(target, {"recording": source}, parameters):
            outcomes.append(RecordingOutcome(task, target, "up to date", stage="detect"))
            continue
        result = detect_recording(mcap, study, rig, task, session.participant, config, workers=workers,
                                  progress=progress(f"detect {session.participant} {task}")
                                  if progress else None)
        record = provenance({"recording": (mcap, source)}, parameters, "detect")
        write_detections(mcap, result, target, record)
        write_text_atomic(output_path(out_dir, session, task, "detect.json"),
                          json.dumps(result.quality, indent=2, sort_keys=True, default=str) + "\n")
        accepted = int(result.detections["accepted"].sum())
        outcomes.append(RecordingOutcome(
            task, target, "written", f"{accepted} detections kept, "
            f"{len(result.detections) - accepted} rejected, {len(result.homographies)} homography "
            "segment(s)" + (" (camera bumped)" if len(result.homographies) > 1 else ""),
            stage="detect"))
    return outcomes


def _segment_context(out_dir: Path, session: Session, task: str) -> tuple[dict | None, int | None]:
    """What segmenting a recording needs besides its detections: detect's quality report and
    the recording's start time."""
    quality_file = output_path(out_dir, session, task, "detect.json")
    detect_quality = json.loads(quality_file.read_text()) if quality_file.is_file() else None
    mcap = mcap_path(out_dir, session, task)
    meta = read_recording_metadata(mcap) if mcap.is_file() else {}
    return detect_quality, int(meta["start_time_ns"]) if "start_time_ns" in meta else None


def segment_session(study: Study, session: Session, out_dir: Path, *,
                    force: bool = False) -> list[RecordingOutcome]:
    from pipeline.rig import load_rig
    from pipeline.video.corrections import load_corrections
    from pipeline.video.segment import segment_recording, write_segmentation

    rig = load_rig(study)
    corrections = load_corrections(session.root, study)
    outcomes = []
    for task in _video_tasks(session):
        mcap = mcap_path(out_dir, session, task)
        detections_file = _require(output_path(out_dir, session, task, "detections.parquet"), "detect")
        target = output_path(out_dir, session, task, "actions.parquet")
        inputs = {"detections": sha256_file(detections_file)}
        parameters = {"corrections_sha256": corrections.sha256 if corrections else None}
        if not force and _is_current(target, inputs, parameters):
            outcomes.append(RecordingOutcome(task, target, "up to date", stage="segment"))
            continue
        detect_quality, t0 = _segment_context(out_dir, session, task)
        seg = segment_recording(pd.read_parquet(detections_file), study, rig, task, session.participant,
                                corrections=corrections, detect_quality=detect_quality, t0_ns=t0)
        sources: dict[str, str | Path | tuple[str | Path, str]] = {
            "detections": (detections_file, inputs["detections"])}
        if corrections:
            sources["corrections"] = (corrections.path, corrections.sha256)
        write_segmentation(mcap if mcap.is_file() else None, seg, target,
                           output_path(out_dir, session, task, "quality.json"),
                           provenance(sources, parameters, "segment"))
        flagged = int(seg.actions["flags"].map(len).gt(0).sum())
        outcomes.append(RecordingOutcome(task, target, "written",
                                         f"{len(seg.actions)} steps, {flagged} flagged", stage="segment"))
    return outcomes


def correct_session(study: Study, session: Session, out_dir: Path, change: Any) -> Any:
    """`pipeline correct`: write one reviewer's change into the session's corrections.toml.

    Numbers steps as OUT/<P>/<task>.actions.parquet shows them and checks the change
    against the automatic segmentation of the same detections (re-derived here, without
    corrections). Writes only corrections.toml (atomically); returns the Edited."""
    from pipeline.rig import load_rig
    from pipeline.video.corrections import FILENAME, edit_corrections
    from pipeline.video.segment import recording_timeline, segment_recording

    if change.task not in study.tasks:
        raise InputError(None, "--task", f"unknown task '{change.task}' (tasks: {', '.join(study.tasks)})")
    recording = session.recordings.get(change.task)
    if recording is None:
        raise InputError(session.manifest, "recordings", f"no '{change.task}' recording in this session")
    if recording.video is None:
        raise InputError(recording.demonstration, None, "a hand-annotated demonstration: correct it in "
                         "that file (corrections.toml fixes segmentations of video)")
    detections_file = _require(output_path(out_dir, session, change.task, "detections.parquet"), "detect")
    actions_file = _require(output_path(out_dir, session, change.task, "actions.parquet"), "segment")
    detections = pd.read_parquet(detections_file)
    detect_quality, t0 = _segment_context(out_dir, session, change.task)
    auto = segment_recording(detections, study, load_rig(study), change.task, session.participant,
                             detect_quality=detect_quality, t0_ns=t0)
    path = session.root / FILENAME
    try:
        data = path.read_bytes() if path.is_file() else None
        text = data.decode("utf-8") if data is not None else None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"cannot read corrections ({exc})") from None
    # The table shows the file as it is when it was segmented with these very bytes.
    made_with = _parameters(actions_file).get("corrections_sha256")
    current = made_with == (hashlib.sha256(data).hexdigest() if data is not None else None)
    edited = edit_corrections(text, path, study, change, auto.steps, recording_timeline(detections, t0),
                              pd.read_parquet(actions_file), table_current=current, actions_file=actions_file,
                              segment_command=f"pipeline segment {session.root} --out {out_dir}")
    try:
        write_text_atomic(path, edited.text)
    except OSError as exc:
        raise InputError(path, None, f"cannot write corrections ({exc.strerror or exc})") from None
    return edited


# ---------------------------------------------------------------- join, transfer, review


def session_demonstrations(study: Study, session: Session, out_dir: Path) -> list[pd.DataFrame]:
    """Both tasks' demonstrations: segmented from video, or hand-annotated CSVs."""
    from pipeline.demonstrations import COLUMNS, read_session_demonstration

    frames = []
    for task in (study.canonical_task, study.actual_task):
        recording = session.recordings.get(task)
        if recording is None:
            raise InputError(session.manifest, f"recordings.{task}",
                             "missing: the transfer needs a recording of both tasks")
        if recording.demonstration is not None:
            frames.append(read_session_demonstration(recording.demonstration, study.tasks[task],
                                                     session.participant))
            continue
        actions = pd.read_parquet(_require(output_path(out_dir, session, task, "actions.parquet"),
                                           "segment"))
        frames.append(actions.assign(source="video")[COLUMNS])
    return frames


def join_session(study: Study, session: Session, out_dir: Path) -> JoinedStudy:
    from pipeline.join import join
    from pipeline.questionnaire import Questionnaire, read_questionnaire

    assert session.questionnaire is not None
    full = read_questionnaire(session.questionnaire, study)
    if session.participant not in full.participants:
        raise InputError(session.questionnaire, f"participant {session.participant}",
                         f"not in the export (it has {', '.join(full.participants) or 'no one'})")
    mine = Questionnaire(
        (session.participant,), full.ratings[full.ratings.participant == session.participant],
        full.explanations[full.explanations.participant == session.participant], full.source)
    return join(study, mine, session_demonstrations(study, session, out_dir))


def transfer_session(study: Study, session: Session, out_dir: Path,
                     config: TransferConfig) -> TransferTables:
    """Join the session's ratings and demonstrations, transfer, write the study tables' rows."""
    from pipeline.reproduce import write_study_tables
    from pipeline.transfer.stage import transfer_study

    joined = join_session(study, session, out_dir)
    tables = transfer_study(study, joined, config)
    assert session.questionnaire is not None
    sources: dict[str, str | Path | tuple[str | Path, str]] = {"questionnaire": session.questionnaire,
                                                               "session": session.manifest}
    for task in (study.canonical_task, study.actual_task):
        rec = session.recordings[task]
        sources[f"{task}_demonstration"] = rec.demonstration or output_path(
            out_dir, session, task, "actions.parquet")
    record = provenance(sources, config.as_dict(), "transfer")
    write_study_tables(recording_dir(out_dir, session), joined, tables, record)
    write_table(tables.features, "features", recording_dir(out_dir, session) / "features.parquet", record)
    return tables


def _table_or_none(path: Path) -> pd.DataFrame | None:
    return pd.read_parquet(path) if path.is_file() else None


def review_inputs(study: Study, session: Session, out_dir: Path) -> Any:
    from pipeline.review import RecordingInputs, ReviewInputs

    folder = recording_dir(out_dir, session)
    recordings = {}
    for task in session.recordings:
        mcap = mcap_path(out_dir, session, task)
        recordings[task] = RecordingInputs(
            task, mcap if mcap.is_file() else None,
            _table_or_none(output_path(out_dir, session, task, "detections.parquet")),
            _table_or_none(output_path(out_dir, session, task, "actions.parquet")))
    return ReviewInputs(study, session.participant, recordings,
                        **{name: _table_or_none(folder / f"{name}.parquet") for name in REVIEW_TABLES})


REVIEW_TABLES = ("predictions", "weights", "ratings", "explanations", "features")


def review_path(out_dir: Path, session: Session) -> Path:
    return recording_dir(out_dir, session) / "review.rrd"


def review_sources(out_dir: Path, session: Session) -> list[Path]:
    """The files a session's review.rrd is made from (those that exist or may)."""
    folder = recording_dir(out_dir, session)
    per_task = [output_path(out_dir, session, task, kind) for task in session.recordings
                for kind in ("mcap", "detections.parquet", "actions.parquet")]
    return per_task + [folder / f"{name}.parquet" for name in REVIEW_TABLES]


def review_session(study: Study, session: Session, out_dir: Path) -> Any:
    from pipeline.review import write_review

    return write_review(review_inputs(study, session, out_dir), review_path(out_dir, session))


# ---------------------------------------------------------------- the study


STUDY_TABLES = ("ratings", "explanations", "demonstrations", "weights", "predictions")


def session_folders(sessions_dir: Path) -> list[Path]:
    """Every folder below `sessions_dir` (one level) that holds a session manifest."""
    return sorted(p.parent for p in Path(sessions_dir).glob(f"*/{MANIFEST}"))


def collect_study_tables(out_dir: Path, participants: list[str],
                         methods: tuple[str, ...]) -> dict[str, pd.DataFrame]:
    """Concatenate the participants' tables and recompute summary and tests over them all."""
    from pipeline.transfer.stage import summarise_predictions

    tables = {name: pd.concat([pd.read_parquet(out_dir / p / f"{name}.parquet") for p in participants],
                              ignore_index=True) for name in STUDY_TABLES}
    tables["summary"], tables["tests"] = summarise_predictions(tables["predictions"], methods)
    return tables


def write_study_outputs(out_dir: Path, participants: list[str], sessions: list[Path],
                        config: TransferConfig) -> tuple[Path, dict[str, pd.DataFrame]]:
    """OUT/study/: the participants' tables joined, summary and tests over them all, and
    study.rrd. The folder is replaced whole."""
    from pipeline.io.atomic import staged_directory
    from pipeline.reproduce import write_tables
    from pipeline.review import write_study_review

    tables = collect_study_tables(out_dir, participants, config.methods)
    record = provenance({f"session_{i}": path for i, path in enumerate(sessions)}, config.as_dict(),
                        "study run")
    study_dir = out_dir / "study"
    with staged_directory(study_dir) as staging:
        write_tables(staging, tables, record)
        write_study_review(tables["predictions"], tables["weights"], staging / "study.rrd")
    return study_dir, tables
