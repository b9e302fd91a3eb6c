"""Can a canonical task teach the weights? Simulated participants, recovered weights.

For each simulated participant i (a generator seeded by (seed, i), so every
study file and population sees the same ratings stream):

    w_true, demos: from the fitted `published` population (the default; population.py:
        w_true ~ Dirichlet(alpha), both demonstrations Boltzmann-noisy with the participant's
        temperature), or from an `optimal` demonstrator population: w_true ~ U[low, 1)^6 and
        canonical demo = greedy-optimal order of w_true (ties at random); same for the actual task
    ratings ~ uniform on the questionnaire scale, (A, 2) per task
    w_hat = fit_weights(canonical, demo)                          (the `paper` IRL by default)

Per feature f, over the participants (weights matter only up to scale, so both
are divided by their sum first):

    rho_f = Spearman(w_hat_f / sum(w_hat), w_true_f / sum(w_true)); identifiable iff rho_f >= 0.7

and the optimality range: holding the other weights at their true values, the
multipliers m of w_true_f for which the demonstration stays optimal,
V*(start; w') == return(demo; w') with w'_f = m * w_true_f. V* is convex and
the return linear in m, so that set is an interval containing m = 1; it is
read off a grid of multipliers (0 and 2^-8 .. 2^8 in quarter octaves), all
evaluated in one batched value-iteration sweep. A range reaching 0 and the
top of the grid means the demonstration says nothing about that weight. A noisy
demonstration that is not optimal for w_true itself has no range (NaN; the
medians and shares are over the participants whose demonstration is optimal).

Finally the accuracy of w_hat predicting the participant's actual-task demo, and the mean
cosine of w_hat to w_true. Each beside the same for the untrained all-ones vector (where the
IRL fits start): a learned figure is worth only what it adds to that baseline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.model.study import Study
from pipeline.model.tasks import TaskGraph, build_task_graph
from pipeline.simulate.population import FittedPopulation, boltzmann_sequence
from pipeline.transfer import (
    FEATURE_NAMES,
    IRL_METHODS,
    N_FEATURES,
    TIE_ATOL,
    TIE_RTOL,
    fit_weights,
    predict_sequence,
    state_features,
    value_iteration,
)

IDENTIFIABLE_RHO = 0.7
# Multipliers of a true weight tried for the optimality range: 0, then 2^-8 .. 2^8.
RANGE_FACTORS = np.concatenate([[0.0], 2.0 ** np.arange(-8.0, 8.0 + 1e-9, 0.25)])


@dataclass(frozen=True)
class Population:
    """Weights drawn from U[low, high)^6; low and high may also be given per feature (6,)."""

    low: float | tuple[float, ...]
    high: float | tuple[float, ...] = 1.0

    @property
    def label(self) -> str:
        if isinstance(self.low, float | int) and isinstance(self.high, float | int):
            return f"U[{self.low:g}, {self.high:g})^6"
        return "U[" + ", ".join(f"[{lo:g}, {hi:g})" for lo, hi in zip(
            np.broadcast_to(self.low, N_FEATURES), np.broadcast_to(self.high, N_FEATURES), strict=True)) + "]"

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """(6,) weights; one uniform draw per feature whatever the bounds."""
        low, high = np.asarray(self.low, dtype=float), np.asarray(self.high, dtype=float)
        return low + (high - low) * rng.random(N_FEATURES)


def populations() -> tuple[Population, ...]:
    """The two optimal-demonstrator populations: every feature matters a little, or any."""
    from pipeline.simulate.study import WEIGHT_LOW

    return Population(WEIGHT_LOW), Population(0.0)


DESIGN_POPULATIONS = ("published", "optimal")  # `study design --population`; the first is the default


def design_populations(name: str = "published") -> tuple[Population | FittedPopulation, ...]:
    """`published`: the population fitted to the published study (noisy demonstrators);
    `optimal`: the two optimal-demonstrator populations of `populations()`."""
    if name == "optimal":
        return populations()
    if name != "published":
        raise ValueError(f"unknown design population {name!r}; expected one of {DESIGN_POPULATIONS}")
    from pipeline.simulate.population import load_population

    return (load_population(name),)


@dataclass(frozen=True)
class FeatureRecovery:
    feature: str
    spearman: float  # rho of learned vs true normalised weight over participants
    identifiable: bool  # rho >= IDENTIFIABLE_RHO
    range_low: float  # median over participants of the lowest multiplier keeping the demo optimal
    range_high: float  # ... the highest (inf: still optimal at the top of the grid)
    optimal_at_zero: float  # share of participants whose demo stays optimal with this weight at 0
    optimal_at_top: float  # ... with this weight multiplied by the grid's top (2^8)
    # (both over the participants whose demonstration is optimal for their true weights)


@dataclass(frozen=True)
class DesignReport:
    study: str  # study name
    source: str  # study file
    canonical: str  # canonical task key
    population: Population | FittedPopulation
    participants: int
    seed: int
    method: str
    features: tuple[FeatureRecovery, ...]
    actual_accuracy: float  # mean over participants
    actual_accuracy_se: float
    cosine: float = float("nan")  # mean over participants of cos(w_hat, w_true)
    ones_cosine: float = float("nan")  # ... of cos(1, w_true): the untrained baseline
    ones_accuracy: float = float("nan")  # actual-task accuracy with all-ones weights
    demo_optimal: float = 1.0  # share of canonical demonstrations optimal for the true weights

    def feature(self, name: str) -> FeatureRecovery:
        return next(f for f in self.features if f.feature == name)


@dataclass(frozen=True)
class SimulatedParticipant:
    weights: np.ndarray  # (6,) true
    learned: np.ndarray  # (6,) fitted on the canonical demo
    ranges: np.ndarray  # (6, 2) lowest and highest multiplier keeping the demo optimal
    actual_accuracy: float
    ones_accuracy: float = float("nan")  # the same prediction with all-ones weights


def greedy_demo(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray,
                *, rng: np.random.Generator) -> tuple[int, ...]:
    """A greedy-optimal order of `weights`, ties broken by `rng` (the simulator's rule)."""
    from pipeline.simulate.study import optimal_sequence

    return optimal_sequence(graph, phi, weights, rng=rng)


def optimality_ranges(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray,
                      sequence: Sequence[int], *, factors: np.ndarray = RANGE_FACTORS) -> np.ndarray:
    """(6, 2): per feature, the lowest and highest multiplier m of weights[f] (others fixed)
    for which `sequence` stays optimal; 0 / inf when it stays optimal to the grid's ends; NaN
    when `sequence` is not optimal for `weights` itself (a noisy demonstration).

    One sweep over a (S, 6 * M) batch of rewards; M = len(factors), which must contain 1.
    """
    n, m = len(weights), len(factors)
    one = int(np.flatnonzero(factors == 1.0)[0])
    batch = np.repeat(np.asarray(weights, dtype=float)[:, None], n * m, axis=1).reshape(n, n, m)
    for f in range(n):
        batch[f, f, :] = weights[f] * factors
    batch = batch.reshape(n, n * m)  # column f * M + k: feature f scaled by factors[k]
    reward = phi @ batch  # (S, 6M)
    best = value_iteration(graph, reward)[0]
    demo = reward[graph.path(sequence)].sum(axis=0)
    optimal = (best - demo <= TIE_ATOL + TIE_RTOL * np.abs(best)).reshape(n, m)
    if not optimal[0, one]:
        return np.full((n, 2), np.nan)
    ranges = np.empty((n, 2))
    for f in range(n):
        row = optimal[f]
        lo = one
        while lo > 0 and row[lo - 1]:
            lo -= 1
        hi = one
        while hi < m - 1 and row[hi + 1]:
            hi += 1
        ranges[f] = (0.0 if lo == 0 else factors[lo], np.inf if hi == m - 1 else factors[hi])
    return ranges


def simulate_person(study: Study, population: Population | FittedPopulation, rng: np.random.Generator,
                    *, method: str = "paper") -> SimulatedParticipant:
    canonical, actual = build_task_graph(study.canonical), build_task_graph(study.actual)
    lo, hi = study.questionnaire.scale
    if isinstance(population, FittedPopulation):
        weights, temperature = population.draw(rng)
        taus = population.temperatures(temperature)
    else:
        weights, taus = population.draw(rng), None
    phi = {}
    for key, graph in (("canonical", canonical), ("actual", actual)):
        ratings = rng.integers(lo, hi + 1, size=(graph.task.n_actions, 2))
        phi[key] = state_features(graph, ratings)
    if taus is None:
        demo_canonical = greedy_demo(canonical, phi["canonical"], weights, rng=rng)
        demo_actual = greedy_demo(actual, phi["actual"], weights, rng=rng)
    else:
        assert isinstance(population, FittedPopulation)
        demo_canonical, demo_actual = (
            boltzmann_sequence(graph, phi[key], weights, taus[key], rng=rng,
                               progress_slope=population.progress_slope)
            for key, graph in (("canonical", canonical), ("actual", actual)))
    learned = fit_weights(canonical, phi["canonical"], demo_canonical, method=method).weights  # type: ignore[arg-type]
    return SimulatedParticipant(
        weights, learned, optimality_ranges(canonical, phi["canonical"], weights, demo_canonical),
        predict_sequence(actual, phi["actual"], learned, demo_actual).mean_accuracy,
        predict_sequence(actual, phi["actual"], np.ones(N_FEATURES), demo_actual).mean_accuracy)


def summarise_recovery(people: Sequence[SimulatedParticipant]) -> tuple[FeatureRecovery, ...]:
    """Spearman rho per feature of the normalised weights, and the median optimality range."""
    from scipy.stats import spearmanr

    true = np.array([p.weights / p.weights.sum() for p in people])
    learned = np.array([p.learned / p.learned.sum() for p in people])
    ranges = np.array([p.ranges for p in people])  # (N, 6, 2)
    ranges = ranges[~np.isnan(ranges[:, 0, 0])]  # the demonstrations optimal for the true weights
    out = []
    for f, name in enumerate(FEATURE_NAMES):
        rho = float(spearmanr(learned[:, f], true[:, f]).statistic)
        rho = 0.0 if np.isnan(rho) else rho  # a learned weight that never moves: no recovery
        if len(ranges):
            span = (float(np.median(ranges[:, f, 0])), float(np.median(ranges[:, f, 1])),
                    float((ranges[:, f, 0] == 0.0).mean()), float(np.isinf(ranges[:, f, 1]).mean()))
        else:
            span = (np.nan,) * 4
        out.append(FeatureRecovery(name, rho, rho >= IDENTIFIABLE_RHO, *span))
    return tuple(out)


def design_report(study: Study, population: Population | FittedPopulation, *, participants: int = 200,
                  seed: int = 0, method: str = "paper") -> DesignReport:
    """Simulate `participants` people of `population` on `study` and report recovery."""
    if method not in IRL_METHODS:
        raise ValueError(f"unknown IRL method {method!r}; expected one of {IRL_METHODS}")
    if participants < 3:
        raise ValueError("a rank correlation needs at least 3 participants")
    people = [simulate_person(study, population, np.random.default_rng([seed, i]), method=method)
              for i in range(participants)]
    from pipeline.transfer import cosine_to_truth

    accuracy = np.array([p.actual_accuracy for p in people])
    true = np.array([p.weights for p in people])
    cosine = cosine_to_truth(np.array([p.learned for p in people]), true)
    ones = cosine_to_truth(np.ones_like(true), true)
    return DesignReport(study.name, str(study.source or ""), study.canonical_task, population,
                        participants, seed, method, summarise_recovery(people), float(accuracy.mean()),
                        float(accuracy.std(ddof=1) / np.sqrt(len(accuracy))), float(cosine.mean()),
                        float(ones.mean()), float(np.mean([p.ones_accuracy for p in people])),
                        float(np.mean([not np.isnan(p.ranges[0, 0]) for p in people])))


# ---------------------------------------------------------------- reading and printing


def _range(low: float, high: float) -> str:
    if np.isnan(low):
        return "none optimal"
    return f"{low:.2g}–{'∞' if np.isinf(high) else f'{high:.2g}'}"


def format_report(report: DesignReport) -> str:
    """One report as a Markdown table, as printed."""
    lines = [f"{report.source or report.study} · canonical task '{report.canonical}' · weights "
             f"{report.population.label} · {report.participants} simulated participants, seed "
             f"{report.seed}, `{report.method}` IRL",
             "",
             "| feature | Spearman ρ | identifiable (ρ ≥ 0.7) | demo optimal for w × (median) | "
             f"still optimal at w = 0 | at w × {RANGE_FACTORS[-1]:g} |",
             "|---|---|---|---|---|---|"]
    for f in report.features:
        lines.append(f"| {f.feature} | {f.spearman:.2f} | {'yes' if f.identifiable else 'no'} | "
                     f"{_range(f.range_low, f.range_high)} | {f.optimal_at_zero:.0%} | "
                     f"{f.optimal_at_top:.0%} |")
    if report.demo_optimal < 1:
        lines += ["", f"canonical demonstrations optimal for the true weights: {report.demo_optimal:.0%} "
                  "(the optimality ranges are over those)"]
    lines += ["", f"accuracy on the actual task with the learned weights: {report.actual_accuracy:.3f} "
              f"(SE {report.actual_accuracy_se:.3f}); with the untrained all-ones weights: "
              f"{report.ones_accuracy:.3f}",
              f"cosine of the learned to the true weights: mean {report.cosine:.3f}; all-ones to the "
              f"true weights: mean {report.ones_cosine:.3f}"]
    return "\n".join(lines)


def format_comparison(reports: Sequence[DesignReport]) -> str:
    """Spearman rho per feature, one column per (study file, population)."""
    heads = [f"{Path(r.source).name or r.study} {r.population.label}" for r in reports]
    lines = ["| feature | " + " | ".join(heads) + " |", "|---|" + "---|" * len(reports)]
    for name in FEATURE_NAMES:
        cells = [f"{r.feature(name).spearman:.2f}" + (" ✓" if r.feature(name).identifiable else "")
                 for r in reports]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("| actual-task accuracy | " + " | ".join(f"{r.actual_accuracy:.3f}" for r in reports)
                 + " |")
    lines.append("| … with all-ones weights | " + " | ".join(f"{r.ones_accuracy:.3f}" for r in reports)
                 + " |")
    lines.append("| cosine to the true weights | " + " | ".join(f"{r.cosine:.3f}" for r in reports) + " |")
    lines.append("| … all-ones to the true weights | " + " | ".join(f"{r.ones_cosine:.3f}" for r in reports)
                 + " |")
    return "\n".join(lines)
