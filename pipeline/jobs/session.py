"""Per-session jobs: run the stages over every recording of a session, resumably.

Outputs go to `OUT/<participant>/<task>.<kind>`. A recording whose output
already exists and was made from the same source bytes with the same
parameters is skipped, so an interrupted `pipeline run` picks up where it
stopped.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.exceptions import McapError

from pipeline.io.atomic import refuse_special, write_text_atomic
from pipeline.io.layout import (
    ACTIONS,
    ANNOTATIONS_TOPIC,
    DETECT_QUALITY,
    DETECTIONS,
    DETECTIONS_TOPIC,
    FEATURES_TABLE,
    MCAP,
    PARTICIPANT_TABLES,
    QUALITY,
    REVIEW_FILE,
    SEGMENTS_TOPIC,
    STUDY_DIR,
    STUDY_REVIEW_FILE,
    STUDY_TABLES,
    participant_dir,
    recording_file,
    table_file,
)
from pipeline.io.mcap_rewrite import topics as mcap_topics
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.io.provenance import provenance, sha256_file
from pipeline.io.tables import read_provenance, write_table
from pipeline.jobs.keys import (
    detect_parameters,
    ingest_key,
    ingest_parameters,
    matches,
    mcap_provenance,
    segment_parameters,
    transfer_parameters,
)
from pipeline.join import JoinedStudy
from pipeline.model.errors import InputError
from pipeline.model.inputs import require_regular
from pipeline.model.session import MANIFEST, Session
from pipeline.model.study import Study
from pipeline.transfer import TransferConfig, TransferTables

Progress = Callable[[int, int | None], None]
ProgressFactory = Callable[[str], Progress]


@dataclass(frozen=True)
class RecordingOutcome:
    task: str
    output: Path | None
    status: str  # "written" | "up to date" | "no video" | "failed" | "not run"
    detail: str = ""
    error: InputError | None = None
    stage: str = "ingest"
    report: dict[str, Any] | None = None  # segment: the recording's quality report


def recording_dir(out_dir: Path, session: Session) -> Path:
    return participant_dir(out_dir, session.participant)


def mcap_path(out_dir: Path, session: Session, task: str) -> Path:
    return recording_file(out_dir, session.participant, task, kind=MCAP)


def output_path(out_dir: Path, session: Session, task: str, *, kind: str) -> Path:
    """OUT/<participant>/<task>.<kind>, e.g. kind = DETECTIONS."""
    return recording_file(out_dir, session.participant, task, kind=kind)


_MCAP_ERRORS = (InputError, OSError, ValueError, KeyError, McapError)  # an unreadable old output is redone


def refuse_special_outputs(paths: Iterable[Path]) -> None:
    """Before a stage writes any of its outputs: refuse (exit 2) when one is a symlink, FIFO,
    socket or device, so it is not left with some outputs new and the rest old."""
    for path in paths:
        refuse_special(path)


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
    inputs = {name: entry["sha256"] for name, entry in record["inputs"].items()}
    return matches(made, inputs, record["parameters"]) and (salvage or meta.get("salvaged") != "true")


def _video_digest(path: Path, cache: dict[tuple[Path, int, int], str]) -> str:
    """source_sha256, once per file and run (two clips of one video share it)."""
    from pipeline.ingest import source_sha256

    stat = path.stat()
    key = (path.resolve(), stat.st_size, stat.st_mtime_ns)
    if key not in cache:
        cache[key] = source_sha256(path)
    return cache[key]


def ingest_session(session: Session, out_dir: Path, *, salvage: bool = False, force: bool = False,
                   progress: ProgressFactory | None = None,
                   tasks: Iterable[str] | None = None) -> list[RecordingOutcome]:
    """Ingest every video recording (or those of `tasks`); a failing recording does not stop
    the others."""
    from pipeline.ingest import ingest_recording

    outcomes = []
    digests: dict[tuple[Path, int, int], str] = {}
    wanted = None if tasks is None else set(tasks)
    for task, recording in session.recordings.items():
        if wanted is not None and task not in wanted:
            continue
        if recording.video is None:
            outcomes.append(RecordingOutcome(task, recording.demonstration, "no video",
                                             "hand-annotated demonstration"))
            continue
        target = mcap_path(out_dir, session, task)
        record = provenance({"video": (recording.video, _video_digest(recording.video, digests))},
                            ingest_parameters(session, task, recording), "ingest")
        if not force and ingest_is_current(target, record, salvage):
            outcomes.append(RecordingOutcome(task, target, "up to date"))
            continue
        try:
            result = ingest_recording(
                recording.video, target, participant=session.participant, task=task,
                start_time_ns=recording.start_time_ns, intrinsics=session.camera,
                image_fps=recording.fps or 30.0, salvage=salvage, clip=recording.clip,
                provenance=record,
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


def redo_command(stage: str, session: Session, out_dir: Path, *, force: bool = False) -> str:
    """The command that (re)makes `stage`'s outputs of `session`, runnable as printed."""
    from pipeline.io import hints

    words = hints.command("pipeline", stage, session.root, "--out", out_dir, *(["--force"] if force else []))
    return f"`{words}`"


def _require(path: Path, stage: str, session: Session, out_dir: Path) -> Path:
    require_regular(path)  # a FIFO where an earlier stage's output should be is not "missing"
    if not path.is_file():
        raise InputError(path, None, f"missing: run {redo_command(stage, session, out_dir)} first")
    return path


def _read_output(path: Path, stage: str, session: Session, out_dir: Path, *,
                 columns: tuple[str, ...] | None = None) -> pd.DataFrame:
    """An earlier stage's Parquet output (only those of `columns` it has, when given: the reader
    reports missing ones); a damaged one is bad input naming the stage to redo."""
    try:
        if columns is None:
            return pd.read_parquet(path)
        present = set(pq.read_schema(path).names)
        return pd.read_parquet(path, columns=[c for c in columns if c in present])
    except (OSError, pa.ArrowException) as exc:
        raise InputError(path, None, f"not a readable Parquet file ({exc}); redo it with "
                         f"{redo_command(stage, session, out_dir, force=True)}") from None


def _is_current(target: Path, inputs: dict[str, str], parameters: dict[str, Any], *,
                mcap: Path | None = None, topics_needed: tuple[str, ...] = ()) -> bool:
    """An output is current when its provenance names the same input digests and parameters
    (pipeline/jobs/keys.py), and the channels the stage adds to the recording's MCAP are
    there (`pipeline ingest --force` makes a new MCAP without them)."""
    if not target.is_file():
        return False
    try:
        record = read_provenance(target)
    except (OSError, pa.ArrowException, KeyError, json.JSONDecodeError):
        return False  # not Parquet, or without (readable) provenance: an old or foreign file is redone
    if not matches(record, inputs, parameters):
        return False
    if mcap is None or not topics_needed:
        return True
    try:
        return set(topics_needed) <= mcap_topics(mcap)
    except _MCAP_ERRORS:
        return False


def _video_tasks(session: Session, tasks: Iterable[str] | None = None) -> list[str]:
    """The session's video recordings, in manifest order (only `tasks`, when given)."""
    wanted = None if tasks is None else set(tasks)
    return [task for task, rec in session.recordings.items()
            if rec.video is not None and (wanted is None or task in wanted)]


def _failed(task: str, stage: str, exc: InputError) -> RecordingOutcome:
    return RecordingOutcome(task, None, "failed", str(exc), exc, stage=stage)


def _damage_note(quality: dict[str, Any]) -> str:
    damage = quality.get("video_damage") or {}
    bad, concealed = damage.get("undecodable_frames", 0), damage.get("concealed_frames", 0)
    return (f"; video damage: {bad} undecodable, {concealed} concealed frame(s)"
            if bad or concealed else "")


def detect_session(study: Study, session: Session, out_dir: Path, *, force: bool = False,
                   workers: int = 2, progress: ProgressFactory | None = None,
                   tasks: Iterable[str] | None = None, runner: Any = None) -> list[RecordingOutcome]:
    """Detect tags in every ingested recording (or those of `tasks`); a recording detect cannot
    use is a failed outcome and the others go on. A missing MCAP is bad input (exit 2), found
    before any work. `runner` runs the chunks (default: `workers` local processes)."""
    from pipeline.detect import detect_recording, write_detections

    study.require_rig()
    config = study.detector
    chosen = _video_tasks(session, tasks)
    mcaps = {task: _require(mcap_path(out_dir, session, task), "ingest", session, out_dir) for task in chosen}
    refuse_special_outputs(output_path(out_dir, session, task, kind=kind) for task in chosen
                           for kind in (MCAP, DETECT_QUALITY, DETECTIONS))  # the MCAP gains channels
    outcomes = []
    for task in chosen:
        mcap = mcaps[task]
        try:
            source = ingest_key(mcap)
        except InputError as exc:  # an unreadable MCAP fails this recording; the others go on
            outcomes.append(_failed(task, "detect", exc))
            continue
        target = output_path(out_dir, session, task, kind=DETECTIONS)
        parameters = detect_parameters(study, task)
        if not force and _is_current(target, {"recording": source}, parameters, mcap=mcap,
                                     topics_needed=(DETECTIONS_TOPIC, ANNOTATIONS_TOPIC)):
            outcomes.append(RecordingOutcome(task, target, "up to date", stage="detect"))
            continue
        try:
            result = detect_recording(mcap, study, task=task, participant=session.participant, config=config,
                                      workers=workers, runner=runner,
                                      spill_dir=mcap.parent,  # chunk results on disk
                                      progress=progress(f"detect {session.participant} {task}")
                                      if progress else None)
        except InputError as exc:
            outcomes.append(_failed(task, "detect", exc))
            continue
        try:
            record = provenance({"recording": (mcap, source)}, parameters, "detect")
            write_text_atomic(output_path(out_dir, session, task, kind=DETECT_QUALITY),
                              json.dumps(result.quality, indent=2, sort_keys=True, default=str) + "\n")
            write_detections(mcap, result, target, provenance=record)  # the table the check reads: last
        finally:
            result.close()
        accepted = result.quality["accepted"]
        outcomes.append(RecordingOutcome(
            task, target, "written", f"{accepted} detections kept, "
            f"{result.quality['detections'] - accepted} rejected, {len(result.homographies)} homography "
            "segment(s)" + (" (camera bumped)" if len(result.homographies) > 1 else "")
            + _damage_note(result.quality), stage="detect"))
    return outcomes


def segment_context(out_dir: Path, session: Session, task: str,
                    meta: dict[str, str] | None = None) -> tuple[dict | None, int | None]:
    """What segmenting a recording needs besides its detections: detect's quality report and
    the time of the recording's first frame (video_time 0), from the MCAP's metadata `meta`
    (read here when not given)."""
    quality_file = output_path(out_dir, session, task, kind=DETECT_QUALITY)
    detect_quality = json.loads(quality_file.read_text()) if quality_file.is_file() else None
    if meta is None:
        mcap = mcap_path(out_dir, session, task)
        meta = read_recording_metadata(mcap) if mcap.is_file() else {}
    return detect_quality, int(meta.get("t0_ns", meta.get("start_time_ns"))) if meta else None


def segment_session(study: Study, session: Session, out_dir: Path, *,
                    force: bool = False, tasks: Iterable[str] | None = None) -> list[RecordingOutcome]:
    """Segment every detected recording (or those of `tasks`); a recording whose detections
    cannot be segmented is a failed outcome and the others go on. Missing detections and
    infeasible corrections are bad input (exit 2)."""
    from pipeline.segment import DETECTION_COLUMNS, load_corrections, segment_recording, write_segmentation

    study.require_rig()
    corrections = load_corrections(session.root, study)
    chosen = _video_tasks(session, tasks)
    inputs_of = {task: _require(output_path(out_dir, session, task, kind=DETECTIONS), "detect", session,
                                  out_dir)
                 for task in chosen}
    refuse_special_outputs(output_path(out_dir, session, task, kind=kind) for task in chosen
                           for kind in (MCAP, QUALITY, ACTIONS))
    outcomes = []
    for task in chosen:
        mcap = mcap_path(out_dir, session, task)
        detections_file = inputs_of[task]
        target = output_path(out_dir, session, task, kind=ACTIONS)
        quality_file = output_path(out_dir, session, task, kind=DETECT_QUALITY)
        sources: dict[str, str | Path | tuple[str | Path, str]] = {
            "detections": (detections_file, sha256_file(detections_file))}
        if quality_file.is_file():
            sources["detect_quality"] = (quality_file, sha256_file(quality_file))
        try:
            if mcap.is_file():
                sources["recording"] = (mcap, ingest_key(mcap))
            meta = read_recording_metadata(mcap) if mcap.is_file() else {}
        except InputError as exc:  # an unreadable MCAP fails this recording; the others go on
            outcomes.append(_failed(task, "segment", exc))
            continue
        if corrections:
            sources["corrections"] = (corrections.path, corrections.sha256)
        inputs = {name: value[1] for name, value in sources.items() if isinstance(value, tuple)}
        parameters = segment_parameters(study, task, corrections.sha256 if corrections else None)
        quality_path = output_path(out_dir, session, task, kind=QUALITY)
        if not force and _is_current(target, inputs, parameters, mcap=mcap if mcap.is_file() else None,
                                     topics_needed=(SEGMENTS_TOPIC,)):
            report = json.loads(quality_path.read_text()) if quality_path.is_file() else None
            outcomes.append(RecordingOutcome(task, target, "up to date", stage="segment", report=report))
            continue
        detect_quality, t0 = segment_context(out_dir, session, task, meta)
        try:
            detections = _read_output(detections_file, "detect", session, out_dir,
                                      columns=DETECTION_COLUMNS)
            seg = segment_recording(detections, study, task=task,
                                    participant=session.participant, corrections=corrections,
                                    detect_quality=detect_quality, t0_ns=t0)
        except InputError as exc:
            if corrections is not None and exc.file == str(corrections.path):
                raise  # the lab's corrections file is bad input, not a bad recording
            outcomes.append(_failed(task, "segment", exc))
            continue
        write_segmentation(mcap if mcap.is_file() else None, seg, target,
                           quality_path=quality_path,
                           provenance=provenance(sources, parameters, "segment"))
        flagged = int(seg.actions["flags"].map(len).gt(0).sum())
        outcomes.append(RecordingOutcome(task, target, "written",
                                         f"{len(seg.actions)} steps, {flagged} flagged", stage="segment",
                                         report=json.loads(quality_path.read_text())))
    return outcomes


def not_run(tasks: Iterable[str], stage: str, because: str) -> list[RecordingOutcome]:
    """Outcomes of recordings a stage skipped because an earlier stage failed on them."""
    return [RecordingOutcome(task, None, "not run", because, stage=stage) for task in tasks]


# ---------------------------------------------------------------- join, transfer, review


def session_demonstrations(study: Study, session: Session, out_dir: Path) -> list[pd.DataFrame]:
    """Both tasks' demonstrations: segmented from video, or hand-annotated CSVs."""
    from pipeline.join import DEMONSTRATION_COLUMNS, read_session_demonstration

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
        actions = _read_output(_require(output_path(out_dir, session, task, kind=ACTIONS), "segment",
                                        session, out_dir), "segment", session, out_dir)
        frames.append(actions.assign(source="video")[DEMONSTRATION_COLUMNS])
    return frames


def join_session(study: Study, session: Session, out_dir: Path) -> JoinedStudy:
    from pipeline.join import join, read_questionnaire

    assert session.questionnaire is not None
    # Only this participant's row is validated: another's bad row must not stop this run.
    mine = read_questionnaire(session.questionnaire, study, participants={session.participant})
    if session.participant not in mine.participants:
        raise InputError(session.questionnaire, f"participant {session.participant}",
                         f"not in the export (no row has it in column "
                         f"{study.questionnaire.participant_column})")
    return join(study, mine, session_demonstrations(study, session, out_dir))


def _transfer_sources(study: Study, session: Session,
                      out_dir: Path) -> dict[str, str | Path | tuple[str | Path, str]]:
    """What the transfer reads, with digests: questionnaire, manifest, both demonstrations."""
    assert session.questionnaire is not None
    sources: dict[str, str | Path | tuple[str | Path, str]] = {}
    for name, path in (("questionnaire", session.questionnaire), ("session", session.manifest)):
        sources[name] = (path, sha256_file(path))
    for task in (study.canonical_task, study.actual_task):
        rec = session.recordings.get(task)
        path = (rec.demonstration if rec is not None and rec.demonstration is not None
                else output_path(out_dir, session, task, kind=ACTIONS))
        sources[f"{task}_demonstration"] = (path, sha256_file(path)) if path.is_file() else (path, "")
    return sources


def transfer_session(study: Study, session: Session, out_dir: Path,
                     *, config: TransferConfig) -> TransferTables:
    """Join the session's ratings and demonstrations, transfer, write the study tables' rows."""
    from pipeline.jobs.reproduce import write_study_tables
    from pipeline.transfer import transfer_study

    folder = recording_dir(out_dir, session)
    refuse_special_outputs(table_file(folder, name)
                           for name in (FEATURES_TABLE, *STUDY_TABLES, "hyperparameters"))
    joined = join_session(study, session, out_dir)
    tables = transfer_study(study, joined, config)
    record = provenance(_transfer_sources(study, session, out_dir),
                        transfer_parameters(study, config.as_dict()), "transfer")
    # Before the study tables: the last of those is what the up-to-date check reads.
    write_table(tables.features, FEATURES_TABLE, table_file(folder, FEATURES_TABLE), provenance=record)
    # write_study_tables writes STUDY_TABLES in order: the last one is what the check reads
    written = write_study_tables(folder, joined, tables, record=record)
    stale = table_file(folder, "hyperparameters")  # from an earlier run with [adaptive]
    if "hyperparameters" not in written and stale.is_file():
        stale.unlink()
    return tables


def transfer_or_skip(study: Study, session: Session, out_dir: Path, *, config: TransferConfig,
                     force: bool = False) -> tuple[RecordingOutcome, TransferTables]:
    """`transfer_session`, unless its tables are up to date (then they are read back)."""
    folder = recording_dir(out_dir, session)
    last = table_file(folder, STUDY_TABLES[-1])
    sources = _transfer_sources(study, session, out_dir)
    inputs = {name: value[1] for name, value in sources.items() if isinstance(value, tuple)}
    label = f"{study.canonical_task}+{study.actual_task}"
    if (not force and table_file(folder, FEATURES_TABLE).is_file()
            and _is_current(last, inputs, transfer_parameters(study, config.as_dict()))):
        read = {name: pd.read_parquet(table_file(folder, name))
                for name in ("weights", "predictions", "summary", "tests")}
        return (RecordingOutcome(label, folder, "up to date", stage="transfer"),
                TransferTables(participants=[], **read))
    tables = transfer_session(study, session, out_dir, config=config)
    count = len(STUDY_TABLES) + 1 + (tables.hyperparameters is not None)  # + features (+ hyperparameters)
    return (RecordingOutcome(label, folder, "written", f"{count} tables", stage="transfer"),
            tables)


# ---------------------------------------------------------------- one recording
# The study run's tasks: the session loops above, on one recording.


def ingest_one(session: Session, task: str, out_dir: Path, *, salvage: bool = False,
               force: bool = False) -> RecordingOutcome:
    [outcome] = ingest_session(session, out_dir, salvage=salvage, force=force, tasks=[task])
    return outcome


def detect_one(study: Study, session: Session, task: str, out_dir: Path, *, force: bool = False,
               runner: Any = None) -> RecordingOutcome:
    """One recording's detection; its chunks run through `runner` (`pipeline.detect.pool.run_chunks`'s
    signature: a Dask worker cannot start a pool, its processes are daemonic, so a study run passes
    one that submits the chunks as Dask tasks), here one after the other without one."""
    [outcome] = detect_session(study, session, out_dir, force=force, workers=1, tasks=[task],
                               runner=runner)
    return outcome


def segment_one(study: Study, session: Session, task: str, out_dir: Path, *,
                force: bool = False) -> RecordingOutcome:
    [outcome] = segment_session(study, session, out_dir, force=force, tasks=[task])
    return outcome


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
            _table_or_none(output_path(out_dir, session, task, kind=DETECTIONS)),
            _table_or_none(output_path(out_dir, session, task, kind=ACTIONS)))
    return ReviewInputs(study, session.participant, recordings,
                        **{name: _table_or_none(table_file(folder, name)) for name in REVIEW_TABLES})


# The tables a participant's review shows (beside each recording's MCAP, detections, actions).
REVIEW_TABLES = ("predictions", "weights", "ratings", "explanations", FEATURES_TABLE)


def review_path(out_dir: Path, session: Session) -> Path:
    return recording_dir(out_dir, session) / REVIEW_FILE


def review_sources(out_dir: Path, session: Session) -> list[Path]:
    """The files a session's review.rrd is made from (those that exist or may)."""
    per_task = [output_path(out_dir, session, task, kind=kind) for task in session.recordings
                for kind in (MCAP, DETECTIONS, ACTIONS)]
    return per_task + [table_file(recording_dir(out_dir, session), name) for name in REVIEW_TABLES]


def review_session(study: Study, session: Session, out_dir: Path) -> Any:
    from pipeline.review import write_review

    return write_review(review_inputs(study, session, out_dir), review_path(out_dir, session))


# ---------------------------------------------------------------- the study


def session_folders(sessions_dir: Path) -> list[Path]:
    """Every folder below `sessions_dir` (one level) that holds a session manifest."""
    return sorted(p.parent for p in Path(sessions_dir).glob(f"*/{MANIFEST}"))


def collect_study_tables(out_dir: Path, participants: list[str],
                         methods: tuple[str, ...]) -> dict[str, pd.DataFrame]:
    """Concatenate the participants' tables and recompute summary and tests over them all."""
    from pipeline.transfer import summarise_predictions

    tables: dict[str, Any] = {
        name: pd.concat([pd.read_parquet(out_dir / p / f"{name}.parquet") for p in participants],
                        ignore_index=True) for name in PARTICIPANT_TABLES if name != "participants"}
    # Arrow, not pandas: the answers' field metadata (Qualtrics ids, scales) is part of the table;
    # promote_options: each file's choices are those its participant used (re-encoded on write)
    tables["participants"] = pa.concat_tables(
        [pq.read_table(out_dir / p / "participants.parquet") for p in participants],
        promote_options="permissive")
    tables["summary"], tables["tests"] = summarise_predictions(tables["predictions"], methods)
    # `adaptive` with study.toml's hyperparameters: say so at the study level too
    chosen = [table_file(participant_dir(out_dir, p), "hyperparameters") for p in participants]
    if any(path.is_file() for path in chosen):
        tables["hyperparameters"] = pd.concat([pd.read_parquet(path) for path in chosen if path.is_file()],
                                              ignore_index=True)
    return tables


def study_level_transfer(study: Study, tables: dict[str, pd.DataFrame], participants: list[str],
                         *, config: TransferConfig) -> dict[str, pd.DataFrame]:
    """The transfer again over all participants' joined tables: what `adaptive`'s
    leave-one-participant-out cross-validation needs (it replaces the sessions' rows)."""
    from pipeline.transfer import transfer_study

    joined = JoinedStudy(tuple(participants), tables["ratings"], tables["explanations"],
                         tables["demonstrations"])
    result = transfer_study(study, joined, config)
    assert result.hyperparameters is not None
    return {**tables, "weights": result.weights, "predictions": result.predictions,
            "summary": result.summary, "tests": result.tests, "hyperparameters": result.hyperparameters}
STUDY_RUN = "study run"


def write_study_outputs(out_dir: Path, participants: list[str], sessions: list[Path],
                        *, config: TransferConfig, study: Study | None = None,
                        figures: str = "report") -> tuple[Path, dict[str, pd.DataFrame]]:
    """OUT/study/: the participants' tables joined, summary and tests over them all, the
    figures (OUT/study/figures/) and study.rrd. The folder is replaced whole. With
    cross-validated `adaptive` in `config` (needs `study`), the transfer is recomputed over
    all participants. `figures`: their style; one whose tables are unchanged is copied."""
    from pipeline.io.atomic import staged_directory
    from pipeline.io.layout import FIGURES_DIR
    from pipeline.jobs.reproduce import write_tables
    from pipeline.report import write_figures
    from pipeline.review import write_study_review

    tables = collect_study_tables(out_dir, participants, config.methods)
    if config.adaptive is not None and config.adaptive.fixed is None:
        if study is None:
            raise ValueError("cross-validated `adaptive` needs the study declaration")
        tables = study_level_transfer(study, tables, participants, config=config)
    record = provenance({f"session_{i}": path for i, path in enumerate(sessions)}, config.as_dict(),
                        STUDY_RUN)
    study_dir = out_dir / STUDY_DIR
    with staged_directory(study_dir, command=STUDY_RUN, inputs=sessions) as staging:
        write_tables(staging, tables, record)
        write_figures(tables, staging / FIGURES_DIR, provenance=record, style=figures,
                      previous=study_dir / FIGURES_DIR if (study_dir / FIGURES_DIR).is_dir() else None,
                      questionnaire=study.questionnaire if study is not None else None)
        write_study_review(tables["predictions"], tables["weights"], staging / STUDY_REVIEW_FILE)
    return study_dir, tables
