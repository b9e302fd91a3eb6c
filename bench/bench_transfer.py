"""Preference transfer speed, against a plain dictionary-based value iteration."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import best_time, print_rows, row
from pipeline.join.stage import ParticipantData
from pipeline.model.study import Study, load_study
from pipeline.model.tasks import build_task_graph
from pipeline.simulate.study import simulate_participant, simulate_study
from pipeline.transfer import reference
from pipeline.transfer.features import state_features
from pipeline.transfer.irl import fit_weights
from pipeline.transfer.planning import value_iteration
from pipeline.transfer.predict import predict_sequence

ROOT = Path(__file__).resolve().parents[1]


def study_data() -> Path | None:
    path = Path(os.environ.get("STUDY_DATA", ROOT.parent / "shared" / "study-2022"))
    return path if (path / "survey_data.csv").is_file() else None


def participant_for_fitting(study: Study, rng: np.random.Generator) -> ParticipantData:
    """P04 of the published study when it is here (40 iterations), else a synthetic one."""
    data_dir = study_data()
    if data_dir is not None:
        from pipeline.jobs.reproduce import load_published_study, locate_inputs

        return load_published_study(study, locate_inputs(data_dir)).participant(study, "P04")
    person = simulate_participant(study, 1, rng)
    return ParticipantData("P01", person.ratings["canonical"][:, :2].astype(float),
                           person.ratings["actual"][:, :2].astype(float),
                           person.sequences["canonical"], person.sequences["actual"])


def run() -> list[dict[str, Any]]:
    study = load_study(ROOT / "sessions" / "study.toml")
    graph = build_task_graph(study.actual)
    rng = np.random.default_rng(0)
    phi = state_features(graph, rng.integers(1, 8, size=(8, 2)))
    weights = rng.random((100, 6))
    reward = phi @ weights[0]

    # Naive: dict of state tuples, one state at a time, as research code commonly does.
    naive_graph = reference.successors(study.actual)
    keyed = {s: reward[graph.index[(*s[0], s[1], s[2])]] for s in naive_graph}
    naive = best_time(lambda: reference.value_iteration(naive_graph, keyed.__getitem__), repeat=3)
    single = best_time(lambda: value_iteration(graph, reward), number=50)
    rewards = phi @ weights.T
    batch = best_time(lambda: value_iteration(graph, rewards), number=10)

    data = participant_for_fitting(study, rng)
    canonical = build_task_graph(study.canonical)
    phi_c = state_features(canonical, data.canonical_ratings)
    phi_a = state_features(graph, data.actual_ratings)

    def fit_and_predict() -> None:
        fit = fit_weights(canonical, phi_c, data.canonical_sequence, method="paper")
        predict_sequence(graph, phi_a, fit.weights, data.actual_sequence)

    fit_time = best_time(fit_and_predict, number=5)
    iterations = fit_weights(canonical, phi_c, data.canonical_sequence, method="paper").iterations

    with tempfile.TemporaryDirectory() as tmp:
        data_dir = study_data()
        label = "published 19 participants"
        if data_dir is None:
            data_dir, label = Path(tmp) / "data", "synthetic 19 participants"
            simulate_study(study, data_dir, 19, seed=0)
        cli = [sys.executable, "-m", "pipeline.cli", "study", "reproduce", "--data",
               str(data_dir), "--out", str(Path(tmp) / "out")]
        start_only = best_time(lambda: subprocess.run([sys.executable, "-c", "pass"], check=True),
                               repeat=3)
        runs = {"default": [], "adaptive": ["--adaptive"], "one worker": ["--workers", "1"]}
        walls: dict[str, list[float]] = {kind: [] for kind in runs}
        for _ in range(3):  # interleaved, so all see the same load
            for kind, extra in runs.items():
                t0 = time.perf_counter()
                subprocess.run(cli + extra, check=True, capture_output=True)
                walls[kind].append(time.perf_counter() - t0)
        wall, wall_adaptive, wall_one = (min(walls[kind]) for kind in runs)

    return [
        row("naive dict value iteration, actual task", naive * 1e3, "ms/reward"),
        row("value iteration, actual task (3224 states)", single * 1e3, "ms/reward",
            "naive dict value iteration, actual task", naive / single, "<= 1 ms"),
        row("value iteration, batch of 100 rewards", batch * 1e3, "ms/batch",
            "naive dict value iteration, actual task", 100 * naive / batch, "<= 20 ms"),
        row(f"fit (paper, {iterations} iterations) + predict {data.participant}", fit_time * 1e3, "ms",
            "naive dict value iteration, actual task", naive / fit_time, "<= 10 ms"),
        row("python start-up (python -c pass)", start_only, "s"),
        row(f"study reproduce --workers 1, {label}", wall_one, "s wall",
            "python start-up (python -c pass)", wall_one / start_only, "printed"),
        row(f"study reproduce, {label}, paper, maxent, oracle, 100 trials", wall, "s wall",
            f"study reproduce --workers 1, {label}", wall_one / wall, "<= 3 s"),
        row(f"study reproduce --adaptive, {label} (+ adaptive, hindsight)", wall_adaptive, "s wall",
            f"study reproduce, {label}, paper, maxent, oracle, 100 trials", wall_adaptive / wall,
            "printed"),
    ]


if __name__ == "__main__":
    print_rows(run())
