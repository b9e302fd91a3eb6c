"""The transfer stage: fit on the canonical task, predict the actual task, compare baselines."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline.join import JoinedStudy, ParticipantData
from pipeline.study import Study
from pipeline.tasks import build_task_graph
from pipeline.transfer.baselines import participant_rng, random_actions, random_weights
from pipeline.transfer.features import FEATURE_NAMES, state_features
from pipeline.transfer.irl import METHODS, FitResult, fit_weights
from pipeline.transfer.predict import StepPredictions, predict_sequence
from pipeline.transfer.stats import paired_test, summarise

BASELINES = ("random_actions", "random_weights")


@dataclass(frozen=True)
class TransferConfig:
    methods: tuple[str, ...] = METHODS
    trials: int = 100
    seed: int = 0
    lr0: float = 0.6
    tol: float = 1e-3
    max_iter: int = 10_000

    def as_dict(self) -> dict[str, object]:
        return {"methods": list(self.methods), "trials": self.trials, "seed": self.seed,
                "lr0": self.lr0, "tol": self.tol, "max_iter": self.max_iter}


@dataclass(frozen=True)
class ParticipantTransfer:
    participant: str
    fits: dict[str, FitResult]
    predictions: dict[str, StepPredictions]  # methods and baselines
    # task key -> the demonstrated sequence (T,) and the features (T, 6) of the state each step reaches
    sequences: dict[str, tuple[int, ...]] = field(default_factory=dict)
    features: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class TransferTables:
    weights: pd.DataFrame
    predictions: pd.DataFrame
    summary: pd.DataFrame
    tests: pd.DataFrame
    participants: list[ParticipantTransfer] = field(repr=False)
    features: pd.DataFrame = field(default_factory=pd.DataFrame, repr=False)  # the `features` table


def transfer_participant(study: Study, data: ParticipantData,
                         config: TransferConfig) -> ParticipantTransfer:
    canonical = build_task_graph(study.canonical)
    actual = build_task_graph(study.actual)
    phi_canonical = state_features(canonical, data.canonical_ratings)
    phi_actual = state_features(actual, data.actual_ratings)
    fits = {m: fit_weights(canonical, phi_canonical, data.canonical_sequence, m,  # type: ignore[arg-type]
                           lr0=config.lr0, tol=config.tol, max_iter=config.max_iter)
            for m in config.methods}
    predictions = {m: predict_sequence(actual, phi_actual, fit.weights, data.actual_sequence)
                   for m, fit in fits.items()}
    predictions["random_actions"] = random_actions(actual, data.actual_sequence)
    predictions["random_weights"] = random_weights(
        actual, phi_actual, data.actual_sequence,
        participant_rng(config.seed, data.participant), config.trials)
    sequences = {study.canonical_task: data.canonical_sequence, study.actual_task: data.actual_sequence}
    features = {study.canonical_task: phi_canonical[canonical.path(data.canonical_sequence)[1:]],
                study.actual_task: phi_actual[actual.path(data.actual_sequence)[1:]]}
    return ParticipantTransfer(data.participant, fits, predictions, sequences, features)


def _weights_rows(result: ParticipantTransfer) -> list[dict[str, object]]:
    return [{"participant": result.participant, "method": method,
             **dict(zip(FEATURE_NAMES, map(float, fit.weights), strict=True)),
             "iterations": fit.iterations, "converged": fit.converged}
            for method, fit in result.fits.items()]


def _prediction_rows(result: ParticipantTransfer) -> list[dict[str, object]]:
    rows = []
    for method, pred in result.predictions.items():
        for step, (true, predicted, accuracy) in enumerate(
                zip(pred.true_action, pred.predicted, pred.accuracy, strict=True)):
            q = pred.q_values[step]
            rows.append({"participant": result.participant, "method": method, "step": step,
                         "true_action": int(true), "predicted": [int(a) for a in predicted],
                         "accuracy": float(accuracy),
                         "q_values": None if np.isnan(q).all() else [float(v) for v in q]})
    return rows


def _feature_rows(result: ParticipantTransfer) -> list[dict[str, object]]:
    return [{"participant": result.participant, "task": task, "step": step, "action_id": int(action),
             **dict(zip(FEATURE_NAMES, map(float, result.features[task][step]), strict=True))}
            for task, sequence in result.sequences.items() for step, action in enumerate(sequence)]


def tabulate(results: list[ParticipantTransfer], config: TransferConfig) -> TransferTables:
    """Per-participant results -> the four study tables, and the `features` table."""
    weights = pd.DataFrame([row for r in results for row in _weights_rows(r)],
                           columns=["participant", "method", *FEATURE_NAMES, "iterations",
                                    "converged"])
    predictions = pd.DataFrame([row for r in results for row in _prediction_rows(r)],
                               columns=["participant", "method", "step", "true_action",
                                        "predicted", "accuracy", "q_values"])
    summary, tests = summarise_predictions(predictions, config.methods)
    features = pd.DataFrame([row for r in results for row in _feature_rows(r)],
                            columns=["participant", "task", "step", "action_id", *FEATURE_NAMES])
    return TransferTables(weights, predictions, summary, tests, results, features)


def summarise_predictions(predictions: pd.DataFrame,
                          methods: tuple[str, ...] = METHODS) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The summary and t-test tables from a predictions table (any set of participants)."""
    everything = [*methods, *BASELINES]
    accuracy = {m: predictions[predictions.method == m]
                .pivot(index="participant", columns="step", values="accuracy")
                .sort_index().to_numpy() for m in everything}
    summary = pd.DataFrame([vars(summarise(m, accuracy[m])) for m in everything])
    tests = pd.DataFrame([vars(paired_test(m, b, accuracy[m], accuracy[b]))
                          for m in methods for b in BASELINES],
                         columns=["method", "baseline", "t", "df", "p"])
    return summary, tests


def transfer_study(study: Study, joined: JoinedStudy, config: TransferConfig) -> TransferTables:
    results = [transfer_participant(study, joined.participant(study, p), config)
               for p in joined.participants]
    return tabulate(results, config)
