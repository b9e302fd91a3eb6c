"""One way to run a stage: `make(stage, key, context)`.

    the stage's inputs, required from the catalog (missing or special: bad input, exit 2)
      -> its provenance record: what it reads (with digests) and its parameters (keys.py)
      -> up to date? (the output's provenance names the same; not with --force) -> UP_TO_DATE
      -> the stage package, called at its boundary -> DONE
      -> what it made written through the catalog (`Made`: a stage's tables, as one set), or
         by the stage package's own writer where that streams or also adds channels to the
         MCAP (catalog.Dataset.writer names it)
      -> one `Outcome`

Each stage declares itself once (`Stage`, in pipeline/jobs/stages.py and, for the study run's
render and study tables, pipeline/jobs/study_stages.py): its unit (recording, session, study),
the catalog datasets it reads and writes, its parameters, its up-to-date check and its
function. A recording the stage cannot use is a FAILED outcome and the others go on; bad
input of a session or study stage (or of the session, such as its corrections) is raised: exit 2 in
`pipeline run`, a failed task in `study run` (pipeline/jobs/tasks.py). `make_all` runs a stage
over several keys of one session, checking every key's inputs before any work.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from importlib import import_module
from pathlib import Path
from typing import Any

from pipeline.io.atomic import refuse_special
from pipeline.io.provenance import provenance
from pipeline.jobs import catalog
from pipeline.jobs.outcome import FAILED, Options, Outcome, one_line
from pipeline.model.errors import InputError
from pipeline.model.session import Session
from pipeline.model.study import Study

Progress = Callable[[int, int | None], None]
ProgressFactory = Callable[[str], Progress]
Sources = dict[str, str | Path | tuple[str | Path, str]]  # name -> path, or (path, sha256)


@dataclass(frozen=True)
class Key:
    """What a stage runs on: a recording of a session, a session, or (no session) the study."""

    session: Session | None
    recording: str | None = None
    folder: str | None = None    # the session folder's name, for a study run's status
    # The study: (folder, manifest) of every session with a questionnaire, and (folder,
    # participant) of those whose transfer succeeded, whose tables it joins; session-folder order.
    manifests: tuple[tuple[str, Path], ...] = ()
    joined: tuple[tuple[str, str], ...] = ()

    @property
    def participant(self) -> str | None:
        return self.session.participant if self.session is not None else None


@dataclass
class Context:
    """What every `make` of one run shares."""

    study: Study | None            # None: ingest alone (`pipeline ingest` reads no study)
    options: Options
    progress: ProgressFactory | None = None
    workers: int = 2               # detect's local processes (a study's task: 1, its chunks on Dask)
    runner: Any = None             # detect's chunk runner (pipeline.detect.pool.run_chunks's signature)
    memo: dict[Any, Any] = field(default_factory=dict)  # per run: video digests, a session's corrections
    out: Path = field(init=False)  # options.out, where every stage's catalog paths start

    def __post_init__(self) -> None:
        self.out = self.options.out

    def require_study(self) -> Study:
        assert self.study is not None, "every stage but ingest reads the study declaration"
        return self.study


@dataclass(frozen=True)
class Made:
    """A stage's outcome and the tables it made, which `make` writes through the catalog into
    the key's folder as one set, in the stage's declared output order."""

    outcome: Outcome
    tables: dict[str, Any]    # catalog dataset -> DataFrame or Arrow table


@dataclass(frozen=True)
class Stage:
    name: str
    unit: str                                    # catalog.RECORDING, SESSION or STUDY
    inputs: tuple[str, ...]                      # catalog datasets required before it runs
    outputs: tuple[str, ...]                     # catalog datasets it writes
    parameters: Callable[[Context, Key], dict[str, Any]]       # pipeline/jobs/keys.py
    sources: Callable[[Context, Key], Sources]                 # what it reads (provenance, up to date)
    current: Callable[[Context, Key, dict[str, Any]], Outcome | None]   # its outcome if up to date
    # the stage package: an outcome (its own writers wrote), or what `make` writes (`Made`)
    run: Callable[[Context, Key, dict[str, Any]], Outcome | Made]
    prepare: Callable[[Context, Session], None] | None = None  # per session, before any key
    skip: Callable[[Context, Key], Outcome | None] | None = None   # a key it has nothing to do for
    fatal: Callable[[Context, Key, InputError], bool] | None = None  # bad input of the session, raised
    refuse_outputs: bool = True   # refuse special output paths before any work
    # sources it cannot read are bad input (exit 2; ingest: the session's own video), not a
    # failed recording (detect: an earlier stage's damaged MCAP)
    sources_are_input: bool = False
    recorded_as: str | None = None   # the provenance record's stage, when not `name` ("study run")


STAGES: dict[str, Stage] = {}


def declare(stage: Stage) -> Stage:
    STAGES[stage.name] = stage
    return stage


DECLARATIONS = ("pipeline.jobs.stages", "pipeline.jobs.study_stages")


def stage_of(name: str) -> Stage:
    """The declared stage. The declarations (DECLARATIONS) import the stage packages (PyAV, the
    segmenter, Rerun: seconds), so they load on the first make, not with the CLI."""
    if name not in STAGES:
        for module in DECLARATIONS:
            import_module(module)
    return STAGES[name]


def base(stage: str, key: Key) -> Outcome:
    return Outcome(key.folder, key.participant, key.recording, stage, FAILED)


def check(stage: Stage, session: Session | None, keys: Sequence[Key], context: Context) -> None:
    """Before any work: the session's own inputs, every key's inputs (missing: bad input naming
    the command that makes them) and output paths (a symlink, FIFO, socket or device is refused,
    so a stage is not left with some outputs new and the rest old)."""
    if stage.prepare is not None and session is not None:
        stage.prepare(context, session)
    for key in keys:
        for name in stage.inputs:
            catalog.require(name, context.out, key.session, key.recording)
    if stage.refuse_outputs:
        for key in keys:
            for name in stage.outputs:
                refuse_special(catalog.path(name, context.out, key.session, key.recording))


def make(name: str, key: Key, context: Context, *, checked: bool = False) -> Outcome:
    """Stage `name` on `key`: up to date, done, or (a recording it cannot use) failed."""
    stage = stage_of(name)
    if stage.skip is not None and (skipped := stage.skip(context, key)) is not None:
        return skipped
    if not checked:
        check(stage, key.session, [key], context)
    def record() -> dict[str, Any]:
        return provenance(stage.sources(context, key), stage.parameters(context, key),
                          stage.recorded_as or stage.name)

    made = record() if stage.sources_are_input else None
    try:
        made = made or record()
        if not context.options.force and (current := stage.current(context, key, made)) is not None:
            return current
        result = stage.run(context, key, made)
        return write_made(stage, key, context, result, made) if isinstance(result, Made) else result
    except InputError as exc:
        if stage.unit != catalog.RECORDING or (stage.fatal is not None and stage.fatal(context, key, exc)):
            raise
        return replace(base(stage.name, key), error=one_line(exc), problem=exc)


def write_made(stage: Stage, key: Key, context: Context, made: Made, record: dict[str, Any]) -> Outcome:
    """Write a stage's tables through the catalog, in its declared order (the last is what its
    up-to-date check reads, renamed last); a declared table it did not make this time (transfer's
    hyperparameters, without [adaptive]) is removed: it is an earlier run's."""
    assert set(made.tables) <= set(stage.outputs), f"{stage.name} makes only its declared outputs"
    folder = catalog.path(stage.outputs[0], context.out, key.session, key.recording).parent
    catalog.write_tables({name: made.tables[name] for name in stage.outputs if name in made.tables},
                         folder, record=record)
    for name in stage.outputs:
        stale = catalog.path(name, context.out, key.session, key.recording)
        if name not in made.tables and stale.is_file():
            stale.unlink()
    return made.outcome


def make_all(name: str, session: Session, keys: Iterable[Key], context: Context) -> list[Outcome]:
    """Stage `name` on every key of `session`, in order: the session's and every key's inputs
    checked first (the session's even without keys: a video stage needs the study's rig)."""
    keys = list(keys)
    stage = stage_of(name)
    check(stage, session, [k for k in keys if stage.skip is None or stage.skip(context, k) is None], context)
    return [make(name, key, context, checked=True) for key in keys]
