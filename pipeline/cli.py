"""Command line: argument parsing and printing only; the work happens in the stages."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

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

from pipeline.io.layout import STUDY_REVIEW_FILE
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
    compare_to_truth,
    detect_session,
    ingest_session,
    prepare_session,
    read_status,
    review_session,
    review_study_tables,
    run_session,
    run_study,
    segment_session,
)
from pipeline.model.errors import InputError
from pipeline.model.session import Session, Simulated
from pipeline.model.study import Study, default_study_path, load_study
from pipeline.transfer import FEATURE_NAMES, TransferConfig

console = Console(highlight=False)

METHOD_LABELS = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "random_actions": "random actions",
    "random_weights": "random weights",
}


def _study_arg(parser: argparse.ArgumentParser, flag: str = "--study") -> None:
    parser.add_argument(flag, dest="study", type=Path, default=default_study_path(),
                        help="study declaration (default: sessions/study.toml)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pipeline", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    study = commands.add_parser("study", help="study-level jobs").add_subparsers(
        dest="study_command", required=True)
    reproduce = study.add_parser("reproduce", help="weights, predictions and statistics from "
                                 "published-layout data")
    reproduce.add_argument("--data", type=Path, required=True,
                           help="folder with survey_data.csv, canonical_demos.csv, complex_demos.csv")
    reproduce.add_argument("--out", type=Path, required=True, help="output folder (replaced whole)")
    _transfer_args(reproduce)
    reproduce.add_argument("--truth", type=Path, help="true weights (CSV from `simulate study`) "
                           "to compare the learned ones with")
    _study_arg(reproduce)
    reproduce.set_defaults(func=cmd_study_reproduce)

    study_run = study.add_parser("run", help="every session folder as one Dask task graph "
                                 "(ingest .. review per session), then the study tables")
    study_run.add_argument("sessions", type=Path, help="folder of session folders")
    _job_args(study_run, salvage=True, transfer=True)
    study_run.add_argument("--workers", type=int, default=None,
                           help="worker processes (default: one per core; with --scheduler: wait "
                           "until this many are connected)")
    study_run.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                           help="run on this Dask scheduler (`dask scheduler`, `dask worker`) instead of "
                           "a local cluster; OUT and the sessions must be on a filesystem every worker sees")
    study_run.set_defaults(func=cmd_study_run)

    study_status = study.add_parser("status", help="what the last `study run` into OUT did, per "
                                    "session, recording and stage (exit 1 when anything failed)")
    study_status.add_argument("out", type=Path, help="the study run's output folder")
    study_status.set_defaults(func=cmd_study_status)

    simulate = commands.add_parser("simulate", help="synthetic data").add_subparsers(
        dest="simulate_command", required=True)
    sim_study = simulate.add_parser("study", help="a synthetic study in the published layout")
    sim_study.add_argument("--out", type=Path, required=True)
    sim_study.add_argument("--participants", type=int, default=12)
    sim_study.add_argument("--seed", type=int, default=0)
    sim_study.add_argument("--video", action="store_true",
                           help="also render every participant's session (videos + manifest) "
                           "under OUT/sessions/")
    sim_study.add_argument("--profile", choices=["default", "hard"], default="default")
    sim_study.add_argument("--width", type=int, default=1280)
    sim_study.add_argument("--height", type=int, default=720)
    _study_arg(sim_study)
    sim_study.set_defaults(func=cmd_simulate_study)

    sim_session = simulate.add_parser("session", help="render one participant's overhead videos")
    sim_session.add_argument("--out", type=Path, required=True, help="session folder to write")
    sim_session.add_argument("--participant", type=int, default=1,
                             help="questionnaire User ID of the simulated participant")
    sim_session.add_argument("--seed", type=int, default=0)
    sim_session.add_argument("--profile", choices=["default", "hard"], default="default")
    sim_session.add_argument("--width", type=int, default=1280)
    sim_session.add_argument("--height", type=int, default=720)
    sim_session.add_argument("--fps", type=float, default=30.0)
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
    return parser


def _transfer_args(job: argparse.ArgumentParser) -> None:
    job.add_argument("--trials", type=int, default=100, help="random-weight trials")
    job.add_argument("--seed", type=int, default=0, help="seed of the random-weight baseline")


def _job_args(job: argparse.ArgumentParser, *, study_flag: str = "--study", salvage: bool = False,
              workers: bool = False, transfer: bool = False) -> None:
    """The options a session job takes: only those its stages use."""
    job.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    job.add_argument("--force", action="store_true", help="redo outputs that are up to date")
    if salvage:
        job.add_argument("--salvage", action="store_true",
                         help="keep the readable prefix of a truncated or corrupt video")
    if workers:
        job.add_argument("--workers", type=int, default=2,
                         help="worker processes (default 2; they split the detection)")
    if transfer:
        _transfer_args(job)
    _study_arg(job, study_flag)


def print_results(summary: pd.DataFrame, tests: pd.DataFrame, n_steps: int) -> None:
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
                "failed": "[red]✗[/]"}[outcome.status]
        where = outcome.output if outcome.output else ""
        console.print(f"{mark} {outcome.stage} {session.participant} {outcome.task}: {outcome.status} "
                      f"{where}" + (f" ({outcome.detail})" if outcome.detail else ""))
        if outcome.report is not None:
            console.print(format_quality(outcome.report))


def _options(args: argparse.Namespace) -> RunOptions:
    return RunOptions(out=args.out, force=args.force, salvage=getattr(args, "salvage", False),
                      workers=getattr(args, "workers", 2),
                      transfer=TransferConfig(trials=getattr(args, "trials", 100),
                                              seed=getattr(args, "seed", 0)))


def _session(args: argparse.Namespace, progress: Progress) -> tuple[Study, Session]:
    study = load_study(args.study)
    session = prepare_session(args.session, study, render_progress=progress_bars(progress),
                              on_render=lambda s: console.print(
                                  f"rendering the simulated session {s.root} (first use) ..."))
    return study, session


def _stage_command(run: Callable[..., list[RecordingOutcome]]) -> Callable[[argparse.Namespace], int]:
    """`pipeline ingest|detect|segment`: one stage over a session's recordings."""
    def command(args: argparse.Namespace) -> int:
        with new_progress() as progress:
            study, session = _session(args, progress)
            outcomes = run(study, session, _options(args), progress_bars(progress))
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
    if run.truth:
        print_truth(run.truth)
    console.print("outputs:")
    for output in run.outputs:
        console.print(f"  {output.path}  ({output.hint})")


def cmd_run(args: argparse.Namespace) -> int:
    with new_progress() as progress:
        study, session = _session(args, progress)
        run = run_session(study, session, _options(args), progress=progress_bars(progress),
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
            self.progress.console.print(f"[red]✗[/] {record.label}: {record.error}", soft_wrap=True)


def study_progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=True)


def cmd_study_run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    options = StudyOptions(out=args.out, force=args.force, salvage=args.salvage, workers=args.workers,
                           scheduler=args.scheduler,
                           transfer=TransferConfig(trials=args.trials, seed=args.seed))
    with study_progress() as progress:
        display = StudyDisplay(progress)
        result = run_study(study, args.sessions, options, on_cluster=display.cluster,
                           on_task=display.update)
    for record in result.records:
        if record.state == "failed":
            console.print(f"[red]✗[/] {record.label}: {record.error}", soft_wrap=True)
    console.print(result.status.summary.line(), soft_wrap=True)
    if result.summary is not None and result.tests is not None:
        print_results(result.summary, result.tests, study.actual.n_steps)
        console.print(f"study tables: {result.study_dir}/ ; study review: "
                      f".venv/bin/rerun {result.study_dir / STUDY_REVIEW_FILE}")
    console.print(f"status: {result.status.path} (.venv/bin/pipeline study status {args.out})")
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
    result = reproduce(study, args.data, args.out,
                       config=TransferConfig(trials=args.trials, seed=args.seed))
    print_results(result.tables.summary, result.tables.tests, study.actual.n_steps)
    if args.truth:
        print_truth(compare_to_truth(result.tables.weights, args.truth))
    console.print(f"tables written to {result.out}/: "
                  + ", ".join(p.name for p in result.files.values()))
    return 0


def cmd_review(args: argparse.Namespace) -> int:
    from pipeline.review import open_viewer, serve

    if args.study_out is not None:
        path = review_study_tables(args.study_out)
    elif args.session is not None:
        with new_progress() as progress:
            study, session = _session(args, progress)
        result = review_session(study, session, args.out)
        for warning in result.warnings:
            console.print(f"[yellow]note:[/] {warning}")
        path = result.path
    else:
        raise InputError(None, "review", "give a SESSION or --study OUT")
    console.print(f"review written: {path}")
    if args.open:
        console.print(open_viewer(path))
    elif args.serve:
        with serve(path) as viewer:
            console.print(f"serving {path} on 127.0.0.1 only: {viewer.url}  (Ctrl-C to stop)")
            with contextlib.suppress(KeyboardInterrupt):
                viewer.process.wait()
    return 0


def cmd_simulate_study(args: argparse.Namespace) -> int:
    from pipeline.simulate import render_session, simulate_study

    study = load_study(args.study)
    if args.participants < 1:
        raise InputError(None, "--participants", "expected at least 1")
    participants = simulate_study(study, args.out, args.participants, seed=args.seed)
    console.print(f"simulated {len(participants)} participants (seed {args.seed}) into {args.out}/")
    if args.video:
        simulated = Simulated(seed=args.seed, profile=args.profile, width=args.width,
                              height=args.height)
        with new_progress() as progress:
            for person in participants:
                folder = args.out / "sessions" / person.participant
                render_session(study, folder, person, simulated=simulated,
                               progress=progress_bars(progress))
                console.print(f"rendered {folder}/")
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
                          height=args.height, fps=args.fps)
    with new_progress() as progress:
        manifest = simulate_session(study, args.out, args.participant, simulated=simulated,
                                    sequences=sequences or None, progress=progress_bars(progress))
    console.print(f"simulated session written: {manifest}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
