"""A session's transfer inputs: its two demonstrations (segmented from video, or hand-annotated
CSVs) joined with its questionnaire row, and what the transfer's provenance names."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from pipeline.io.provenance import sha256_file
from pipeline.jobs import catalog
from pipeline.jobs.make import Sources
from pipeline.join import (
    DEMONSTRATION_COLUMNS,
    JoinedStudy,
    join,
    read_questionnaire,
    read_session_demonstration,
)
from pipeline.model.errors import InputError
from pipeline.model.session import Session
from pipeline.model.study import Study


def session_demonstrations(study: Study, session: Session, out: Path) -> list[pd.DataFrame]:
    """Both tasks' demonstrations: segmented from video, or hand-annotated CSVs."""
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
        actions = catalog.read_table("actions", out, session, task)
        frames.append(actions.assign(source="video")[DEMONSTRATION_COLUMNS])
    return frames


def join_session(study: Study, session: Session, out: Path) -> JoinedStudy:
    assert session.questionnaire is not None
    # Only this participant's row is validated: another's bad row must not stop this run.
    mine = read_questionnaire(session.questionnaire, study, participants={session.participant})
    if session.participant not in mine.participants:
        raise InputError(session.questionnaire, f"participant {session.participant}",
                         f"not in the export (no row has it in column "
                         f"{study.questionnaire.participant_column})")
    return join(study, mine, session_demonstrations(study, session, out))


def transfer_sources(study: Study, session: Session, out: Path) -> Sources:
    """What the transfer reads, with digests: questionnaire, manifest, both demonstrations."""
    assert session.questionnaire is not None
    sources: Sources = {}
    for name, path in (("questionnaire", session.questionnaire), ("session", session.manifest)):
        sources[name] = (path, sha256_file(path))
    for task in (study.canonical_task, study.actual_task):
        rec = session.recordings.get(task)
        path = (rec.demonstration if rec is not None and rec.demonstration is not None
                else catalog.path("actions", out, session, task))
        sources[f"{task}_demonstration"] = (path, sha256_file(path)) if path.is_file() else (path, "")
    return sources
