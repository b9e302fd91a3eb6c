"""Command line: argument parsing and printing only; the work happens in the stages."""

from __future__ import annotations

import argparse
import json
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
    TextColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from pipeline.errors import InputError
from pipeline.jobs import RecordingOutcome
from pipeline.session import Session, Simulated
from pipeline.study import Study, default_study_path, load_study
from pipeline.transfer.features import FEATURE_NAMES
from pipeline.transfer.stage import TransferConfig, TransferTables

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
    reproduce.add_argument("--trials", type=int, default=100, help="random-weight trials")
    reproduce.add_argument("--seed", type=int, default=0, help="seed of the random-weight baseline")
    reproduce.add_argument("--truth", type=Path, help="true weights (CSV from `simulate study`) "
                           "to compare the learned ones with")
    _study_arg(reproduce)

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

    for name, text in (("ingest", "overhead videos -> MCAP"),
                       ("detect", "AprilTags in every ingested video"),
                       ("segment", "detections -> action sequence (applies corrections.toml)"),
                       ("run", "the whole job for one session: ingest .. review")):
        job = commands.add_parser(name, help=text)
        job.add_argument("session", type=Path, help="session folder or its session.toml")
        _job_args(job)
    review = commands.add_parser("review", help="Rerun recording of a session (or of the study)")
    review.add_argument("session", type=Path, nargs="?", help="session folder or its session.toml")
    review.add_argument("--study", dest="study_out", type=Path, metavar="OUT",
                        help="write OUT/study.rrd from the study tables in OUT instead")
    _job_args(review, study_flag="--study-toml")
    viewer = review.add_mutually_exclusive_group()
    viewer.add_argument("--open", action="store_true", help="open the native viewer")
    viewer.add_argument("--serve", action="store_true", help="serve the web viewer on 127.0.0.1")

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
    correct.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    _study_arg(correct)

    study_run = study.add_parser("run", help="`pipeline run` for every session folder, then the "
                                 "study tables")
    study_run.add_argument("sessions", type=Path, help="folder of session folders")
    _job_args(study_run)
    return parser


def _job_args(job: argparse.ArgumentParser, study_flag: str = "--study") -> None:
    job.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    job.add_argument("--salvage", action="store_true",
                     help="keep the readable prefix of a truncated or corrupt video")
    job.add_argument("--force", action="store_true", help="redo outputs that are up to date")
    job.add_argument("--workers", type=int, default=2, help="detection processes (default 2)")
    job.add_argument("--trials", type=int, default=100, help="random-weight trials")
    job.add_argument("--seed", type=int, default=0, help="seed of the random-weight baseline")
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


def print_truth_comparison(weights: pd.DataFrame, truth_csv: Path) -> None:
    from pipeline.transfer.features import FEATURE_NAMES
    from pipeline.transfer.stats import cosine_to_truth

    try:
        truth = pd.read_csv(truth_csv)
    except (OSError, pd.errors.ParserError) as exc:
        raise InputError(truth_csv, None, f"cannot read true weights: {exc}") from None
    missing = [c for c in ("participant", *FEATURE_NAMES) if c not in truth.columns]
    if missing:
        raise InputError(truth_csv, "header", f"missing columns {missing}")
    console.print("How close the learned weights are to the true ones "
                  "(cosine similarity; weights matter only up to scale):")
    for method, group in weights.groupby("method", sort=False):
        merged = group.merge(truth, on="participant", suffixes=("", "_true"))
        cos = cosine_to_truth(merged[list(FEATURE_NAMES)].to_numpy(),
                              merged[[f"{f}_true" for f in FEATURE_NAMES]].to_numpy())
        console.print(f"  {method}: mean {cos.mean():.3f}, min {cos.min():.3f} "
                      f"over {len(cos)} participants")


def cmd_study_reproduce(args: argparse.Namespace) -> int:
    from pipeline.reproduce import reproduce
    from pipeline.transfer.stage import TransferConfig

    study = load_study(args.study)
    result = reproduce(study, args.data, args.out, TransferConfig(trials=args.trials, seed=args.seed))
    print_results(result.tables.summary, result.tables.tests, study.actual.n_steps)
    if args.truth:
        print_truth_comparison(result.tables.weights, args.truth)
    console.print(f"tables written to {result.out}/: "
                  + ", ".join(p.name for p in result.files.values()))
    return 0


def cmd_simulate_study(args: argparse.Namespace) -> int:
    from pipeline.simulate.study import simulate_study

    study = load_study(args.study)
    if args.participants < 1:
        raise InputError(None, "--participants", "expected at least 1")
    participants = simulate_study(study, args.out, args.participants, args.seed)
    console.print(f"simulated {len(participants)} participants (seed {args.seed}) into {args.out}/")
    if args.video:
        from pipeline.simulate.session import render_session

        simulated = Simulated(seed=args.seed, profile=args.profile, width=args.width,
                              height=args.height)
        with new_progress() as progress:
            for person in participants:
                folder = args.out / "sessions" / person.participant
                render_session(study, folder, person, simulated, progress=progress_bars(progress))
                console.print(f"rendered {folder}/")
    return 0


def progress_bars(progress: Progress) -> Callable[[str], Callable[[int, int | None], None]]:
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
    for outcome in outcomes:
        mark = {"written": "[green]✓[/]", "up to date": "[green]=[/]", "no video": "·",
                "failed": "[red]✗[/]"}[outcome.status]
        where = outcome.output if outcome.output else ""
        console.print(f"{mark} {outcome.stage} {session.participant} {outcome.task}: {outcome.status} "
                      f"{where}" + (f" ({outcome.detail})" if outcome.detail else ""))


def ingest_with_progress(args: argparse.Namespace, study: Study,
                         session: Session) -> list[RecordingOutcome]:
    from pipeline.jobs import ingest_session

    with new_progress() as progress:
        outcomes = ingest_session(session, args.out, salvage=args.salvage, force=args.force,
                                  progress=progress_bars(progress))
    print_outcomes(session, outcomes)
    return outcomes


def detect_with_progress(args: argparse.Namespace, study: Study,
                         session: Session) -> list[RecordingOutcome]:
    from pipeline.jobs import detect_session

    with new_progress() as progress:
        outcomes = detect_session(study, session, args.out, force=args.force, workers=args.workers,
                                  progress=progress_bars(progress))
    print_outcomes(session, outcomes)
    return outcomes


def segment_and_report(args: argparse.Namespace, study: Study,
                       session: Session) -> list[RecordingOutcome]:
    from pipeline.jobs import output_path, segment_session
    from pipeline.video.segment import format_quality

    outcomes = segment_session(study, session, args.out, force=args.force)
    print_outcomes(session, outcomes)
    for outcome in outcomes:
        quality = output_path(args.out, session, outcome.task, "quality.json")
        if quality.is_file():
            console.print(format_quality(json.loads(quality.read_text())))
    return outcomes


def prepare_session(path: Path, study: Study) -> Session:
    """Load a manifest; a simulated session's missing files are rendered first (first use)."""
    from pipeline.session import load_session, require_files

    session = load_session(path, study, check_files=False)
    if session.missing_files() and session.simulated is not None:
        from pipeline.simulate.session import render_missing

        console.print(f"rendering the simulated session {session.root} (first use) ...")
        with new_progress() as progress:
            render_missing(study, session, progress=progress_bars(progress))
        session = load_session(path, study, check_files=False)
    require_files(session)
    return session


def _failed(outcomes: list[RecordingOutcome]) -> int:
    return 1 if any(o.status == "failed" for o in outcomes) else 0


def _session(args: argparse.Namespace) -> tuple[Study, Session]:
    study = load_study(args.study)
    return study, prepare_session(args.session, study)


def cmd_ingest(args: argparse.Namespace) -> int:
    return _failed(ingest_with_progress(args, *_session(args)))


def cmd_detect(args: argparse.Namespace) -> int:
    return _failed(detect_with_progress(args, *_session(args)))


def cmd_segment(args: argparse.Namespace) -> int:
    return _failed(segment_and_report(args, *_session(args)))


def _config(args: argparse.Namespace) -> TransferConfig:
    return TransferConfig(trials=args.trials, seed=args.seed)


def run_one(args: argparse.Namespace, study: Study, session: Session) -> int:
    """ingest -> detect -> segment -> join + transfer (with a questionnaire) -> review."""
    from pipeline.jobs import review_session, transfer_session

    ingested = ingest_with_progress(args, study, session)
    if _failed(ingested):
        console.print("[red]stopped: a recording could not be ingested[/]")
        return 1
    detect_with_progress(args, study, session)
    segment_and_report(args, study, session)
    tables = None
    if session.questionnaire is None:
        console.print(f"{session.participant}: no questionnaire in {session.manifest}, so no "
                      "ratings to join: stopped after segmenting (add `questionnaire = ...`).")
    else:
        tables = transfer_session(study, session, args.out, _config(args))
    review = review_session(study, session, args.out)
    print_run_summary(study, session, args.out, tables, review)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    return run_one(args, *_session(args))


def cmd_study_run(args: argparse.Namespace) -> int:
    from pipeline.jobs import session_folders, write_study_outputs

    study = load_study(args.study)
    folders = session_folders(args.sessions)
    if not folders:
        raise InputError(args.sessions, None, "no session folders (*/session.toml) found")
    status, participants, sessions = 0, [], []
    for folder in folders:
        session = prepare_session(folder, study)
        console.rule(f"{session.participant} ({folder})")
        status = max(status, run_one(args, study, session))
        if session.questionnaire is not None:
            participants.append(session.participant)
            sessions.append(session.manifest)
    if not participants:
        console.print("no session had a questionnaire: no study tables written")
        return status
    study_dir, tables = write_study_outputs(args.out, participants, sessions, _config(args))
    print_results(tables["summary"], tables["tests"], study.actual.n_steps)
    console.print(f"study tables: {study_dir}/ ; study review: rerun {study_dir / 'study.rrd'}")
    return status


def cmd_review(args: argparse.Namespace) -> int:
    """Write the review (and --open it); --serve only serves what is already written."""
    from pipeline.review import open_viewer, write_study_review

    study = load_study(args.study)
    if args.study_out is not None:
        folder = args.study_out / "study" if (args.study_out / "study").is_dir() else args.study_out
        sources = [folder / f"{name}.parquet" for name in ("predictions", "weights")]
        path, refresh = folder / "study.rrd", f"pipeline review --study {args.study_out}"
        if not args.serve:
            for source in sources:
                if not source.is_file():
                    raise InputError(source, None, "missing: run `pipeline study run` or `study reproduce`")
            path = write_study_review(*(pd.read_parquet(s) for s in sources), path)
    elif args.session is not None:
        from pipeline.jobs import review_path, review_session, review_sources
        from pipeline.session import load_session

        refresh = f"pipeline review {args.session} --out {args.out}"
        if args.serve:
            session = load_session(args.session, study, check_files=False)
            path, sources = review_path(args.out, session), review_sources(args.out, session)
        else:
            result = review_session(study, prepare_session(args.session, study), args.out)
            for warning in result.warnings:
                console.print(f"[yellow]note:[/] {warning}")
            path = result.path
    else:
        raise InputError(None, "review", "give a SESSION or --study OUT")
    if args.serve:
        return serve_review(path, sources, refresh)
    console.print(f"review written: {path}")
    if args.open:
        console.print(open_viewer(path, serve_command=f"{refresh} --serve"))
    return 0


def serve_review(path: Path, sources: list[Path], refresh: str) -> int:
    """Serve an existing review on 127.0.0.1 until Ctrl-C or SIGTERM; never write it."""
    from pipeline.review import serve, stale_inputs, wait_until_stopped

    if not path.is_file():
        raise InputError(path, None, f"missing: run `{refresh}` first (--serve only serves)")
    stale = stale_inputs(path, sources)
    if stale:
        more = f" (and {len(stale) - 1} more)" if len(stale) > 1 else ""
        console.print(f"[yellow]note:[/] {path} is older than {stale[0]}{more}: it does not show "
                      f"their latest contents; refresh it with `{refresh}`", soft_wrap=True)
    with serve(path) as viewer:
        console.print(f"serving {path} on 127.0.0.1 only: {viewer.url}", soft_wrap=True)
        console.print("nothing leaves this machine; Ctrl-C (or SIGTERM) stops the server", soft_wrap=True)
        outcome = wait_until_stopped(viewer)
    console.print(outcome)
    return 0 if outcome.startswith("stopped") else 1


def cmd_correct(args: argparse.Namespace) -> int:
    from pipeline.jobs import correct_session
    from pipeline.session import load_session
    from pipeline.video.corrections import Change

    study = load_study(args.study)
    session = load_session(args.session, study, check_files=False)
    change = Change.from_options(args.task, args.step, action=args.action, insert=args.insert,
                                 delete=args.delete, t_start=args.t_start, t_end=args.t_end)
    edited = correct_session(study, session, args.out, change)
    console.print(f"{edited.path}: {edited.summary}", soft_wrap=True)
    if not edited.table_current:
        console.print(f"[yellow]note:[/] the actions table of '{args.task}' does not show {edited.path.name} "
                      "as it was yet: steps were numbered as the file gives them", soft_wrap=True)
    if edited.renumbered or not edited.table_current:
        console.print(f"'{args.task}' as {edited.path.name} now gives it (the step numbers to use next):")
        console.print("\n".join(edited.numbered()), soft_wrap=True, markup=False)
    refresh = f"pipeline run {args.session} --out {args.out}"
    if edited.pending:
        console.print(f"[yellow]note:[/] the '{args.task}' sequence is not feasible yet, {edited.pending}. "
                      f"Correct the steps it depends on (`pipeline correct` again), then refresh with "
                      f"`{refresh}`", soft_wrap=True)
    else:
        console.print(f"refresh the outputs with `{refresh}` (segment, transfer and review are redone; "
                      "ingest and detect are up to date)", soft_wrap=True)
    return 0


def print_run_summary(study: Study, session: Session, out: Path, tables: TransferTables | None,
                      review: object) -> None:
    from pipeline.jobs import mcap_path, output_path, recording_dir

    console.rule(f"{session.participant}: summary")
    for task in session.recordings:
        actions = output_path(out, session, task, "actions.parquet")
        if actions.is_file():
            frame = pd.read_parquet(actions)
            flagged = frame[frame["flags"].map(len) > 0]
            console.print(f"{task}: {len(frame)} steps found, {len(flagged)} flagged"
                          + (f" (steps {', '.join(map(str, flagged.step))})" if len(flagged) else ""))
    if tables is not None:
        weights = tables.weights.set_index("method")
        console.print("weights: " + "; ".join(
            f"{m} " + ", ".join(f"{f}={weights.loc[m, f]:.2f}" for f in FEATURE_NAMES)
            for m in weights.index))
        predictions = tables.predictions
        table = Table(title=f"{session.participant}: next-action prediction, actual task")
        for column in ("step", "true action", "paper", "maxent", "random actions", "random weights"):
            table.add_column(column, justify="right" if column == "step" else "left")
        by = {m: predictions[predictions.method == m].set_index("step") for m in predictions.method.unique()}
        for step in by["paper"].index:
            true = int(by["paper"].loc[step, "true_action"])
            cells = [f"{by[m].loc[step, 'accuracy']:.2f}" for m in ("paper", "maxent", "random_actions",
                                                                     "random_weights")]
            table.add_row(str(step), f"{true} {study.actual.actions[true].name}", *cells)
        console.print(table)
        console.print("mean accuracy: " + ", ".join(
            f"{m} {by[m].accuracy.mean():.3f}" for m in by))
        truth = session.root / "truth_weights.csv"
        if session.simulated is not None and truth.is_file():
            print_truth_comparison(tables.weights, truth)
    folder = recording_dir(out, session)
    console.print("outputs:")
    for task in session.recordings:
        mcap = mcap_path(out, session, task)
        if mcap.is_file():
            console.print(f"  {mcap}  (open in Foxglove, or: rerun {mcap})")
    for path in sorted(folder.glob("*.parquet")):
        console.print(f"  {path}  (duckdb -c \"select * from '{path}'\")")
    review_path = getattr(review, "path", None)
    if review_path:
        console.print(f"  {review_path}  (rerun {review_path})")


def cmd_simulate_session(args: argparse.Namespace) -> int:
    from pipeline.simulate.session import simulate_session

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
        manifest = simulate_session(study, args.out, args.participant, simulated,
                                    sequences=sequences or None, progress=progress_bars(progress))
    console.print(f"simulated session written: {manifest}")
    return 0


HANDLERS = {
    ("ingest", None): cmd_ingest,
    ("detect", None): cmd_detect,
    ("segment", None): cmd_segment,
    ("review", None): cmd_review,
    ("correct", None): cmd_correct,
    ("study", "run"): cmd_study_run,
    ("run", None): cmd_run,
    ("simulate", "session"): cmd_simulate_session,
    ("study", "reproduce"): cmd_study_reproduce,
    ("simulate", "study"): cmd_simulate_study,
}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    sub = getattr(args, f"{args.command}_command", None)
    try:
        return HANDLERS[(args.command, sub)](args)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
