"""Command line: argument parsing and printing only; the work happens in the stages."""

from __future__ import annotations

import os

# OpenBLAS reads this once, when numpy loads (pandas below imports it). The pipeline's matrices
# are small and it runs its own worker processes, which BLAS threads only contend with: on 2
# cores `study reproduce`'s transfer takes 0.85 s instead of 1.3 s. A value the user set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import gc
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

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

from pipeline.cli_parser import build_parser
from pipeline.io.layout import FIGURES_DIR, SIMULATED_SESSIONS_DIR, STUDY_REVIEW_FILE
from pipeline.io.outputs import check_output_tree
from pipeline.io.processes import Interrupted, interrupts_kept, terminations_interrupt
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
    correct_session,
    detect_session,
    ingest_session,
    prepare_session,
    read_status,
    read_truth,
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
from pipeline.model.study import Study, find_study, load_study
from pipeline.transfer import FEATURE_NAMES

# markup=False: a message is printed as it is, whatever text it carries (`[adaptive]` of the study
# file, `[red]` in a file name or an error); the few styled words are Text with a style.
console = Console(highlight=False, markup=False)

# --format of the command being run: "auto" draws rich tables on a terminal and prints plain
# rows elsewhere; "tsv" and "md" choose.
table_format = "auto"


def styled(style: str, word: str, rest: str = "") -> Text:
    """`word` in `style`, then `rest` as it is (never read as markup)."""
    return Text.assemble((word, style), rest)


def print_note(text: str) -> None:
    console.print(styled("yellow", "note:", f" {text}"), soft_wrap=True)


def _cell(value: object) -> str:
    plain = value.plain if isinstance(value, Text) else str(value)
    return " ".join(plain.split("\n")).replace("\t", " ")


def print_table(table: Table) -> None:
    """A table as rich draws it on a terminal; elsewhere (or with --format tsv|md) plain rows,
    never wrapped: tab-separated, or Markdown. The title comes before, the caption after."""
    fmt = table_format if table_format != "auto" else "rich" if console.is_terminal else "tsv"
    if fmt == "rich":
        console.print(table)
        return
    header = [_cell(c.header) for c in table.columns]
    rows = list(zip(*([_cell(v) for v in c.cells] for c in table.columns), strict=True))
    if fmt == "md":
        def line(cells: Sequence[str]) -> str:
            return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
        lines = [line(header), line(["---"] * len(header)), *(line(r) for r in rows)]
        if table.title:
            lines = [f"**{_cell(table.title)}**", "", *lines]
    else:
        lines = ["\t".join(header), *("\t".join(r) for r in rows)]
        if table.title:
            lines.insert(0, _cell(table.title))
    if table.caption:
        lines.append(_cell(table.caption))
    if not console.quiet:  # past rich, which would expand the tabs
        console.file.write("\n".join(lines) + "\n")
        console.file.flush()

METHOD_LABELS = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "random_actions": "random actions",
    "random_weights": "random weights",
    "oracle": "oracle (paper IRL on the actual demo)",
    "adaptive": "adaptive (online Bayesian update)",
    "hindsight": "hindsight (best particle for the demo)",
}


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
    print_table(table)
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
                  "(cosine similarity; weights matter only up to scale), beside the untrained "
                  "all-ones vector the fits start from:", soft_wrap=True)
    for c in comparisons:
        console.print(f"  {c.method}: mean {c.mean:.3f}, min {c.min:.3f} over {c.n} participants "
                      f"(all-ones: mean {c.ones_mean:.3f})", soft_wrap=True)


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
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                    FramesPerSecond(), TimeRemainingColumn(), console=console, transient=True,
                    disable=not console.is_terminal)  # a pipe gets no bars (nor their blank line)


def print_outcomes(session: Session, outcomes: list[RecordingOutcome]) -> None:
    from pipeline.segment import format_quality

    for outcome in outcomes:
        mark, style = {"written": ("✓", "green"), "up to date": ("=", "green"), "no video": ("·", ""),
                       "failed": ("✗", "red"), "not run": ("·", "red")}[outcome.status]
        where = f" {outcome.output}" if outcome.output else ""
        # soft_wrap: one line per recording however narrow the terminal (or a pipe) is
        console.print(styled(style, mark, f" {outcome.stage} {session.participant} {outcome.task}: "
                             f"{outcome.status}{where}" + (f" ({outcome.detail})" if outcome.detail else "")),
                      soft_wrap=True)
        if outcome.report is not None:
            console.print(format_quality(outcome.report), soft_wrap=True)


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
        console.print(Text(f"stopped: {run.stopped}", style="red"), soft_wrap=True)
        return
    for warning in run.review_warnings:
        print_note(warning)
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
        print_table(table)
        console.print("mean accuracy: " + ", ".join(f"{m} {by[m].accuracy.mean():.3f}" for m in by))
        if run.ones_accuracy is not None:
            console.print(f"  beside the untrained all-ones weights the fits start from: mean accuracy "
                          f"{run.ones_accuracy:.3f}", soft_wrap=True)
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
            self.progress.console.print(styled("red", "✗", f" {record.label}: failed ({error})"),
                                        soft_wrap=True)


def study_progress() -> Progress:
    return Progress(TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=True,
                    disable=not console.is_terminal)  # a pipe gets no bars (nor their blank line)


def cmd_study_run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    options = _options(args, study)
    options = StudyOptions(out=args.out, force=args.force, salvage=args.salvage, workers=args.workers,
                           scheduler=args.scheduler, transfer=options.transfer,
                           study_transfer=options.study_transfer, figures=args.figures)
    with study_progress() as progress:
        display = StudyDisplay(progress)
        result = run_study(study, args.sessions, options, on_cluster=display.cluster,
                           on_task=display.update)  # prints each failure as it happens
    console.print(result.status.summary.line(), soft_wrap=True)
    if result.tables is not None:
        print_results(result.tables["summary"], result.tables["tests"], study.actual.n_steps,
                      predictions=result.tables["predictions"],
                      hyperparameters=result.tables.get("hyperparameters"))
        from pipeline.io import hints

        console.print(f"study tables: {result.study_dir}/ ; figures: {result.study_dir / FIGURES_DIR}/ ; "
                      f"study review: {result.study_dir / STUDY_REVIEW_FILE}", soft_wrap=True)
        print_hint("query", hints.command("pipeline", "query", "select * from summary", "--out", args.out))
        print_hint("view the review", hints.viewer(result.study_dir / STUDY_REVIEW_FILE, [
            "--study", args.out, *study_toml_args(study, args.sessions)]))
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
                      Text(row.state, style=STATE_STYLES.get(row.state, "")), seconds,
                      row.worker if isinstance(row.worker, str) else "", note)
    print_table(table)
    console.print(report.summary.line(), soft_wrap=True)
    return report.summary.exit_code


def cmd_study_reproduce(args: argparse.Namespace) -> int:
    from pipeline.jobs import reproduce

    study = load_study(args.study)
    truth = read_truth(args.truth) if args.truth else None  # a bad file: refused before any work
    result = reproduce(study, args.data, args.out, config=study_transfer_config(
        study, trials=args.trials, seed=args.seed, adaptive=args.adaptive),
        protect=(args.truth,) if args.truth else (), workers=args.workers, figures=args.figures,
        truth=truth)
    print_results(result.tables.summary, result.tables.tests, study.actual.n_steps,
                  predictions=result.tables.predictions, hyperparameters=result.tables.hyperparameters)
    if args.truth:
        print_truth(compare_to_truth(result.tables.weights, truth))
    console.print(f"tables written to {result.out}/: "
                  + ", ".join(p.name for p in result.files.values()), soft_wrap=True)
    console.print(f"figures written to {result.out / FIGURES_DIR}/: "
                  + ", ".join(p.name for p in result.figures), soft_wrap=True)
    from pipeline.io import hints

    print_hint("query", hints.command("pipeline", "query", "select * from summary", "--out", result.out))
    return 0


def cmd_review(args: argparse.Namespace) -> int:
    from pipeline.io import hints
    from pipeline.review import open_viewer

    if args.study_out is not None:
        path, sources = study_review_files(args.study_out)
        refresh = hints.command("pipeline", "review", "--study", args.study_out)
        if not args.serve:
            path = review_study_tables(args.study_out)
    elif args.session is not None:
        study = load_study(args.study)
        refresh = hints.command("pipeline", "review", args.session, "--out", args.out,
                                *study_toml_args(study, args.session))
        if args.serve:
            session = load_session(args.session, study, check_files=False)
            path, sources = review_path(args.out, session), review_sources(args.out, session)
        else:
            with new_progress() as progress:
                study, session = _session(args, progress)
            result = review_session(study, session, args.out)
            for warning in result.warnings:
                print_note(warning)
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
        print_note(f"{path} is older than {stale[0]}{more}: it does not show "
                   f"their latest contents; refresh it with `{refresh}`")
    def ready(viewer: ServedViewer) -> None:
        console.print(f"serving {path} on 127.0.0.1 only: {viewer.url}", soft_wrap=True)
        console.print("nothing leaves this machine, and only this URL (its secret) opens it; "
                      "Ctrl-C (or SIGTERM) stops the server", soft_wrap=True)

    console.print(serve_until_stopped(path, on_ready=ready))
    return 0


def _study_flag(study: Study, flag: str, start: Path) -> list[str | Path]:
    """`flag FILE` for a printed command that would not find the same declaration from `start`."""
    given = study_toml_args(study, start)
    return [flag, *given[1:]] if given else []


def cmd_correct(args: argparse.Namespace) -> int:
    from pipeline.io import hints
    from pipeline.segment import Change

    study = load_study(args.study)
    change = Change.from_options(args.task, args.step, action=args.action, insert=args.insert,
                                 delete=args.delete, t_start=args.t_start, t_end=args.t_end)
    edited = correct_session(study, args.session, args.out, change, segment_command=hints.command(
        "pipeline", "segment", args.session, "--out", args.out, *_study_flag(study, "--study", args.session)))
    console.print(f"{edited.path}: {edited.summary}", soft_wrap=True)
    if not edited.table_current:
        print_note(f"the actions table of '{args.task}' does not show {edited.path.name} "
                   "as it was yet: steps were numbered as the file gives them")
    if edited.renumbered or not edited.table_current:
        console.print(f"'{args.task}' as {edited.path.name} now gives it (the step numbers to use next):")
        console.print("\n".join(edited.numbered()), soft_wrap=True, markup=False)
    refresh = hints.command("pipeline", "run", args.session, "--out", args.out,
                            *_study_flag(study, "--study", args.session))
    if edited.pending:
        print_note(f"the '{args.task}' sequence is not feasible yet, {edited.pending}. "
                   f"Correct the steps it depends on (`pipeline correct` again), then refresh with "
                   f"`{refresh}`")
    else:
        console.print(f"refresh the outputs with `{refresh}` (segment, transfer and review are redone; "
                      "ingest and detect are up to date)", soft_wrap=True)
    return 0


def cmd_simulate_study(args: argparse.Namespace) -> int:
    from pipeline.simulate import simulate_study

    study = load_study(args.study)
    # the sessions' manifests name the population, so a re-render draws the same participant
    simulated = (Simulated(seed=args.seed, profile=args.profile, width=args.width, height=args.height,
                           population=args.population) if args.video else None)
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
        print_table(query.views_table(*query.describe(args.out)))
        return 0
    if not args.sql:
        raise InputError(None, "query", "give the SQL to run, or --tables to list the views")
    try:
        result = query.run_query(args.sql, out=args.out, csv=args.csv, parquet=args.parquet,
                                 force=args.force, allow=args.allow)
    except BrokenPipeError:  # `--csv - | head`: the reader has what it wants; stop quietly, as SIGPIPE does
        return 128 + 13
    if result.written is not None and str(result.written) == "-":  # stdout holds the rows
        print(f"{result.total_rows} rows written to standard output", file=sys.stderr)
    elif result.written is not None:
        console.print(f"{result.total_rows} rows written to {result.written}", soft_wrap=True)
    else:
        print_table(query.result_table(result))
    return 0


def cmd_init(args: argparse.Namespace) -> int:
    from pipeline.jobs import init_study_folder

    files = init_study_folder(args.folder)
    console.print(f"study folder made: {args.folder}/ (" + ", ".join(
        str(f.relative_to(args.folder)) for f in files) + ")", markup=False, soft_wrap=True)
    console.print(f"next: the commands in {args.folder / 'README.md'}, run from {args.folder}/",
                  markup=False, soft_wrap=True)
    return 0


def cmd_study_design(args: argparse.Namespace) -> int:
    from pipeline.jobs import run_design
    from pipeline.simulate import format_comparison, format_report

    if args.participants < 3:
        raise InputError(None, "--participants", "expected at least 3 (a rank correlation over them)")
    reports = run_design(args.studies, participants=args.participants,
                         seed=args.seed, method=args.method, population=args.population)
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
                          height=args.height, fps=args.fps, lens=args.lens, effects=args.effects)
    with new_progress() as progress:
        manifest = simulate_session(study, args.out, args.participant, simulated=simulated,
                                    sequences=sequences or None, progress=progress_bars(progress),
                                    force=args.force)
    console.print(f"simulated session written: {manifest}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pipeline.detect import DICTIONARIES, Board, NoBoard, calibrate, video_frames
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
    console.print(f"wrote {out}: paste its [camera] table into the session manifests of this camera "
                  f"at {result.width}x{result.height}", soft_wrap=True)
    return 0


def dispatch(args: argparse.Namespace) -> int:
    """Run a parsed command: its one-line errors, exit codes and Ctrl-C as the pipeline's."""
    global table_format
    try:
        console.quiet = bool(getattr(args, "quiet", False))
        console.soft_wrap = not console.is_terminal  # a pipe or a file gets whole lines
        table_format = getattr(args, "format", "auto")
        _choose_study(args)
        func = args.func if callable(args.func) else globals()[args.func]
        # SIGTERM and SIGHUP stop a command as Ctrl-C does; one swallowed by a finalizer still does
        with terminations_interrupt(), interrupts_kept():
            return func(args)
    except (InputError, OutputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # the stages have stopped their workers and removed temporaries
        print("interrupted", file=sys.stderr)
        return 128 + (exc.signum if isinstance(exc, Interrupted) else signal.SIGINT)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return dispatch(args)


def _choose_study(args: argparse.Namespace) -> None:
    """`args.study` as the command will use it (`--study`, else found from the folder the command
    works on, else the packaged default); -v says which."""
    if not hasattr(args, "study") and not hasattr(args, "studies"):
        return
    start = getattr(args, getattr(args, "study_from", None) or "", None)
    if hasattr(args, "studies"):
        if args.studies:
            return
        choice = find_study(start)
        args.studies = [choice.path]
    else:
        choice = find_study(start, given=args.study)
        args.study = choice.path
    if getattr(args, "verbose", False):
        console.print(choice.line(), markup=False, soft_wrap=True)


def run() -> NoReturn:
    """`python -m pipeline.cli`: as the `pipeline` command."""
    code = main()
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":
    run()
