"""`pipeline run`: the stages of a session in order; what the command line prints comes
back as data. (`pipeline study run` is `pipeline.jobs.study`.)

The CLI passes `on_stage` to print each stage's outcomes as they happen and a progress
factory for the bars; nothing here prints.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.io import hints
from pipeline.io.layout import TRUTH_WEIGHTS_FILE
from pipeline.io.outputs import recorded_write
from pipeline.jobs import catalog
from pipeline.jobs.catalog import STUDY_REVIEW_FILE, study_dir, table_file
from pipeline.jobs.demonstrations import join_session
from pipeline.jobs.make import Context, Key, ProgressFactory, make, make_all
from pipeline.jobs.outcome import NO_VIDEO, Options, Outcome, blocker, not_run
from pipeline.jobs.session import recording_keys
from pipeline.model.errors import InputError
from pipeline.model.session import Session, load_session, require_files
from pipeline.model.study import Study, find_study
from pipeline.model.tasks import build_task_graph
from pipeline.transfer import (
    FEATURE_NAMES,
    N_FEATURES,
    AdaptiveConfig,
    AdaptiveParams,
    TransferConfig,
    TransferTables,
    cosine_to_truth,
    predict_sequence,
    state_features,
)

OnStage = Callable[[Session, list[Outcome]], None]


def session_transfer_config(study: Study, *, trials: int = 100, seed: int = 0) -> TransferConfig:
    """A session's transfer: `adaptive` only with hyperparameters given in study.toml."""
    fixed = study.adaptive
    return TransferConfig(trials=trials, seed=seed, adaptive=None if fixed is None else
                          AdaptiveConfig(fixed=AdaptiveParams(fixed.temperature, fixed.prior_width)))


def study_transfer_config(study: Study, *, trials: int = 100, seed: int = 0,
                          adaptive: bool = False) -> TransferConfig:
    """A study's transfer: with `adaptive`, hyperparameters by leave-one-participant-out
    cross-validation over the study's participants."""
    if adaptive:
        return TransferConfig(trials=trials, seed=seed, adaptive=AdaptiveConfig())
    return session_transfer_config(study, trials=trials, seed=seed)


@dataclass(frozen=True)
class TruthComparison:
    """Cosine similarity of learned and true weights, per method."""

    method: str
    mean: float
    min: float
    n: int
    ones_mean: float = float("nan")  # the all-ones vector's mean cosine over the same participants


@dataclass(frozen=True)
class Output:
    path: Path
    note: str = ""
    hints: tuple[tuple[str, str], ...] = ()  # (what it shows, a command that runs as printed)


@dataclass
class SessionRun:
    session: Session
    outcomes: list[Outcome] = field(default_factory=list)
    tables: TransferTables | None = None
    stopped: str | None = None            # why the run stopped early, if it did
    steps: dict[str, tuple[int, list[int]]] = field(default_factory=dict)  # task -> (steps, flagged)
    truth: list[TruthComparison] = field(default_factory=list)
    # the untrained all-ones weights' mean accuracy on the actual demonstration (where the fits
    # start: what the learned weights' accuracy is read against); None without a transfer
    ones_accuracy: float | None = None
    outputs: list[Output] = field(default_factory=list)
    review_warnings: tuple[str, ...] = ()
    notes: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return 1 if self.stopped or any(o.status == "failed" for o in self.outcomes) else 0


def prepare_session(path: Path, study: Study, *,
                    render_progress: ProgressFactory | None = None,
                    on_render: Callable[[Session], None] | None = None) -> Session:
    """Load a manifest; a simulated session's missing files are rendered first (first use:
    the render stage, as a study run's task)."""
    session = load_session(path, study, check_files=False)
    if session.needs_render():
        if on_render:
            on_render(session)
        # render writes into the session folder, nothing below an output tree: Options() as is
        make("render", Key(session), Context(study, Options(), render_progress))
        session = load_session(path, study, check_files=False)
    require_files(session)
    return session


def read_truth(truth_csv: Path) -> pd.DataFrame:
    """True weights (`simulate study`'s CSV: participant and the six features)."""
    try:
        truth = pd.read_csv(truth_csv)
    except (OSError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise InputError(truth_csv, None, f"cannot read true weights: {exc}") from None
    missing = [c for c in ("participant", *FEATURE_NAMES) if c not in truth.columns]
    if missing:
        raise InputError(truth_csv, "header", f"missing columns {missing}")
    return truth


def compare_to_truth(weights: pd.DataFrame, truth_csv: Path | pd.DataFrame) -> list[TruthComparison]:
    """How close the learned weights are to the true ones (weights matter only up to scale),
    beside what the untrained all-ones vector (where the IRL fits start) scores against them."""
    truth = truth_csv if isinstance(truth_csv, pd.DataFrame) else read_truth(truth_csv)
    out = []
    for method, group in weights.groupby("method", sort=False):
        merged = group.merge(truth, on="participant", suffixes=("", "_true"))
        true = merged[[f"{f}_true" for f in FEATURE_NAMES]].to_numpy()
        cos = cosine_to_truth(merged[list(FEATURE_NAMES)].to_numpy(), true)
        ones = cosine_to_truth(np.ones_like(true, dtype=float), true)
        out.append(TruthComparison(str(method), float(cos.mean()), float(cos.min()), len(cos),
                                   float(ones.mean())))
    return out


def run_session(study: Study, session: Session, options: Options, *,
                progress: ProgressFactory | None = None, on_stage: OnStage | None = None) -> SessionRun:
    """ingest -> detect -> segment -> join + transfer (with a questionnaire) -> review: `make`
    on each; a recording an earlier stage failed on is not run further."""
    run = SessionRun(session)
    context = Context(study, options, progress, workers=options.workers or 2)

    def stage(outcomes: list[Outcome]) -> list[Outcome]:
        run.outcomes.extend(outcomes)
        if on_stage:
            on_stage(session, outcomes)
        return outcomes

    ingested = stage(make_all("ingest", session, recording_keys(session, videos=False), context))
    last = {o.recording: o for o in ingested if o.state != NO_VIDEO}   # each video's latest outcome
    for name in ("detect", "segment"):
        keys = []
        for task, outcome in last.items():
            if (before := blocker([outcome])) is None:
                keys.append(Key(session, task))
            else:
                stage([not_run(replace(outcome, stage=name), before, short=True)])
        last = {o.recording: o for o in stage(make_all(name, session, keys, context))}
    failed = sorted({o.task for o in run.outcomes if blocker([o]) is not None})
    if session.questionnaire is None:
        run.notes.append(f"{session.participant}: no questionnaire in {session.manifest}, so no ratings "
                         "to join: stopped after segmenting (add `questionnaire = ...`).")
    elif failed:
        run.notes.append(f"{session.participant}: no transfer: {', '.join(failed)} failed (see above).")
    else:
        transferred = make("transfer", Key(session), context)
        run.tables = transferred.tables
        stage([transferred])
    review = make("review", Key(session), context)
    run.review_warnings = review.warnings
    _summarise(run, study, options.out, review.output)
    return run


def _summarise(run: SessionRun, study: Study, out: Path, review_path: Path | None) -> None:
    session = run.session
    for task in session.recordings:
        actions = catalog.path("actions", out, session, task)
        if actions.is_file():
            frame = pd.read_parquet(actions, columns=["step", "flags"])
            run.steps[task] = (len(frame), [int(s) for s, f in zip(frame["step"], frame["flags"], strict=True)
                                            if len(f)])
    if run.tables is not None:
        run.ones_accuracy = all_ones_accuracy(study, session, out)
    truth = session.root / TRUTH_WEIGHTS_FILE
    if run.tables is not None and session.simulated is not None and truth.is_file():
        run.truth = compare_to_truth(run.tables.weights, truth)
    for task in session.recordings:
        mcap = catalog.path("mcap", out, session, task)
        if mcap.is_file():
            run.outputs.append(Output(mcap, "open it in Foxglove"))
    folder = catalog.participant_dir(out, session.participant)
    names = sorted(p.name.removesuffix(".parquet") for p in folder.glob("*.parquet"))
    if names:
        views = {n.rsplit(".", 1)[-1] for n in names}
        run.outputs.append(Output(folder, f"tables: {', '.join(names)}",
                                  tuple(hints.participant_queries(session.participant, out, views))))
    if review_path:
        run.outputs.append(Output(review_path, "", (("view it", hints.viewer(
            review_path, [session.root, "--out", out, *study_toml_args(study, session.root)])),)))


def all_ones_accuracy(study: Study, session: Session, out: Path) -> float:
    """Mean accuracy of the all-ones weights predicting the session's actual demonstration."""
    data = join_session(study, session, out).participant(study, session.participant)
    actual = build_task_graph(study.actual)
    return predict_sequence(actual, state_features(actual, data.actual_ratings), np.ones(N_FEATURES),
                            data.actual_sequence).mean_accuracy


def study_toml_args(study: Study, start: Path | None = None) -> list[str | Path]:
    """`--study-toml FILE` for a hint when a command started from `start` (a session folder;
    default: the current folder) would not find the same declaration by itself."""
    if study.source is None or _same_file(study.source, find_study(start).path):
        return []
    return ["--study-toml", Path(study.source)]


def _same_file(a: Path, b: Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def study_review_files(out: Path) -> tuple[Path, list[Path]]:
    """OUT/study.rrd (or OUT/study/study.rrd) and the study tables it is made from."""
    folder = study_dir(out) if study_dir(out).is_dir() else out
    return folder / STUDY_REVIEW_FILE, [table_file(folder, name) for name in ("predictions", "weights")]


def review_study_tables(out: Path) -> Path:
    """Write OUT/study.rrd (or OUT/study/study.rrd) from the study tables found there."""
    from pipeline.review import write_study_review  # Rerun loads here, not with the CLI

    target, sources = study_review_files(out)
    tables: dict[str, Any] = {}
    for path in sources:
        if not path.is_file():
            raise InputError(path, None, "missing: run `pipeline study run` or `study reproduce`")
        tables[path.stem] = pd.read_parquet(path)
    with recorded_write(target, suffix=".rrd") as tmp:  # the study folder's record lists it
        write_study_review(tables["predictions"], tables["weights"], tmp)
    return target
