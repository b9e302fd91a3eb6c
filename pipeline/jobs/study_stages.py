"""The study run's own stages, declared for `make` as the session's stages are
(pipeline/jobs/stages.py):

| stage  | unit    | reads                                  | writes                                       |
|--------|---------|----------------------------------------|----------------------------------------------|
| render | session | the simulated session's manifest       | its missing files, in the session folder     |
| study  | study   | the joined sessions' tables (OUT/<P>/) | OUT/study/: study/<table>, figures, study.rrd |

The study's key (`study_key`) holds the sessions whose transfer succeeded: the study tables
join those, so the study is the one stage a failed upstream does not stop (`outcome.blocker`
picks them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.io.atomic import staged_directory
from pipeline.jobs.catalog import HYPERPARAMETERS, SESSION, STUDY, STUDY_TABLES, study_dir
from pipeline.jobs.make import Context, Key, Sources, Stage, base, declare
from pipeline.jobs.outcome import DONE, NOT_RUN, Outcome, blocker
from pipeline.jobs.study_tables import STUDY_RUN, write_study_outputs
from pipeline.model.session import require_files
from pipeline.transfer import TransferConfig

# ---------------------------------------------------------------- render


def _render(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
    from pipeline.simulate import render_missing  # the renderer loads only where a session renders

    session = key.session
    assert session is not None
    missing = len(session.missing_files())
    render_missing(context.require_study(), session, progress=context.progress)
    require_files(session)
    return replace(base("render", key), state=DONE,
                   detail=f"rendered {missing} missing file(s) of the simulated session")


RENDER = declare(Stage(
    # Planned only for a simulated session with files missing; it writes those, never below OUT.
    "render", SESSION, inputs=(), outputs=(), parameters=lambda c, k: {}, sources=lambda c, k: {},
    current=lambda c, k, r: None, run=_render))


# ---------------------------------------------------------------- study


def study_key(manifests: Sequence[tuple[str, Path]], transfers: Sequence[Outcome]) -> Key:
    """The study's key: every session with a questionnaire (`manifests`), and those whose
    transfer (`transfers`, their outcomes) did not fail or was not stopped: `blocker`'s rule."""
    joined = tuple((str(o.folder), o.participant) for o in transfers
                   if blocker([o]) is None and o.participant)
    return Key(None, manifests=tuple(manifests), joined=joined)


def study_config(context: Context) -> TransferConfig:
    return context.options.study_transfer or context.options.transfer


def _study_sources(context: Context, key: Key) -> Sources:
    manifests = dict(key.manifests)
    return {f"session_{i}": manifests[folder] for i, (folder, _) in enumerate(key.joined)}


def _study(context: Context, key: Key, record: dict[str, Any]) -> Outcome:
    """OUT/study/ over the joined sessions, in session-folder order; with none, an empty study
    folder (this run's: the status is written into it next) and not run."""
    if not key.joined:
        with staged_directory(study_dir(context.out), command=STUDY_RUN,
                              inputs=[path for _, path in key.manifests]):
            pass
        return replace(base("study", key), state=NOT_RUN, error=(
            "no session's transfer succeeded" if key.manifests else "no session has a questionnaire"))
    manifests = dict(key.manifests)
    write_study_outputs(context.out, [participant for _, participant in key.joined],
                        [manifests[folder] for folder, _ in key.joined], config=study_config(context),
                        study=context.study, figures=context.options.figures, record=record)
    return replace(base("study", key), state=DONE,
                   detail=f"{len(key.joined)} of {len(key.manifests)} sessions with a questionnaire")


STUDY_STAGE = declare(Stage(
    "study", STUDY, inputs=(),
    outputs=tuple(f"study/{name}" for name in (*STUDY_TABLES, HYPERPARAMETERS)) + ("study/review",),
    parameters=lambda c, k: study_config(c).as_dict(), sources=_study_sources,
    current=lambda c, k, r: None,  # always rewritten (a figure whose tables are unchanged is copied)
    run=_study, refuse_outputs=False,  # the folder is replaced whole: `study run` refused it first
    recorded_as=STUDY_RUN))
