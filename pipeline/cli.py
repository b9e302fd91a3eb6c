"""Command line: argument parsing and printing only; the work happens in the stages."""

from __future__ import annotations

import os

# OpenBLAS reads this once, when numpy loads (pandas below imports it). The pipeline's matrices
# are small and it runs its own worker processes, which BLAS threads only contend with: on 2
# cores `study reproduce`'s transfer takes 0.85 s instead of 1.3 s. A value the user set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import gc
import math
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import pandas as pd
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from pipeline.io.layout import FIGURES_DIR, SIMULATED_SESSIONS_DIR, STUDY_REVIEW_FILE
from pipeline.io.outputs import check_output_tree
from pipeline.io.processes import interrupts_kept
from pipeline.io.schemas import load_json_schema
from pipeline.jobs import (
    RECORDING_STAGES,
    STAGES,
    ClusterInfo,
    ProgressFactory,
    RecordingOutcome,
    RunOptions,
    SessionRun,
    StudyOptions,
    StudyProgress,
    TaskRecord,
    TruthComparison,
    check_scheduler,
    compare_to_truth,
    correct_session,
    detect_session,
    ingest_session,
    prepare_session,
    read_status,
    review_path,
    review_session,
    review_sources,
    review_study_tables,
    run_session,
    run_study,
    segment_session,
    session_transfer_config,
    study_review_files,
    study_toml_args,
    study_transfer_config,
)
from pipeline.model.errors import InputError, OutputError
from pipeline.model.session import Session, Simulated, load_session
from pipeline.model.study import Study, default_study_path, load_study
from pipeline.transfer import FEATURE_NAMES

console = Console(highlight=False)

METHOD_LABELS = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "random_actions": "random actions",
    "random_weights": "random weights",
    "oracle": "oracle (paper IRL on the actual demo)",
    "adaptive": "adaptive (online Bayesian update)",
    "hindsight": "hindsight (best particle for the demo)",
}


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as the pipeline's: one line, `error: --trials: ...`, exit 2
    (raised as InputError, so `main` prints it like any other bad input)."""

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument "):  # a bad value: name the option, nothing else
            raise InputError(None, None, message.removeprefix("argument "))
        raise InputError(None, self.prog, f"{message} (see {self.prog} --help)")


def _integer(lo: int, hi: int, *, even: bool = False) -> Callable[[str], int]:
    kind = "an even integer" if even else "an integer"

    def parse(text: str) -> int:
        value = int(text) if re.fullmatch(r"-?[0-9]+", text.strip()) else None
        if value is None or not lo <= value <= hi or (even and value % 2):
            raise argparse.ArgumentTypeError(f"expected {kind} {lo}-{hi}, got '{text}'")
        return value
    return parse


def _number(lo: float, hi: float) -> Callable[[str], float]:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not lo <= value <= hi:  # nan fails too
            raise argparse.ArgumentTypeError(f"expected a number {lo:g}-{hi:g}, got '{text}'")
        return value
    return parse


def _simulated(field: str) -> Callable[[str], Any]:
    """An option that becomes a `[simulated]` manifest field takes that field's range."""
    spec = load_json_schema("session.schema.json")["properties"]["simulated"]["properties"][field]
    if spec["type"] == "integer":
        return _integer(spec["minimum"], spec["maximum"], even=spec.get("multipleOf") == 2)
    return _number(spec["minimum"], spec["maximum"])


def _out_path(text: str) -> Path:
    """An output folder whose path is text: a byte that is not UTF-8 (os.fsdecode keeps it as a
    surrogate) could not be written into the tables' and recordings' provenance, and would fail
    only at the end of a run."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        shown = os.fsencode(text).decode("utf-8", "backslashreplace")
        raise argparse.ArgumentTypeError(
            f"'{shown}' is not UTF-8 (byte 0x{os.fsencode(text[exc.start])[0]:02x}): the pipeline records "
            "its output paths as UTF-8 text; choose a folder whose name is") from None
    return Path(text)


# The range of every numeric option, in one place (manifest fields have theirs in schemas/).
TRIALS = _integer(1, 10_000)
WORKERS = _integer(1, 64)
PARTICIPANTS = _integer(1, 1000)
SEED = _simulated("seed")
USER_ID = _simulated("user_id")
WIDTH, HEIGHT, FPS = _simulated("width"), _simulated("height"), _simulated("fps")


def _study_arg(parser: argparse.ArgumentParser, flag: str = "--study") -> None:
    parser.add_argument(flag, dest="study", type=Path, default=default_study_path(),
                        help="study declaration (default: sessions/study.toml)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pipeline", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    study = commands.add_parser("study", help="study-level jobs").add_subparsers(
        dest="study_command", required=True)
    reproduce = study.add_parser("reproduce", help="weights, predictions and statistics from "
                                 "published-layout data")
    reproduce.add_argument("--data", type=Path, required=True,
                           help="folder with survey_data.csv, canonical_demos.csv, complex_demos.csv")
    reproduce.add_argument("--out", type=_out_path, required=True,
                           help="output folder (replaced whole: new, empty or made by the pipeline)")
    _transfer_args(reproduce)
    reproduce.add_argument("--truth", type=Path, help="true weights (CSV from `simulate study`) "
                           "to compare the learned ones with")
    _adaptive_arg(reproduce)
    reproduce.add_argument("--workers", type=WORKERS, default=None,
                           help="worker processes for the participants and the figures (default: one "
                           "per core; the same outputs whatever their number)")
    _study_arg(reproduce)
    reproduce.set_defaults(func=cmd_study_reproduce)

    study_run = study.add_parser("run", help="every session folder as one Dask task graph "
                                 "(ingest .. review per session), then the study tables")
    study_run.add_argument("sessions", type=Path, help="folder of session folders")
    _job_args(study_run, salvage=True, transfer=True)
    study_run.add_argument("--workers", type=WORKERS, default=None,
                           help="worker processes (default: one per core; with --scheduler: wait "
                           "until this many are connected)")
    study_run.add_argument("--scheduler", metavar="tcp://HOST:PORT", type=check_scheduler,
                           help="run on this Dask scheduler (`dask scheduler`, `dask worker`) instead of "
                           "a local cluster; OUT and the sessions must be on a filesystem every worker sees")
    _adaptive_arg(study_run)
    study_run.set_defaults(func=cmd_study_run)

    study_status = study.add_parser("status", help="what the last `study run` into OUT did, per "
                                    "session, recording and stage (exit 1 when anything failed)")
    study_status.add_argument("out", type=Path, help="the study run's output folder")
    study_status.set_defaults(func=cmd_study_status)

    design = study.add_parser("design", help="can the canonical task teach the weights? simulated "
                              "participants, recovered weights, for each --study")
    design.add_argument("--study", dest="studies", type=Path, action="append",
                        help="study declaration; repeat to compare (default: sessions/study.toml)")
    design.add_argument("--participants", type=int, default=200, help="simulated per population")
    design.add_argument("--seed", type=SEED, default=0)
    design.add_argument("--method", choices=["paper", "maxent"], default="paper", help="IRL method")
    design.set_defaults(func=cmd_study_design)

    simulate = commands.add_parser("simulate", help="synthetic data").add_subparsers(
        dest="simulate_command", required=True)
    sim_study = simulate.add_parser("study", help="a synthetic study in the published layout")
    sim_study.add_argument("--out", type=_out_path, required=True)
    sim_study.add_argument("--participants", type=PARTICIPANTS, default=12)
    sim_study.add_argument("--seed", type=SEED, default=0)
    sim_study.add_argument("--video", action="store_true",
                           help="also render every participant's session (videos + manifest) "
                           "under OUT/sessions/")
    sim_study.add_argument("--population", choices=["published", "optimal"], default="published",
                           help="published: fitted to the 2022 study (noisy choosers, "
                           "docs/simulated-population.md); optimal: optimal demonstrators")
    sim_study.add_argument("--profile", choices=["default", "hard"], default="default")
    sim_study.add_argument("--width", type=WIDTH, default=1280)
    sim_study.add_argument("--height", type=HEIGHT, default=720)
    _study_arg(sim_study)
    sim_study.set_defaults(func=cmd_simulate_study)

    sim_session = simulate.add_parser("session", help="render one participant's overhead videos")
    sim_session.add_argument("--out", type=_out_path, required=True, help="session folder to write")
    sim_session.add_argument("--participant", type=USER_ID, default=1,
                             help="questionnaire User ID of the simulated participant")
    sim_session.add_argument("--seed", type=SEED, default=0)
    sim_session.add_argument("--profile", choices=["default", "hard"], default="default")
    sim_session.add_argument("--width", type=WIDTH, default=1280)
    sim_session.add_argument("--height", type=HEIGHT, default=720)
    sim_session.add_argument("--fps", type=FPS, default=30.0)
    sim_session.add_argument("--lens", choices=["wide"], help="through a wide webcam's lens (barrel "
                             "distortion); its intrinsics go into the manifest's [camera]")
    sim_session.add_argument("--force", action="store_true",
                             help="write into a folder the simulator did not make (its own files are "
                             "overwritten, others kept)")
    for task in ("canonical", "actual"):
        sim_session.add_argument(f"--{task}", metavar="IDS",
                                 help=f"{task} action ids, comma-separated (default: the "
                                 "simulated participant's optimal order)")
    _study_arg(sim_session)
    sim_session.set_defaults(func=cmd_simulate_session)

    for name, text, func, extra in (
            ("ingest", "overhead videos -> MCAP", cmd_ingest, {"salvage": True}),
            ("detect", "AprilTags in every ingested video", cmd_detect, {"workers": True}),
            ("segment", "detections -> action sequence (applies corrections.toml)", cmd_segment, {}),
            ("run", "the whole job for one session: ingest .. review", cmd_run,
             {"salvage": True, "workers": True, "transfer": True})):
        job = commands.add_parser(name, help=text)
        job.add_argument("session", type=Path, help="session folder or its session.toml")
        _job_args(job, **extra)
        job.set_defaults(func=func)

    review = commands.add_parser("review", help="Rerun recording of a session (or of the study)")
    review.add_argument("session", type=Path, nargs="?", help="session folder or its session.toml")
    review.add_argument("--study", dest="study_out", type=Path, metavar="OUT",
                        help="write OUT/study.rrd from the study tables in OUT instead")
    _job_args(review, study_flag="--study-toml")
    viewer = review.add_mutually_exclusive_group()
    viewer.add_argument("--open", action="store_true", help="open the native viewer")
    viewer.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1")
    review.set_defaults(func=cmd_review)

    query = commands.add_parser("query", help="SQL (DuckDB) over an output folder's tables")
    query.add_argument("sql", nargs="?", help="one SELECT over the views (list them with --tables)")
    query.add_argument("--out", type=_out_path, default=Path("out"), help="output folder (default out/)")
    query.add_argument("--tables", action="store_true", help="list the views and their columns")
    target = query.add_mutually_exclusive_group()
    target.add_argument("--csv", type=Path, metavar="FILE", help="write every row to FILE as CSV "
                        "(- for standard output)")
    target.add_argument("--parquet", type=Path, metavar="FILE", help="write every row to FILE "
                        "(- for standard output, when it is not a terminal)")
    query.add_argument("--force", action="store_true", help="replace an existing FILE that is not "
                       "an earlier export of this command")
    query.set_defaults(func=cmd_query)

    calibrate = commands.add_parser("calibrate", help="camera intrinsics from a video of a printed "
                                    "ChArUco board (writes a [camera] table for session manifests)")
    calibrate.add_argument("video", type=Path, help="a short recording of the board, moved and tilted "
                           "over the whole frame")
    calibrate.add_argument("--out", type=Path, required=True, help="TOML file to write, e.g. camera.toml")
    calibrate.add_argument("--force", action="store_true", help="replace --out if it exists")
    calibrate.add_argument("--squares-x", type=_integer(3, 100), default=5, help="squares across (default 5)")
    calibrate.add_argument("--squares-y", type=_integer(3, 100), default=7, help="squares down (default 7)")
    calibrate.add_argument("--square-mm", type=_number(0.1, 10_000), default=40.0,
                           help="side of a square (default 40)")
    calibrate.add_argument("--marker-mm", type=_number(0.1, 10_000), default=20.0,
                           help="side of a marker (default 20)")
    calibrate.add_argument("--dictionary", default="DICT_6X6_250", help="ArUco dictionary of the "
                           "markers (default DICT_6X6_250)")
    calibrate.set_defaults(func=cmd_calibrate)

    correct = commands.add_parser("correct", help="correct one step of a segmentation "
                                  "(writes the session's corrections.toml)")
    correct.add_argument("session", type=Path, help="session folder or its session.toml")
    correct.add_argument("--task", required=True, help="task key (canonical, actual)")
    correct.add_argument("--step", type=int, required=True,
                         help="the step as the actions table and the review number it")
    edit = correct.add_mutually_exclusive_group()
    edit.add_argument("--insert", action="store_true",
                      help="insert --action before --step (the number of steps appends)")
    edit.add_argument("--delete", action="store_true", help="delete the step")
    correct.add_argument("--action", help="the step's action: name (as in study.toml) or id")
    correct.add_argument("--t-start", dest="t_start", type=float, help="seconds from the first frame")
    correct.add_argument("--t-end", dest="t_end", type=float, help="seconds from the first frame")
    correct.add_argument("--out", type=_out_path, default=Path("out"), help="output folder (default out/)")
    _study_arg(correct)
    correct.set_defaults(func=cmd_correct)
    return parser


def _adaptive_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--adaptive", action="store_true",
                        help="also the `adaptive` and `hindsight` methods (hyperparameters by "
                        "leave-one-participant-out cross-validation; about 1.2 s more)")


def _transfer_args(job: argparse.ArgumentParser) -> None:
    job.add_argument("--trials", type=TRIALS, default=100, help="random-weight trials")
    job.add_argument("--seed", type=SEED, default=0, help="seed of the random-weight baseline")


def _job_args(job: argparse.ArgumentParser, *, study_flag: str = "--study", salvage: bool = False,
              workers: bool = False, transfer: bool = False) -> None:
    """The options a session job takes: only those its stages use."""
    job.add_argument("--out", type=_out_path, default=Path("out"), help="output folder (default out/)")
    job.add_argument("--force", action="store_true", help="redo outputs that are up to date")
    if salvage:
        job.add_argument("--salvage", action="store_true",
                         help="keep the readable parts of a truncated or damaged video")
    if workers:
        job.add_argument("--workers", type=WORKERS, default=2,
                         help="worker processes (default 2; they split the detection)")
    if transfer:
        _transfer_args(job)
    _study_arg(job, study_flag)


def print_results(summary: pd.DataFrame, tests: pd.DataFrame, n_steps: int, *,
                  predictions: pd.DataFrame | None = None,
                  hyperparameters: pd.DataFrame | None = None) -> None:
    n = int(summary.n_participants.iloc[0])
    table = Table(title=f"Next-action prediction on the actual task ({n} participants, "
                  f"{n_steps} steps)")
    table.add_column("method")
    table.add_column("mean accuracy", justify="right")
    table.add_column('"SE"¹', justify="right")
    table.add_column("SE²", justify="right")
    for row in summary.itertuples():
        table.add_row(METHOD_LABELS.get(row.method, row.method), f"{row.mean_accuracy:.3f}",
                      f"{row.se_timesteps:.3f}", f"{row.se_participants:.3f}")
    console.print(table)
    console.print("¹ as the paper printed it: std of the per-timestep means / √steps")
    console.print("² standard error over participants")
    for row in tests.itertuples():
        p = "p < 0.001" if row.p < 0.001 else f"p = {row.p:.3f}"
        console.print(f"{row.method} vs {row.baseline.replace('_', ' ')}: "
                      f"t({row.df}) = {row.t:.2f}, {p}")
    if predictions is not None:
        print_beyond_paper(summary, predictions, hyperparameters)


def print_beyond_paper(summary: pd.DataFrame, predictions: pd.DataFrame,
                       hyperparameters: pd.DataFrame | None) -> None:
    """The gaps to `paper` per step, and where `adaptive`'s hyperparameters came from."""
    from pipeline.transfer import gap_by_step

    means = summary.set_index("method").mean_accuracy
    for method in ("oracle", "hindsight", "adaptive"):
        if method in means.index and "paper" in means.index:
            gap = gap_by_step(predictions, method, "paper")
            console.print(f"{method} − paper: {means[method] - means['paper']:+.3f}; by step: "
                          + " ".join(f"{g:+.2f}" for g in gap.gap))
    if hyperparameters is not None and len(hyperparameters):
        chosen = hyperparameters.groupby(["source", "temperature", "prior_width"]).size()
        console.print("adaptive hyperparameters: " + "; ".join(
            f"temperature {t:g}, prior width {w:g} "
            + (f"in {n} of {len(hyperparameters)} leave-one-participant-out folds" if source == "lopo"
               else "from study.toml (not cross-validated)")
            for (source, t, w), n in chosen.items()))


def print_truth(comparisons: list[TruthComparison]) -> None:
    console.print("How close the learned weights are to the true ones "
                  "(cosine similarity; weights matter only up to scale):")
    for c in comparisons:
        console.print(f"  {c.method}: mean {c.mean:.3f}, min {c.min:.3f} over {c.n} participants")


def progress_bars(progress: Progress) -> ProgressFactory:
    """One rich task per recording, updated from the stage's progress callback."""
    def factory(label: str) -> Callable[[int, int | None], None]:
        task = progress.add_task(label, total=None)

        def update(done: int, total: int | None) -> None:
            progress.update(task, completed=done, total=total)
        return update
    return factory


class FramesPerSecond(ProgressColumn):
    def render(self, task: Task) -> Text:
        return Text(f"{task.speed:.0f} frames/s" if task.speed else "")


def new_progress() -> Progress:
    """Per recording: frames done of total, frames/s, ETA."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    FramesPerSecond(), TimeRemainingColumn(), console=console, transient=True)


def print_outcomes(session: Session, outcomes: list[RecordingOutcome]) -> None:
    from pipeline.segment import format_quality

    for outcome in outcomes:
        mark = {"written": "[green]✓[/]", "up to date": "[green]=[/]", "no video": "·",
                "failed": "[red]✗[/]", "not run": "[red]·[/]"}[outcome.status]
        where = f" {outcome.output}" if outcome.output else ""
        # soft_wrap: one line per recording however narrow the terminal (or a pipe) is
        console.print(f"{mark} {outcome.stage} {session.participant} {outcome.task}: {outcome.status}"
                      f"{where}" + (f" ({outcome.detail})" if outcome.detail else ""), soft_wrap=True)
        if outcome.report is not None:
            console.print(format_quality(outcome.report))


def _options(args: argparse.Namespace, study: Study) -> RunOptions:
    trials, seed = getattr(args, "trials", 100), getattr(args, "seed", 0)
    return RunOptions(out=args.out, force=args.force, salvage=getattr(args, "salvage", False),
                      workers=getattr(args, "workers", 2),
                      transfer=session_transfer_config(study, trials=trials, seed=seed),
                      study_transfer=study_transfer_config(study, trials=trials, seed=seed,
                                                           adaptive=getattr(args, "adaptive", False)))


def _session(args: argparse.Namespace, progress: Progress) -> tuple[Study, Session]:
    study = load_study(args.study)
    check_output_tree(args.out, command=f"pipeline {args.command}")  # before anything is written
    session = prepare_session(args.session, study, render_progress=progress_bars(progress),
                              on_render=lambda s: console.print(
                                  f"rendering the simulated session {s.root} (first use) ..."))
    return study, session


def _stage_command(run: Callable[..., list[RecordingOutcome]]) -> Callable[[argparse.Namespace], int]:
    """`pipeline ingest|detect|segment`: one stage over a session's recordings."""
    def command(args: argparse.Namespace) -> int:
        with new_progress() as progress:
            study, session = _session(args, progress)
            outcomes = run(study, session, _options(args, study), progress_bars(progress))
        print_outcomes(session, outcomes)
        return 1 if any(o.status == "failed" for o in outcomes) else 0
    return command


cmd_ingest = _stage_command(lambda study, session, o, bars: ingest_session(
    session, o.out, salvage=o.salvage, force=o.force, progress=bars))
cmd_detect = _stage_command(lambda study, session, o, bars: detect_session(
    study, session, o.out, force=o.force, workers=o.workers, progress=bars))
cmd_segment = _stage_command(lambda study, session, o, bars: segment_session(
    study, session, o.out, force=o.force))


def print_run(study: Study, run: SessionRun) -> None:
    session = run.session
    for note in run.notes:
        console.print(note)
    if run.stopped:
        console.print(f"[red]stopped: {run.stopped}[/]")
        return
    for warning in run.review_warnings:
        console.print(f"[yellow]note:[/] {warning}")
    console.rule(f"{session.participant}: summary")
    for task, (n_steps, flagged) in run.steps.items():
        console.print(f"{task}: {n_steps} steps found, {len(flagged)} flagged"
                      + (f" (steps {', '.join(map(str, flagged))})" if flagged else ""))
    if run.tables is not None:
        weights = run.tables.weights.set_index("method")
        console.print("weights: " + "; ".join(
            f"{m} " + ", ".join(f"{f}={weights.loc[m, f]:.2f}" for f in FEATURE_NAMES)
            for m in weights.index))
        predictions = run.tables.predictions
        methods = list(dict.fromkeys(predictions.method))
        table = Table(title=f"{session.participant}: next-action prediction, actual task")
        table.add_column("step", justify="right")
        table.add_column("true action")
        for method in methods:
            table.add_column(METHOD_LABELS.get(method, method).replace("transferred ", ""))
        by = {m: predictions[predictions.method == m].set_index("step") for m in methods}
        for step in by[methods[0]].index:
            true = int(by[methods[0]].loc[step, "true_action"])
            table.add_row(str(step), f"{true} {study.actual.actions[true].name}",
                          *(f"{by[m].loc[step, 'accuracy']:.2f}" for m in methods))
        console.print(table)
        console.print("mean accuracy: " + ", ".join(f"{m} {by[m].accuracy.mean():.3f}" for m in by))
        adaptive = study.adaptive
        if adaptive is None:
            console.print("adaptive: not reported for a single session: its hyperparameters are chosen by "
                          "leave-one-participant-out cross-validation over a study (`study reproduce "
                          "--adaptive`, `study run --adaptive`); give [adaptive] temperature and "
                          "prior_width in the study file to report it here")
        else:
            console.print(f"adaptive: hyperparameters from {study.source or 'the study file'} "
                          f"(temperature {adaptive.temperature:g}, prior width "
                          f"{adaptive.prior_width:g}), not cross-validated")
    if run.truth:
        print_truth(run.truth)
    console.print("outputs:")
    for output in run.outputs:
        console.print(f"  {output.path}" + (f"  ({output.note})" if output.note else ""), soft_wrap=True)
        for label, line in output.hints:
            print_hint(label, line)


def print_hint(label: str, line: str) -> None:
    """A command to paste, on one line whatever the terminal width."""
    console.print(f"    {label}: $ {line}", markup=False, soft_wrap=True)


def cmd_run(args: argparse.Namespace) -> int:
    with new_progress() as progress:
        study, session = _session(args, progress)
        run = run_session(study, session, _options(args, study), progress=progress_bars(progress),
                          on_stage=print_outcomes)
    print_run(study, run)
    return run.exit_code


STATE_STYLES = {"done": "green", "up to date": "green", "failed": "bold red", "not run": "yellow"}


class StudyDisplay:
    """The study run's progress: tasks done of all (ETA), and per stage; failures as they come."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self.bars: dict[str, TaskID] = {}

    def cluster(self, info: ClusterInfo) -> None:
        memory = f", {info.memory_limit / 2**30:.1f} GiB each" if info.memory_limit else ""
        kind = "local cluster" if info.local else "scheduler"
        self.progress.console.print(
            f"{kind} {info.scheduler}: {info.workers} worker(s), {info.threads} thread(s){memory}, "
            f"dashboard {info.dashboard or 'off'}")

    def update(self, state: StudyProgress, record: TaskRecord | None) -> None:
        if not self.bars:
            self.bars["all"] = self.progress.add_task("study: tasks", total=state.total)
            for stage in STAGES:
                if stage in state.stages:
                    unit = "recordings" if stage in RECORDING_STAGES else "sessions"
                    label = "  study tables" if stage == "study" else f"  {stage} ({unit})"
                    self.bars[stage] = self.progress.add_task(label, total=state.stages[stage][1])
        self.progress.update(self.bars["all"], completed=state.finished)
        for stage, (done, _total) in state.stages.items():
            self.progress.update(self.bars[stage], completed=done)
        if record is not None and record.state == "failed":
            error = (record.error or "").removeprefix("error: ")
            self.progress.console.print(f"[red]✗[/] {record.label}: failed ({error})", soft_wrap=True)


def study_progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=True)


def cmd_study_run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    options = _options(args, study)
    options = StudyOptions(out=args.out, force=args.force, salvage=args.salvage, workers=args.workers,
                           scheduler=args.scheduler, transfer=options.transfer,
                           study_transfer=options.study_transfer)
    with study_progress() as progress:
        display = StudyDisplay(progress)
        result = run_study(study, args.sessions, options, on_cluster=display.cluster,
                           on_task=display.update)  # prints each failure as it happens
    console.print(result.status.summary.line(), soft_wrap=True)
    if result.tables is not None:
        print_results(result.tables["summary"], result.tables["tests"], study.actual.n_steps,
                      predictions=result.tables["predictions"],
                      hyperparameters=result.tables.get("hyperparameters"))
        from pipeline.report import hints

        console.print(f"study tables: {result.study_dir}/ ; figures: {result.study_dir / FIGURES_DIR}/ ; "
                      f"study review: {result.study_dir / STUDY_REVIEW_FILE}", soft_wrap=True)
        print_hint("query", hints.command("pipeline", "query", "select * from summary", "--out", args.out))
        print_hint("view the review", hints.viewer(result.study_dir / STUDY_REVIEW_FILE,
                                                   ["--study", args.out, *study_toml_args(study)]))
    console.print(f"status: {result.status.path} (.venv/bin/pipeline study status {args.out})",
                  soft_wrap=True)
    return result.exit_code


def cmd_study_status(args: argparse.Namespace) -> int:
    report = read_status(args.out)
    table = Table(title=f"study run: {report.path}")
    for name, justify in (("session", "left"), ("recording", "left"), ("stage", "left"),
                          ("state", "left"), ("s", "right"), ("worker", "left")):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]
    table.add_column("error / detail", overflow="fold")
    for row in report.frame.itertuples():
        who = row.participant if isinstance(row.participant, str) else row.session
        seconds = f"{row.duration_s:.1f}" if pd.notna(row.duration_s) else ""
        note = row.error if isinstance(row.error, str) else row.detail if isinstance(row.detail, str) else ""
        table.add_row(who if isinstance(who, str) else "(study)",
                      row.recording if isinstance(row.recording, str) else "", row.stage,
                      f"[{STATE_STYLES.get(row.state, '')}]{row.state}[/]", seconds,
                      row.worker if isinstance(row.worker, str) else "", note)
    console.print(table)
    console.print(report.summary.line(), soft_wrap=True)
    return report.summary.exit_code


def cmd_study_reproduce(args: argparse.Namespace) -> int:
    from pipeline.jobs import reproduce

    study = load_study(args.study)
    result = reproduce(study, args.data, args.out, config=study_transfer_config(
        study, trials=args.trials, seed=args.seed, adaptive=args.adaptive),
        protect=(args.truth,) if args.truth else (), workers=args.workers)
    print_results(result.tables.summary, result.tables.tests, study.actual.n_steps,
                  predictions=result.tables.predictions, hyperparameters=result.tables.hyperparameters)
    if args.truth:
        print_truth(compare_to_truth(result.tables.weights, args.truth))
    console.print(f"tables written to {result.out}/: "
                  + ", ".join(p.name for p in result.files.values()), soft_wrap=True)
    console.print(f"figures written to {result.out / FIGURES_DIR}/: "
                  + ", ".join(p.name for p in result.figures), soft_wrap=True)
    from pipeline.report import hints

    print_hint("query", hints.command("pipeline", "query", "select * from summary", "--out", result.out))
    return 0


def cmd_review(args: argparse.Namespace) -> int:
    from pipeline.report import hints
    from pipeline.review import open_viewer

    if args.study_out is not None:
        path, sources = study_review_files(args.study_out)
        refresh = hints.command("pipeline", "review", "--study", args.study_out)
        if not args.serve:
            path = review_study_tables(args.study_out)
    elif args.session is not None:
        study = load_study(args.study)
        refresh = hints.command("pipeline", "review", args.session, "--out", args.out,
                                *study_toml_args(study))
        if args.serve:
            session = load_session(args.session, study, check_files=False)
            path, sources = review_path(args.out, session), review_sources(args.out, session)
        else:
            with new_progress() as progress:
                study, session = _session(args, progress)
            result = review_session(study, session, args.out)
            for warning in result.warnings:
                console.print(f"[yellow]note:[/] {warning}")
            path = result.path
    else:
        raise InputError(None, "review", "give a SESSION or --study OUT")
    if args.serve:
        return serve_review(path, sources, refresh)
    console.print(f"review written: {path}", soft_wrap=True)
    if args.open:
        console.print(open_viewer(path, serve_command=f"{refresh} --serve"), soft_wrap=True)
    return 0


def serve_review(path: Path, sources: list[Path], refresh: str) -> int:
    """Serve an existing review on 127.0.0.1 until Ctrl-C or SIGTERM; never write it."""
    from pipeline.review import ServedViewer, check_recording, serve_until_stopped, stale_inputs

    if not os.path.lexists(path):
        raise InputError(path, None, f"missing: run `{refresh}` first (--serve only serves)")
    check_recording(path)
    stale = stale_inputs(path, sources)
    if stale:
        more = f" (and {len(stale) - 1} more)" if len(stale) > 1 else ""
        console.print(f"[yellow]note:[/] {path} is older than {stale[0]}{more}: it does not show "
                      f"their latest contents; refresh it with `{refresh}`", soft_wrap=True)
    def ready(viewer: ServedViewer) -> None:
        console.print(f"serving {path} on 127.0.0.1 only: {viewer.url}", soft_wrap=True)
        console.print("nothing leaves this machine, and only this URL (its secret) opens it; "
                      "Ctrl-C (or SIGTERM) stops the server", soft_wrap=True)

    console.print(serve_until_stopped(path, on_ready=ready))
    return 0


def _study_flag(study: Study, flag: str) -> list[str | Path]:
    """`flag FILE` for a printed command when the run did not use the default declaration."""
    return [flag, *study_toml_args(study)[1:]] if study_toml_args(study) else []


def cmd_correct(args: argparse.Namespace) -> int:
    from pipeline.report import hints
    from pipeline.segment import Change

    study = load_study(args.study)
    change = Change.from_options(args.task, args.step, action=args.action, insert=args.insert,
                                 delete=args.delete, t_start=args.t_start, t_end=args.t_end)
    edited = correct_session(study, args.session, args.out, change, segment_command=hints.command(
        "pipeline", "segment", args.session, "--out", args.out, *_study_flag(study, "--study")))
    console.print(f"{edited.path}: {edited.summary}", soft_wrap=True)
    if not edited.table_current:
        console.print(f"[yellow]note:[/] the actions table of '{args.task}' does not show {edited.path.name} "
                      "as it was yet: steps were numbered as the file gives them", soft_wrap=True)
    if edited.renumbered or not edited.table_current:
        console.print(f"'{args.task}' as {edited.path.name} now gives it (the step numbers to use next):")
        console.print("\n".join(edited.numbered()), soft_wrap=True, markup=False)
    refresh = hints.command("pipeline", "run", args.session, "--out", args.out,
                            *_study_flag(study, "--study"))
    if edited.pending:
        console.print(f"[yellow]note:[/] the '{args.task}' sequence is not feasible yet, {edited.pending}. "
                      f"Correct the steps it depends on (`pipeline correct` again), then refresh with "
                      f"`{refresh}`", soft_wrap=True)
    else:
        console.print(f"refresh the outputs with `{refresh}` (segment, transfer and review are redone; "
                      "ingest and detect are up to date)", soft_wrap=True)
    return 0


def cmd_simulate_study(args: argparse.Namespace) -> int:
    from pipeline.simulate import simulate_study

    study = load_study(args.study)
    simulated = (Simulated(seed=args.seed, profile=args.profile, width=args.width, height=args.height)
                 if args.video else None)
    with new_progress() as progress:
        participants = simulate_study(study, args.out, args.participants, seed=args.seed, video=simulated,
                                      progress=progress_bars(progress), population=args.population)
    console.print(f"simulated {len(participants)} participants (seed {args.seed}) into {args.out}/")
    if args.video:
        for person in participants:
            console.print(f"rendered {args.out / SIMULATED_SESSIONS_DIR / person.participant}/")
    return 0


def cmd_query(args: argparse.Namespace) -> int:
    from pipeline.report import query

    if args.tables:
        console.print(query.views_table(*query.describe(args.out)))
        return 0
    if not args.sql:
        raise InputError(None, "query", "give the SQL to run, or --tables to list the views")
    try:
        result = query.run_query(args.sql, out=args.out, csv=args.csv, parquet=args.parquet, force=args.force)
    except BrokenPipeError:  # `--csv - | head`: the reader has what it wants; stop quietly, as SIGPIPE does
        return 128 + 13
    if result.written is not None and str(result.written) == "-":  # stdout holds the rows
        print(f"{result.total_rows} rows written to standard output", file=sys.stderr)
    elif result.written is not None:
        console.print(f"{result.total_rows} rows written to {result.written}", soft_wrap=True)
    else:
        console.print(query.result_table(result))
    return 0


def cmd_study_design(args: argparse.Namespace) -> int:
    from pipeline.jobs import run_design
    from pipeline.simulate import format_comparison, format_report

    if args.participants < 3:
        raise InputError(None, "--participants", "expected at least 3 (a rank correlation over them)")
    reports = run_design(args.studies or [default_study_path()], participants=args.participants,
                         seed=args.seed, method=args.method)
    for report in reports:  # Markdown, not wrapped: paste it into a report as it is
        console.print(format_report(report), markup=False, soft_wrap=True)
        console.print()
    console.print("Spearman ρ per feature (✓ identifiable, ρ ≥ 0.7):", markup=False, soft_wrap=True)
    console.print(format_comparison(reports), markup=False, soft_wrap=True)
    return 0


def cmd_simulate_session(args: argparse.Namespace) -> int:
    from pipeline.simulate import simulate_session

    study = load_study(args.study)
    sequences = {}
    for task in ("canonical", "actual"):
        text = getattr(args, task)
        if text:
            try:
                sequences[getattr(study, f"{task}_task")] = tuple(int(t) for t in text.split(","))
            except ValueError:
                raise InputError(None, f"--{task}", f"expected comma-separated action ids, "
                                 f"got '{text}'") from None
    simulated = Simulated(seed=args.seed, profile=args.profile, width=args.width,
                          height=args.height, fps=args.fps, lens=args.lens)
    with new_progress() as progress:
        manifest = simulate_session(study, args.out, args.participant, simulated=simulated,
                                    sequences=sequences or None, progress=progress_bars(progress),
                                    force=args.force)
    console.print(f"simulated session written: {manifest}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pipeline.detect.calibrate import DICTIONARIES, Board, NoBoard, calibrate, video_frames
    from pipeline.io.atomic import write_text_atomic

    out = args.out
    if os.path.lexists(out) and (out.is_symlink() or not out.is_file()):
        raise OutputError(out, None, "exists and is not a regular file: choose another --out")
    if out.exists() and not args.force:
        raise OutputError(out, None, "exists: choose another --out, or --force to replace it")
    if out.exists() and args.video.exists() and out.samefile(args.video):
        raise OutputError(out, None, "is the input video: choose another --out")
    if args.dictionary not in DICTIONARIES:
        raise InputError(None, "--dictionary", f"unknown ArUco dictionary '{args.dictionary}' "
                         "(e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
    try:
        board = Board(args.squares_x, args.squares_y, args.square_mm, args.marker_mm, args.dictionary)
    except ValueError as exc:
        raise InputError(None, "--marker-mm", str(exc)) from None
    try:
        result = calibrate(video_frames(args.video), board=board)
    except NoBoard as exc:
        raise InputError(args.video, None, str(exc)) from None
    write_text_atomic(out, result.camera_toml(args.video.name))
    console.print(f"{result.views} views of {result.frames} frames: reprojection error "
                  f"{result.reprojection_error_px:.3f} px; fx {result.fx:.1f}, fy {result.fy:.1f}, "
                  f"cx {result.cx:.1f}, cy {result.cy:.1f}, k1 {result.distortion[0]:.4f}", soft_wrap=True)
    console.print(f"wrote {out}: paste its \\[camera] table into the session manifests of this camera "
                  f"at {result.width}x{result.height}", soft_wrap=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        with interrupts_kept():   # a Ctrl-C swallowed by a finalizer still stops the command
            return args.func(args)
    except (InputError, OutputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the stages have stopped their workers and removed temporaries
        print("interrupted", file=sys.stderr)
        return 130


def run() -> NoReturn:
    """The `pipeline` command: `main()`, then exit without the interpreter's final collections.

    Everything still on the heap at exit (pandas, SciPy, matplotlib) is reachable, so those
    passes free nothing the exit would not, and cost ~0.2 s per command. Frozen objects are
    still finalized by reference counting; Python never promised `__del__` at exit to the rest.
    """
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    run()
