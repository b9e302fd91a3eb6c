"""What became of one stage on one key (a recording, a session, the study): one vocabulary for
`pipeline run`, `study run`, the status table and the printing; and the options every stage
takes, the same for a session run and a study run.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.model.errors import InputError
from pipeline.transfer import TransferConfig, TransferTables

DONE, UP_TO_DATE, NO_VIDEO, FAILED, NOT_RUN = "done", "up to date", "no video", "failed", "not run"
SUCCEEDED = (DONE, UP_TO_DATE)
STATES = (DONE, UP_TO_DATE, FAILED, NOT_RUN)  # a study run's tasks (a recording without video has none)
# The word `pipeline run` prints for a state, where it is not the state itself.
WORDS = {DONE: "written"}


@dataclass(frozen=True)
class Options:
    """What a run of the stages takes besides the study and its sessions (`pipeline run`, the
    single-stage commands and `study run` alike)."""

    out: Path = Path("out")
    force: bool = False
    salvage: bool = False
    # processes: a session's detection (None: 2); a study run's workers (None: one per core, or any
    # number with a scheduler)
    workers: int | None = None
    scheduler: str | None = None     # study run: tcp://HOST:PORT of a running scheduler; None: a LocalCluster
    transfer: TransferConfig = field(default_factory=TransferConfig)   # per session
    study_transfer: TransferConfig | None = None   # the study tables' (default: `transfer`), e.g. --adaptive
    memory_limit: str | int | float = "auto"  # per LocalCluster worker: "auto" splits the machine's memory
    figures: str = "report"  # the study figures' style (report.figures.STYLES)


@dataclass(frozen=True)
class Outcome:
    """One stage on one key: a line `pipeline run` prints and a row of status.parquet."""

    folder: str | None              # the session folder's name (study run); None for the study tables
    participant: str | None
    recording: str | None           # the recording's task; None for a session or study stage
    stage: str
    state: str                      # DONE, UP_TO_DATE, NO_VIDEO, FAILED, NOT_RUN
    error: str | None = None        # one line: `error: FILE: WHERE: WHAT` (bad input), `Type: message`
    detail: str | None = None       # what was done; a bug's traceback
    start: dt.datetime | None = None
    end: dt.datetime | None = None
    worker: str | None = None
    cpu_s: float | None = None      # CPU time of the worker process meanwhile (detect: of its
                                    # thread and of its chunk tasks, wherever they ran)
    output: Path | None = None
    subject: str | None = None      # what it is about, when not the recording (transfer: both tasks)
    problem: InputError | None = field(default=None, compare=False)  # the bad input behind a failure
    report: dict[str, Any] | None = None    # segment: the recording's quality report
    tables: TransferTables | None = field(default=None, compare=False, repr=False)  # transfer's
    warnings: tuple[str, ...] = ()  # review's

    @property
    def task(self) -> str:
        """What `pipeline run` names after the participant."""
        return self.recording or self.subject or ""

    @property
    def status(self) -> str:
        """The word `pipeline run` prints."""
        return WORDS.get(self.state, self.state)

    @property
    def message(self) -> str:
        """What `pipeline run` prints in parentheses: the bad input, why it did not run, or what
        was done."""
        if self.problem is not None:
            return str(self.problem)
        return (self.error if self.state == NOT_RUN else self.detail) or ""

    @property
    def label(self) -> str:
        return " ".join(p for p in (self.stage, self.participant or self.folder, self.recording) if p)

    @property
    def duration_s(self) -> float | None:
        return (self.end - self.start).total_seconds() if self.start and self.end else None


def one_line(exc: BaseException) -> str:
    """`error: FILE: WHERE: WHAT` for bad input, `Type: message` for anything else, on one line."""
    text = " ".join(str(exc).split())
    return f"error: {text}" if isinstance(exc, InputError) else f"{type(exc).__name__}: {text}"


def blocker(upstream: Sequence[Outcome]) -> Outcome | None:
    """The rule for a stage whose inputs an earlier stage did not make: the first of the
    outcomes it depends on that did not succeed (None: it runs)."""
    return next((u for u in upstream if u.state not in SUCCEEDED and u.state != NO_VIDEO), None)


def not_run(base: Outcome, because: Outcome, *, short: bool = False) -> Outcome:
    """`base` not run because of `because` (from `blocker`): a failure is named (`short`: by its
    stage only, as `pipeline run` prints it), a stage not run passes its reason on."""
    why = (because.error if because.state == NOT_RUN
           else f"{because.stage} failed" if short else f"{because.label} failed")
    return Outcome(base.folder, base.participant, base.recording, base.stage, NOT_RUN, error=why,
                   subject=base.subject)
