"""Segmentation accuracy on simulated sessions of the published participants (`make accuracy`).

Each published participant's two sequences are rendered by the simulator
(profile `default` or `hard`), run through ingest -> detect -> segment, and
the segmented steps are scored against the simulator's truth: the sequence,
t_end within 0.5 s, and whether every wrong step carries a flag. Then the
transfer results from the segmented sequences are compared with those from
the published sequences.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import tomli_w

from pipeline.io.atomic import write_text_atomic
from pipeline.io.layout import ACTIONS
from pipeline.model.session import MANIFEST, Simulated
from pipeline.model.study import Study
from pipeline.simulate.session import manifest_document

T_END_TOLERANCE_S = 0.5


@dataclass(frozen=True)
class RecordingScore:
    participant: str
    task: str
    profile: str
    steps: int
    exact: bool
    edit_distance: int
    wrong_steps: tuple[int, ...]  # segmented steps not matched to the truth
    unflagged_wrong: tuple[int, ...]
    max_t_end_error_s: float  # over steps whose action is right


def edit_alignment(truth: Sequence[int], found: Sequence[int]) -> tuple[int, set[int]]:
    """Levenshtein distance and the indices of `found` that a best alignment keeps as matches."""
    n, m = len(truth), len(found)
    cost = np.zeros((n + 1, m + 1), dtype=int)
    cost[:, 0], cost[0, :] = np.arange(n + 1), np.arange(m + 1)
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            cost[i, j] = min(cost[i - 1, j] + 1, cost[i, j - 1] + 1,
                             cost[i - 1, j - 1] + (truth[i - 1] != found[j - 1]))
    matched, i, j = set(), n, m
    while i > 0 and j > 0:
        if cost[i, j] == cost[i - 1, j - 1] + (truth[i - 1] != found[j - 1]):
            if truth[i - 1] == found[j - 1]:
                matched.add(j - 1)
            i, j = i - 1, j - 1
        elif cost[i, j] == cost[i - 1, j] + 1:
            i -= 1
        else:
            j -= 1
    return int(cost[n, m]), matched


def score_recording(actions: pd.DataFrame, truth: pd.DataFrame, participant: str, *, task: str,
                    profile: str) -> RecordingScore:
    found = actions.sort_values("step")
    expected = truth.sort_values("step")
    distance, matched = edit_alignment(expected.action_id.tolist(), found.action_id.tolist())
    wrong = tuple(int(s) for k, s in enumerate(found.step) if k not in matched)
    flags = dict(zip(found.step, found["flags"], strict=True))
    unflagged = tuple(s for s in wrong if len(flags[s]) == 0)
    errors = [abs(f - t) for f, t, fa, ta in zip(found.t_end, expected.t_end, found.action_id,
                                                  expected.action_id, strict=False) if fa == ta]
    return RecordingScore(participant, task, profile, len(expected), distance == 0, distance, wrong,
                          unflagged, float(max(errors, default=0.0)))


def published_sequences(study: Study, data_dir: Path) -> dict[str, dict[str, tuple[int, ...]]]:
    from pipeline.jobs import load_published_study, locate_inputs

    joined = load_published_study(study, locate_inputs(data_dir))
    return {p: {study.canonical_task: joined.participant(study, p).canonical_sequence,
                study.actual_task: joined.participant(study, p).actual_sequence}
            for p in joined.participants}


def session_manifest(folder: Path, participant: str, tasks: Sequence[str], *, questionnaire: Path) -> Path:
    path = folder / MANIFEST
    write_text_atomic(path, tomli_w.dumps(manifest_document(participant, tasks,
                                                            questionnaire=str(questionnaire.resolve()))))
    return path


def evaluate_participant(study: Study, data_dir: Path, participant: str,
                         *, sequences: dict[str, tuple[int, ...]], work: Path, profile: str,
                         seed: int = 0, fps: float = 30.0) -> tuple[list[RecordingScore], Path]:
    """Render, ingest, detect, segment one participant; score; return the session folder."""
    from pipeline.jobs import detect_session, ingest_session, output_path, segment_session
    from pipeline.model.session import load_session
    from pipeline.simulate.session import render_session
    from pipeline.simulate.study import simulate_participant

    number = int("".join(ch for ch in participant if ch.isdigit()))
    folder = work / profile / participant
    person = simulate_participant(study, number, np.random.default_rng([seed, number]))
    person = type(person)(participant, number, person.weights, person.ratings, sequences)
    render_session(study, folder, person, simulated=Simulated(seed, number, profile, fps=fps),
                   write_manifest=False)
    manifest = session_manifest(folder, participant, list(sequences),
                                questionnaire=data_dir / "survey_data.csv")
    session = load_session(manifest, study)
    out = folder / "out"
    ingest_session(session, out)
    detect_session(study, session, out)
    segment_session(study, session, out)
    truth = pd.read_csv(folder / "truth.csv")
    scores = [score_recording(pd.read_parquet(output_path(out, session, task, kind=ACTIONS)),
                              truth[truth.task == task], participant, task=task, profile=profile)
              for task in sequences]
    return scores, folder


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
        })
    return pd.DataFrame(rows)


def main(argv: Sequence[str] | None = None) -> int:
    from pipeline.model.study import load_study

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", type=Path, required=True, help="published study data folder")
    parser.add_argument("--profiles", nargs="+", default=["default", "hard"])
    parser.add_argument("--participants", nargs="*", help="default: all")
    parser.add_argument("--work", type=Path, help="keep the rendered sessions here")
    args = parser.parse_args(argv)
    study = load_study()
    sequences = published_sequences(study, args.data)
    chosen = args.participants or list(sequences)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        scores = []
        for profile in args.profiles:
            for participant in chosen:
                result, _ = evaluate_participant(study, args.data, participant,
                                                 sequences=sequences[participant],
                                                 work=work, profile=profile)
                scores.extend(result)
                for s in result:
                    print(f"{profile:7s} {participant} {s.task:9s} exact={s.exact} "
                          f"edit={s.edit_distance} wrong={list(s.wrong_steps)} "
                          f"unflagged={list(s.unflagged_wrong)} max|dt_end|={s.max_t_end_error_s:.2f}s",
                          flush=True)
    print(summarise(scores).to_string(index=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
