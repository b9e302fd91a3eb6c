"""Command line: argument parsing (`cli_parser`) and printing (`cli_output`) only; each command
calls one job and prints what it returns.

A command imports its job when it runs: `pipeline query` loads DuckDB, not pandas, the stage
packages or Dask (issue 20: a query's wall time within half a second of plain DuckDB).
"""

from __future__ import annotations

import os

# OpenBLAS reads this once, when numpy loads. The pipeline's matrices are small and it runs its
# own worker processes, which BLAS threads only contend with. A value the user set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import gc
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from pipeline import cli_output
from pipeline.cli_output import (
    StudyDisplay,
    console,
    new_progress,
    print_bugs,
    print_hint,
    print_note,
    print_outcomes,
    print_results,
    print_run,
    print_status,
    print_table,
    print_truth,
    progress_bars,
    render_bars,
    study_progress,
)
from pipeline.cli_parser import build_parser
from pipeline.io.layout import SIMULATED_SESSIONS_DIR
from pipeline.io.processes import Interrupted, interrupts_kept, terminations_interrupt
from pipeline.model.errors import InputError, OutputError

if TYPE_CHECKING:
    from rich.progress import Progress

    from pipeline.jobs import Options, Outcome, ProgressFactory
    from pipeline.model.session import Session
    from pipeline.model.study import Study
    from pipeline.review import ServedViewer

# The options of `Options` and of the transfer a command may take; one it does not take keeps
# the default declared there.
RUN_FIELDS = ("force", "salvage", "workers", "scheduler", "figures")
TRANSFER_FIELDS = ("trials", "seed")


def _given(args: argparse.Namespace, names: Sequence[str]) -> dict[str, object]:
    return {name: getattr(args, name) for name in names if hasattr(args, name)}


def _options(args: argparse.Namespace, study: Study) -> Options:
    from pipeline.jobs import Options, session_transfer_config, study_transfer_config

    transfer = _given(args, TRANSFER_FIELDS)
    return Options(out=args.out, **_given(args, RUN_FIELDS),  # type: ignore[arg-type]
                   transfer=session_transfer_config(study, **transfer),  # type: ignore[arg-type]
                   study_transfer=study_transfer_config(
                       study, **transfer, **_given(args, ("adaptive",))))  # type: ignore[arg-type]


def _rendering(session: Session) -> None:
    console.print(f"rendering the simulated session {session.root} (first use) ...")


def _session(args: argparse.Namespace, progress: Progress) -> tuple[Study, Session]:
    from pipeline.io.outputs import check_output_tree
    from pipeline.jobs import prepare_session
    from pipeline.model.study import load_study

    study = load_study(args.study)
    check_output_tree(args.out, command=f"pipeline {args.command}")  # before anything is written
    session = prepare_session(args.session, study, render_progress=progress_bars(progress),
                              on_render=_rendering)
    return study, session


StageRun = Callable[["Study", "Session", "Options", "ProgressFactory"], "list[Outcome]"]


def _stage_command(run: StageRun) -> Callable[[argparse.Namespace], int]:
    """`pipeline ingest|detect|segment`: one stage over a session's recordings."""
    def command(args: argparse.Namespace) -> int:
        with new_progress() as progress:
            study, session = _session(args, progress)
            outcomes = run(study, session, _options(args, study), progress_bars(progress))
        print_outcomes(session, outcomes)
        return 1 if any(o.status == "failed" for o in outcomes) else 0
    return command


def _ingest(study: Study, session: Session, o: Options, bars: ProgressFactory) -> list[Outcome]:
    from pipeline.jobs import ingest_session

    return ingest_session(session, o.out, salvage=o.salvage, force=o.force, progress=bars)


def _detect(study: Study, session: Session, o: Options, bars: ProgressFactory) -> list[Outcome]:
    from pipeline.jobs import detect_session

    return detect_session(study, session, o.out, force=o.force, workers=o.workers or 2, progress=bars)


def _segment(study: Study, session: Session, o: Options, bars: ProgressFactory) -> list[Outcome]:
    from pipeline.jobs import segment_session

    return segment_session(study, session, o.out, force=o.force)


cmd_ingest = _stage_command(_ingest)
cmd_detect = _stage_command(_detect)
cmd_segment = _stage_command(_segment)


def cmd_run(args: argparse.Namespace) -> int:
    from pipeline.jobs import run_session

    with new_progress() as progress:
        study, session = _session(args, progress)
        run = run_session(study, session, _options(args, study), progress=progress_bars(progress),
                          on_stage=print_outcomes)
    print_run(study, run)
    return run.exit_code


def cmd_study_run(args: argparse.Namespace) -> int:
    from pipeline.io import hints
    from pipeline.jobs import FIGURES_DIR, STUDY_REVIEW_FILE, run_study, study_toml_args
    from pipeline.model.study import load_study

    study = load_study(args.study)
    options = _options(args, study)
    with study_progress() as progress:
        display = StudyDisplay(progress)
        result = run_study(study, args.sessions, options, on_cluster=display.cluster,
                           on_task=display.update)  # prints each failure as it happens
    console.print(result.status.summary.line(), soft_wrap=True)
    print_bugs(result.status)
    if result.tables is not None:
        print_results(result.tables["summary"], result.tables["tests"], study.actual.n_steps,
                      predictions=result.tables["predictions"],
                      hyperparameters=result.tables.get("hyperparameters"))
        console.print(f"study tables: {result.study_dir}/ ; figures: {result.study_dir / FIGURES_DIR}/ ; "
                      f"study review: {result.study_dir / STUDY_REVIEW_FILE}", soft_wrap=True)
        print_hint("query", hints.command("pipeline", "query", "select * from summary", "--out", args.out))
        print_hint("view the review", hints.viewer(result.study_dir / STUDY_REVIEW_FILE, [
            "--study", args.out, *study_toml_args(study, args.sessions)]))
    console.print(f"status: {result.status.path} (.venv/bin/pipeline study status {args.out})",
                  soft_wrap=True)
    return result.exit_code


def cmd_study_status(args: argparse.Namespace) -> int:
    from pipeline.jobs import read_status

    report = read_status(args.out)
    print_status(report)
    return report.summary.exit_code


def cmd_study_reproduce(args: argparse.Namespace) -> int:
    from pipeline.io import hints
    from pipeline.jobs import FIGURES_DIR, compare_to_truth, read_truth, reproduce, study_transfer_config
    from pipeline.model.study import load_study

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
    print_hint("query", hints.command("pipeline", "query", "select * from summary", "--out", result.out))
    return 0


def _serving(viewer: ServedViewer) -> None:
    console.print(f"serving {viewer.path} on 127.0.0.1 only: {viewer.url}", soft_wrap=True)
    console.print("nothing leaves this machine, and only this URL (its secret) opens it; "
                  "Ctrl-C (or SIGTERM) stops the server", soft_wrap=True)


def cmd_review(args: argparse.Namespace) -> int:
    from pipeline.jobs import review_command

    result = review_command(args.study, session=args.session, study_out=args.study_out, out=args.out,
                            serve=args.serve, open_viewer_after=args.open, render_progress=render_bars,
                            on_render=_rendering, on_note=print_note, on_ready=_serving)
    if result.served is not None:
        console.print(result.served)
        return 0
    for warning in result.warnings:
        print_note(warning)
    console.print(f"review written: {result.path}", soft_wrap=True)
    if result.opened is not None:
        console.print(result.opened, soft_wrap=True)
    return 0


def _study_flag(study: Study, flag: str, start: Path) -> list[str | Path]:
    """`flag FILE` for a printed command that would not find the same declaration from `start`."""
    from pipeline.jobs import study_toml_args

    given = study_toml_args(study, start)
    return [flag, *given[1:]] if given else []


def cmd_correct(args: argparse.Namespace) -> int:
    from pipeline.io import hints
    from pipeline.jobs import correct_session
    from pipeline.model.study import load_study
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
    from pipeline.model.session import Simulated
    from pipeline.model.study import load_study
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
    from pipeline.model.session import Simulated
    from pipeline.model.study import load_study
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
    from pipeline.jobs import calibrate_camera

    out = args.out
    result = calibrate_camera(args.video, out, force=args.force, squares_x=args.squares_x,
                              squares_y=args.squares_y, square_mm=args.square_mm, marker_mm=args.marker_mm,
                              dictionary=args.dictionary)
    console.print(f"{result.views} views of {result.frames} frames: reprojection error "
                  f"{result.reprojection_error_px:.3f} px; fx {result.fx:.1f}, fy {result.fy:.1f}, "
                  f"cx {result.cx:.1f}, cy {result.cy:.1f}, k1 {result.distortion[0]:.4f}", soft_wrap=True)
    console.print(f"wrote {out}: paste its [camera] table into the session manifests of this camera "
                  f"at {result.width}x{result.height}", soft_wrap=True)
    return 0


def dispatch(args: argparse.Namespace) -> int:
    """Run a parsed command: its one-line errors, exit codes and Ctrl-C as the pipeline's."""
    try:
        cli_output.configure(quiet=bool(getattr(args, "quiet", False)), fmt=getattr(args, "format", "auto"))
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
    from pipeline.model.study import find_study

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
