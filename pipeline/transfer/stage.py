"""The transfer stage: fit on the canonical task, predict the actual task, compare baselines.

Beside the transferred methods and the baselines, the methods beyond the paper
(appended after the baselines, so the paper's rows keep their places):
`oracle` (irl on the actual demonstration itself, oracle.py), and, with
`TransferConfig.adaptive`, `adaptive` (online Bayesian update from the
transferred weights, adaptive.py; hyperparameters by leave-one-participant-out
cross-validation over the study, or fixed from study.toml) and `hindsight`
(the best of adaptive's particles over the whole demonstration).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np
import pandas as pd

from pipeline.io.processes import process_map
from pipeline.join import JoinedStudy, ParticipantData
from pipeline.model.errors import InputError
from pipeline.model.study import Study
from pipeline.model.tasks import build_task_graph
from pipeline.transfer import adaptive as online
from pipeline.transfer.baselines import baseline_rng, random_actions, random_weights
from pipeline.transfer.features import FEATURE_NAMES, state_features
from pipeline.transfer.irl import METHODS, FitResult, fit_weights
from pipeline.transfer.oracle import accuracy_gap, fit_oracle
from pipeline.transfer.predict import StepPredictions, predict_sequence
from pipeline.transfer.stats import paired_test, summarise

BASELINES = ("random_actions", "random_weights")
# Methods beyond the paper, in table order; each is also tested against `paper`.
BEYOND = ("oracle", "adaptive", "hindsight")
# Fitted on the very actual-task demonstration they are scored on: references (ceilings) for
# the transfer, not predictions of it. (`adaptive` only sees the steps before the one it predicts.)
REFERENCES = ("oracle", "hindsight")
REFERENCE = "paper"  # what `adaptive` starts from and what the methods beyond it are tested against
HYPERPARAMETER_COLUMNS = ["participant", "method", "temperature", "prior_width", "source",
                          "training_participants", "training_accuracy"]


@dataclass(frozen=True)
class TransferConfig:
    methods: tuple[str, ...] = METHODS
    trials: int = 100
    seed: int = 0
    lr0: float = 0.6
    tol: float = 1e-3
    max_iter: int = 10_000
    oracle: bool = True
    # None: no `adaptive`/`hindsight`. Its `fixed` set: those hyperparameters for every
    # participant (a single session, from study.toml); unset: chosen per participant by
    # leave-one-participant-out cross-validation over the study.
    adaptive: online.AdaptiveConfig | None = None

    def as_dict(self) -> dict[str, object]:
        return {"methods": list(self.methods), "trials": self.trials, "seed": self.seed,
                "lr0": self.lr0, "tol": self.tol, "max_iter": self.max_iter, "oracle": self.oracle,
                "adaptive": None if self.adaptive is None else self.adaptive.as_dict()}


@dataclass(frozen=True)
class ParticipantTransfer:
    participant: str
    fits: dict[str, FitResult]
    predictions: dict[str, StepPredictions]  # methods, baselines, then the methods beyond
    particles: online.ParticleSet | None = field(default=None, repr=False)
    hyperparameters: dict[str, object] | None = None  # the row `adaptive` was scored with
    # task key -> the demonstrated sequence (T,) and the features (T, 6) of the state each step reaches
    sequences: dict[str, tuple[int, ...]] = field(default_factory=dict)
    features: dict[str, np.ndarray] = field(default_factory=dict, repr=False)


@dataclass(frozen=True)
class TransferTables:
    weights: pd.DataFrame
    predictions: pd.DataFrame
    summary: pd.DataFrame
    tests: pd.DataFrame
    participants: list[ParticipantTransfer] = field(repr=False)
    hyperparameters: pd.DataFrame | None = None  # with `adaptive` only
    features: pd.DataFrame = field(default_factory=pd.DataFrame, repr=False)  # the `features` table


def transfer_participant(study: Study, data: ParticipantData,
                         config: TransferConfig) -> ParticipantTransfer:
    canonical = build_task_graph(study.canonical)
    actual = build_task_graph(study.actual)
    phi_canonical = state_features(canonical, data.canonical_ratings)
    phi_actual = state_features(actual, data.actual_ratings)
    fits = {m: fit_weights(canonical, phi_canonical, data.canonical_sequence, method=m,  # type: ignore[arg-type]
                           lr0=config.lr0, tol=config.tol, max_iter=config.max_iter)
            for m in config.methods}
    predictions = {m: predict_sequence(actual, phi_actual, fit.weights, data.actual_sequence)
                   for m, fit in fits.items()}
    predictions["random_actions"] = random_actions(actual, data.actual_sequence)
    predictions["random_weights"] = random_weights(
        actual, phi_actual, data.actual_sequence,
        rng=baseline_rng(config.seed, data.participant), trials=config.trials)
    if config.oracle:
        fits["oracle"], predictions["oracle"] = fit_oracle(
            actual, phi_actual, data.actual_sequence, lr0=config.lr0, tol=config.tol,
            max_iter=config.max_iter)
    sequences = {study.canonical_task: data.canonical_sequence, study.actual_task: data.actual_sequence}
    features = {study.canonical_task: phi_canonical[canonical.path(data.canonical_sequence)[1:]],
                study.actual_task: phi_actual[actual.path(data.actual_sequence)[1:]]}
    result = ParticipantTransfer(data.participant, fits, predictions, sequences=sequences, features=features)
    if config.adaptive is None:
        return result
    if REFERENCE not in fits:
        raise ValueError(f"`adaptive` starts from the `{REFERENCE}` weights: add it to the methods")
    offsets = online.particle_offsets(per_scale=config.adaptive.per_scale,
                                      scales=config.adaptive.scales, seed=config.seed)
    particles = online.particle_set(actual, phi_actual, fits[REFERENCE].weights,
                                    sequence=data.actual_sequence, offsets=offsets)
    result = replace(result, particles=particles)
    if config.adaptive.fixed is not None:
        result = with_adaptive(result, config.adaptive.fixed,
                               {"source": "study.toml", "training_participants": 0,
                                "training_accuracy": None})
    return result


def with_adaptive(result: ParticipantTransfer, params: online.AdaptiveParams,
                  selection: dict[str, object]) -> ParticipantTransfer:
    """`result` plus the `adaptive` and `hindsight` methods, scored with `params`."""
    assert result.particles is not None
    adapted = online.adapt(result.particles, params)
    best, best_weights, _ = online.hindsight(result.particles)
    steps = len(result.particles.true_action)
    fits = {**result.fits,
            "adaptive": FitResult("adaptive", adapted.weights, steps, True),
            "hindsight": FitResult("hindsight", best_weights, len(result.particles.weights), True)}
    predictions = {**result.predictions, "adaptive": adapted.predictions, "hindsight": best}
    row = {"participant": result.participant, "method": "adaptive",
           "temperature": params.temperature, "prior_width": params.prior_width, **selection}
    return replace(result, fits=fits, predictions=predictions, hyperparameters=row)


def cross_validate_adaptive(results: list[ParticipantTransfer],
                            config: online.AdaptiveConfig) -> list[ParticipantTransfer]:
    """Score each participant's `adaptive` with the hyperparameters the others chose.

    Every participant's grid scores come from their own data alone; fold p's
    choice (lopo_select) never reads row p.
    """
    grid = config.grid()
    particles = [r.particles for r in results]
    if any(p is None for p in particles):
        raise ValueError("cross-validation needs every participant's particles (TransferConfig.adaptive)")
    scores = np.array([online.grid_scores(p, grid) for p in particles if p is not None])
    chosen, training = online.lopo_select(scores)
    return [with_adaptive(r, grid[h], {"source": "lopo", "training_participants": len(results) - 1,
                                       "training_accuracy": float(t)})
            for r, h, t in zip(results, chosen, training, strict=True)]


def _weights_rows(result: ParticipantTransfer) -> list[dict[str, object]]:
    return [{"participant": result.participant, "method": method,
             **dict(zip(FEATURE_NAMES, map(float, fit.weights), strict=True)),
             "iterations": fit.iterations, "converged": fit.converged}
            for method, fit in result.fits.items()]


def _prediction_rows(result: ParticipantTransfer, names: list[str]) -> list[dict[str, object]]:
    """`names`: the actual task's action names by id."""
    rows = []
    for method, pred in result.predictions.items():
        for step, (true, predicted, accuracy) in enumerate(
                zip(pred.true_action, pred.predicted, pred.accuracy, strict=True)):
            q = pred.q_values[step]
            rows.append({"participant": result.participant, "method": method, "step": step,
                         "true_action_id": int(true), "true_action": names[int(true)],
                         "predicted_action_ids": [int(a) for a in predicted],
                         "predicted_actions": [names[int(a)] for a in predicted],
                         "accuracy": float(accuracy),
                         "q_values": None if np.isnan(q).all() else [float(v) for v in q]})
    return rows


def _feature_rows(result: ParticipantTransfer, study: Study) -> list[dict[str, object]]:
    return [{"participant": result.participant, "task": task, "step": step, "action_id": int(action),
             "action": study.tasks[task].actions[int(action)].name,
             **dict(zip(FEATURE_NAMES, map(float, result.features[task][step]), strict=True))}
            for task, sequence in result.sequences.items() for step, action in enumerate(sequence)]


def tabulate(results: list[ParticipantTransfer], config: TransferConfig, *, study: Study) -> TransferTables:
    """Per-participant results -> the study tables of the transfer (hyperparameters with adaptive),
    and the `features` table. Tasks and methods are ordered categoricals (the study's order,
    the paper's), actions named beside their ids."""
    names = [a.name for a in study.actual.actions]
    weights = pd.DataFrame([row for r in results for row in _weights_rows(r)],
                           columns=["participant", "method", *FEATURE_NAMES, "iterations",
                                    "converged"])
    predictions = pd.DataFrame([row for r in results for row in _prediction_rows(r, names)],
                               columns=["participant", "method", "step", "true_action_id", "true_action",
                                        "predicted_action_ids", "predicted_actions", "accuracy", "q_values"])
    predictions["true_action"] = pd.Categorical(predictions.true_action, categories=names, ordered=True)
    summary, tests = summarise_predictions(predictions, config.methods)
    hyperparameters = None
    if config.adaptive is not None:
        hyperparameters = pd.DataFrame([r.hyperparameters for r in results if r.hyperparameters],
                                       columns=HYPERPARAMETER_COLUMNS)
    features = pd.DataFrame([row for r in results for row in _feature_rows(r, study)],
                            columns=["participant", "task", "step", "action_id", "action", *FEATURE_NAMES])
    features["task"] = pd.Categorical(features.task, categories=list(study.tasks), ordered=True)
    return TransferTables(weights, predictions, summary, tests, results, hyperparameters, features)


def _accuracy_matrix(predictions: pd.DataFrame, method: str) -> np.ndarray:
    """(participants sorted by id, steps) accuracy of one method."""
    return (predictions[predictions.method == method]
            .pivot(index="participant", columns="step", values="accuracy").sort_index().to_numpy())


def summarise_predictions(predictions: pd.DataFrame,
                          methods: tuple[str, ...] = METHODS) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The summary and t-test tables from a predictions table (any set of participants).

    Rows: the methods, the baselines, then whichever methods beyond the paper are
    present (once: one already in `methods` is not repeated). Each of those is also
    tested against `paper`; `oracle_gap` is the mean accuracy of `oracle` minus the
    row's (null without `oracle` rows).
    """
    present = set(predictions.method)
    beyond = [m for m in BEYOND if m in present and m not in methods]
    everything = [*methods, *BASELINES, *beyond]
    accuracy = {m: _accuracy_matrix(predictions, m) for m in everything}
    summary = pd.DataFrame([vars(summarise(m, accuracy[m])) for m in everything])
    oracle = summary.mean_accuracy[everything.index("oracle")] if "oracle" in everything else np.nan
    summary["oracle_gap"] = oracle - summary.mean_accuracy
    references = [*BASELINES, *([REFERENCE] if REFERENCE in methods else [])]
    pairs = [(m, b) for m in methods for b in BASELINES] + [(m, b) for m in beyond for b in references]
    tests = pd.DataFrame([vars(paired_test(m, b, accuracy[m], accuracy[b])) for m, b in pairs],
                         columns=["method", "baseline", "t", "df", "p"])
    return summary, tests


def gap_by_step(predictions: pd.DataFrame, upper: str = "oracle",
                lower: str = REFERENCE) -> pd.DataFrame:
    """Per step: mean accuracy of `upper` and `lower` over participants, and their difference."""
    gap = accuracy_gap(_accuracy_matrix(predictions, upper), _accuracy_matrix(predictions, lower))
    steps = sorted(predictions.step.unique())
    return pd.DataFrame({"step": steps, upper: _accuracy_matrix(predictions, upper).mean(axis=0),
                         lower: _accuracy_matrix(predictions, lower).mean(axis=0),
                         "gap": gap.per_step})


def transfer_study(study: Study, joined: JoinedStudy, config: TransferConfig, *,
                   workers: int = 1, meanwhile: Callable[[], object] | None = None) -> TransferTables:
    """Every participant (over `workers` processes; the same tables whatever their number);
    with `adaptive` and no fixed hyperparameters, cross-validated over them. `meanwhile` runs
    in this process while the workers compute (io/processes.process_map)."""
    data = [joined.participant(study, p) for p in joined.participants]
    results = process_map(partial(transfer_participant, study, config=config), data,
                          workers=workers, meanwhile=meanwhile)
    if config.adaptive is not None and config.adaptive.fixed is None:
        if len(results) < 3:
            raise InputError(None, "adaptive", "its hyperparameters are chosen by leave-one-participant-"
                             "out cross-validation, which needs at least 3 participants "
                             f"(got {len(results)})")
        results = cross_validate_adaptive(results, config.adaptive)
    return tabulate(results, config, study=study)
