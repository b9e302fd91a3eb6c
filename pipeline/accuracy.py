"""The accuracy harness (`make accuracy`), the layer above jobs: segmentation accuracy on
simulated sessions of the published participants.

Each published participant's two sequences are rendered by the simulator
(profile `default`, `hard` or `real`), run through ingest -> detect -> segment, and
the segmented steps are scored against the simulator's truth: the sequence,
t_start and t_end within 0.5 s (a step whose action is right but a time is further off is
wrong too: "mistimed"), and whether every wrong step carries a flag. Then the
transfer results from the segmented sequences are compared with those from
the published sequences.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import tomli_w

from pipeline.io import doc_blocks
from pipeline.io.atomic import write_text_atomic
from pipeline.io.processes import machine_workers, process_map
from pipeline.model.errors import InputError, OutputError
from pipeline.model.session import MANIFEST, Intrinsics, Simulated
from pipeline.model.study import Study
from pipeline.simulate import (  # noqa: F401 (the scores, re-exported for the harness's users)
    T_END_TOLERANCE_S,
    TIME_TOLERANCE_S,
    RecordingScore,
    edit_alignment,
    manifest_document,
    matched_pairs,
    score_recording,
    session_camera,
)

PROFILES = ("default", "hard", "real")
BLOCK = "make accuracy"
# The checkout's page; an installed package has none (then a run only prints, unless --page).
PAGE = Path(__file__).resolve().parents[1] / "docs" / "performance.md"
COLUMNS = ("profile", "recordings", "exact sequences", "steps right (edit distance)", "wrong steps",
           "wrong and unflagged", "max t_end error (s)")



def published_sequences(study: Study, data_dir: Path) -> dict[str, dict[str, tuple[int, ...]]]:
    from pipeline.jobs import load_published_study, locate_inputs

    joined = load_published_study(study, locate_inputs(data_dir))
    return {p: {study.canonical_task: joined.participant(study, p).canonical_sequence,
                study.actual_task: joined.participant(study, p).actual_sequence}
            for p in joined.participants}


def session_manifest(folder: Path, participant: str, tasks: Sequence[str], *, questionnaire: Path,
                     camera: Intrinsics | None = None) -> Path:
    path = folder / MANIFEST
    write_text_atomic(path, tomli_w.dumps(manifest_document(participant, tasks,
                                                            questionnaire=str(questionnaire.resolve()),
                                                            camera=camera)))
    return path


def evaluate_participant(study: Study, data_dir: Path, participant: str,
                         *, sequences: dict[str, tuple[int, ...]], work: Path, profile: str,
                         seed: int = 0, fps: float = 30.0, width: int = 1280, height: int = 720,
                         effects: tuple[str, ...] | None = None, detect_workers: int = 2
                         ) -> tuple[list[RecordingScore], Path]:
    """Render, ingest, detect (over `detect_workers` processes; the detections do not depend
    on it), segment one participant; score; return the session folder."""
    from pipeline.jobs import catalog, detect_session, ingest_session, segment_session
    from pipeline.model.session import load_session
    from pipeline.simulate import render_session, simulate_participant

    number = int("".join(ch for ch in participant if ch.isdigit()))
    folder = work / profile / participant
    person = simulate_participant(study, number, np.random.default_rng([seed, number]))
    person = type(person)(participant, number, person.weights, person.ratings, sequences)
    simulated = Simulated(seed, number, profile, width=width, height=height, fps=fps, effects=effects)
    render_session(study, folder, person, simulated=simulated, write_manifest=False)
    # a lens (the real profile's) is told to detect, as a lab would from `pipeline calibrate`
    manifest = session_manifest(folder, participant, list(sequences),
                                questionnaire=data_dir / "survey_data.csv",
                                camera=session_camera(study, simulated, number))
    session = load_session(manifest, study)
    out = folder / "out"
    failed = run_stages(list(sequences), stages=(
        lambda tasks: ingest_session(session, out, tasks=tasks),
        lambda tasks: detect_session(study, session, out, workers=detect_workers, tasks=tasks),
        lambda tasks: segment_session(study, session, out, tasks=tasks)))
    truth = pd.read_csv(folder / "truth.csv")
    scores = []
    for task in sequences:
        if task in failed:
            _say(f"{profile:7s} {participant} {task:9s} failed: {failed[task]}")
        found = NO_ACTIONS if task in failed else pd.read_parquet(catalog.path("actions", out, session, task))
        scores.append(score_recording(found, truth[truth.task == task], participant, task=task,
                                      profile=profile))
    return scores, folder


# A recording a stage failed on has no steps: not exact, every true step missed, none of them
# a confident wrong step (the failure is reported, not a result).
NO_ACTIONS = pd.DataFrame({"step": pd.Series(dtype="int64"), "action_id": pd.Series(dtype="int64"),
                           "t_start": pd.Series(dtype="float64"), "t_end": pd.Series(dtype="float64"),
                           "flags": pd.Series(dtype="object")})


def run_stages(tasks: list[str], *, stages: Sequence[Callable[[list[str]], list[Any]]]
               ) -> dict[str, str]:
    """Each stage (called with the recordings' tasks) on the recordings no earlier stage failed
    on; {task: the failure's line}. A run of 114 recordings goes on past one that a stage
    cannot handle (it is scored as missed) instead of stopping with the first."""
    from pipeline.jobs import FAILED

    failed: dict[str, str] = {}
    for stage in stages:
        for outcome in stage([t for t in tasks if t not in failed]):
            if outcome.state == FAILED and outcome.recording:
                failed[outcome.recording] = f"{outcome.stage}: {outcome.error}"
    return failed


def score_line(s: RecordingScore) -> str:
    """One recording's scores as the run prints them."""
    return (f"{s.profile:7s} {s.participant} {s.task:9s} exact={s.exact} "
            f"edit={s.edit_distance} wrong={list(s.wrong_steps)} "
            f"unflagged={list(s.unflagged_wrong)} mistimed={list(s.mistimed_steps)} "
            f"mistimed_unflagged={list(s.unflagged_mistimed)} "
            f"max|dt_start|={s.max_t_start_error_s:.2f}s "
            f"max|dt_end|={s.max_t_end_error_s:.2f}s "
            f"uncertain_time={list(s.uncertain_steps)}")


def _evaluate_and_print(job: tuple[Study, Path, str, dict[str, tuple[int, ...]], Path, str, int]
                        ) -> list[RecordingScore]:
    """One participant of one profile (in a worker process, or not), its lines printed as it
    finishes: a run of an hour says how far it is."""
    study, data_dir, participant, sequences, work, profile, detect_workers = job
    scores, _ = evaluate_participant(study, data_dir, participant, sequences=sequences, work=work,
                                     profile=profile, detect_workers=detect_workers)
    _say("\n".join(score_line(s) for s in scores))
    return scores


def _say(text: str) -> None:
    """`text` and its newline in one write: lines of workers side by side never interleave."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def summarise(scores: Sequence[RecordingScore]) -> pd.DataFrame:
    rows = []
    for profile in sorted({s.profile for s in scores}):
        mine = [s for s in scores if s.profile == profile]
        steps = sum(s.steps for s in mine)
        rows.append({
            "profile": profile, "recordings": len(mine),
            "exact sequences": sum(s.exact for s in mine),
            "steps right (edit distance)": 1 - sum(s.edit_distance for s in mine) / steps,
            "wrong steps": sum(len(s.wrong_steps) for s in mine),
            "wrong and unflagged": sum(len(s.unflagged_wrong) for s in mine),
            "max t_end error (s)": max(s.max_t_end_error_s for s in mine),
            # not columns of the page's block yet (its layout is parsed back): printed only
            "mistimed steps": sum(len(s.mistimed_steps) for s in mine),
            "mistimed and unflagged": sum(len(s.unflagged_mistimed) for s in mine),
            "max t_start error (s)": max(s.max_t_start_error_s for s in mine),
            "flagged uncertain_time": sum(len(s.uncertain_steps) for s in mine) / steps,
        })
    return pd.DataFrame(rows)


def accuracy_block(summary: pd.DataFrame, run: doc_blocks.RunInfo) -> str:
    """The page's block: the run, then one row per profile (`summarise`)."""
    rows = [[f"`{r['profile']}`", str(r["recordings"]), str(r["exact sequences"]),
             f"{doc_blocks.number(100 * r['steps right (edit distance)'])} %", str(r["wrong steps"]),
             str(r["wrong and unflagged"]), f"{r['max t_end error (s)']:.2f}"]
            for r in summary.to_dict("records")]
    return "\n".join([*run.lines(), "", *doc_blocks.markdown_table(COLUMNS, rows)]) + "\n"


def parse_accuracy_block(body: str, *, page: str | Path = "page") -> tuple[doc_blocks.RunInfo, pd.DataFrame]:
    """What `accuracy_block` wrote, read back (InputError for anything else)."""
    run, _, table = body.strip("\n").partition("\n\n")
    columns, rows = doc_blocks.parse_table(table.splitlines(), page=page)
    if tuple(columns) != COLUMNS:
        raise InputError(page, BLOCK, f"columns {columns}, expected {list(COLUMNS)}")
    try:
        records = [{"profile": profile.strip("`"), "recordings": int(n), "exact sequences": int(exact),
                    "steps right (edit distance)": doc_blocks.parse_number(right.removesuffix(" %")) / 100,
                    "wrong steps": int(wrong), "wrong and unflagged": int(unflagged),
                    "max t_end error (s)": float(t_end)}
                   for profile, n, exact, right, wrong, unflagged, t_end in rows]
    except ValueError as exc:
        raise InputError(page, BLOCK, f"not a number: {exc}") from None
    return doc_blocks.parse_run(run.splitlines(), page=page), pd.DataFrame(records, columns=list(COLUMNS))


def main(argv: Sequence[str] | None = None) -> int:
    from pipeline.model.study import load_study

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", type=Path, required=True, help="published study data folder")
    parser.add_argument("--profiles", nargs="+", default=list(PROFILES))
    parser.add_argument("--participants", nargs="*", help="default: all")
    parser.add_argument("--work", type=Path, help="keep the rendered sessions here")
    parser.add_argument("--workers", type=int, default=machine_workers(),
                        help="participants evaluated at once, each in a process of its own (default: "
                             "one per core); the scores do not depend on it")
    parser.add_argument("--no-write", action="store_true", help="print only; leave the page as it is")
    parser.add_argument("--page", type=Path, help=f"the page whose `{BLOCK}` block a whole run rewrites "
                                                  "(default: docs/performance.md of this checkout)")
    args = parser.parse_args(argv)
    study = load_study()
    page = None if args.no_write else args.page or (PAGE if PAGE.is_file() else None)
    try:
        if page is not None:  # refused now rather than after 40 minutes of rendering
            doc_blocks.read_page(page, BLOCK)
        sequences = published_sequences(study, args.data)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    chosen = args.participants or list(sequences)
    whole = set(chosen) == set(sequences) and sorted(args.profiles) == sorted(PROFILES)
    command = doc_blocks.command_line(["python", "-m", "pipeline.accuracy"], argv,
                                      make_target="accuracy", settings=("STUDY_DATA",))
    start, at_start = doc_blocks.now(), doc_blocks.machine()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        # participants side by side each detect in one process: no more processes than cores
        detect_workers = 1 if args.workers > 1 else machine_workers()
        jobs = [(study, args.data, participant, sequences[participant], work, profile, detect_workers)
                for profile in args.profiles for participant in chosen]
        scores = [s for result in process_map(_evaluate_and_print, jobs, workers=args.workers)
                  for s in result]
    summary = summarise(scores)
    print(summary.to_string(index=False))
    if page is None:
        return 0
    if not whole:
        print(f"{page} not written: a run of some participants or profiles")
        return 0
    run = doc_blocks.RunInfo(doc_blocks.date_range(start, doc_blocks.now()), at_start, command)
    try:
        doc_blocks.write_block(page, BLOCK, accuracy_block(summary, run))
    except (InputError, OutputError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote the accuracy table into {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
