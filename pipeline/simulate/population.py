"""Simulated participants' preferences and decision noise, and their fit to a published study.

The model (population `published`):

    w ~ Dirichlet(alpha)                        (6,) weights on the simplex, alpha (6,) > 0
    log tau ~ Normal(mu, sigma)                 one Boltzmann temperature per participant
    at every step of both demonstrations, in the true current state s:
        P(a | s) = exp(Q(s, a) / tau) / sum_b exp(Q(s, b) / tau)    over the feasible a
    Q(s, a) = R(s) + V(s'), V by undiscounted value iteration of R = phi @ w (transfer/planning.py)

    on the canonical task the temperature is tau * exp(canonical_offset); on step t of T it is
    also multiplied by exp(progress_slope * (1/2 - t / T)): people are less predictable early
    in a task than late (the published per-step profiles)
    the effort ratings the features are built from: ratings.py (published-shaped marginals,
    correlated within a participant), stored under "ratings"

so a participant plans with their own weights and chooses noisily among the plans; tau -> 0
is today's optimal demonstrator (greedy, ties at random), tau -> inf a random chooser. Weights
matter only up to scale, and the simplex fixes it, so tau is measured in units of the Q values
of weights summing to 1 (features are L2-normalised per task, so Q differences are ~1e-2).

Population `optimal` is the simulator's original one: w ~ U[0.2, 1)^6, tau = 0.

The fit has three parts. The rating model (ratings.py) from the published ratings alone.
Stage 2 (`calibrate`): alpha's shape from stage 1, its concentration, mu and progress_slope
(sigma and canonical_offset held) on the grid CALIBRATION_GRID, matching the published mean and
per-step accuracy of `paper`, random weights and random actions on simulated studies (stage 1's
temperatures make far noisier studies than the published one; docs/simulated-population.md).

Stage 1 (`fit`): maximum marginal likelihood of the participants' canonical and actual
demonstrations, given the features of their own ratings, over theta = (log alpha (6,), mu,
log sigma). Each participant's weights are marginalised by importance sampling with K
draws from a mix of flat and sparse Dirichlets (`proposal_draws`, (K, 6)) shared by every
participant and every theta (common random numbers: the objective is smooth), and tau by quadrature on a log
grid (`TAU_GRID`, (J,)); the importance weights are self-normalised, so the estimate is a
weighted mean over the draws and a concentrated alpha cannot exceed the best draw.
`demo_log_likelihoods` gives the (N, K, J) array of log P(demos_i | w_k, tau_j) the
objective sums over; it is computed once.

    python -m pipeline.simulate.population --data ../shared/study-2022 \
        --out pipeline/simulate/populations/published.json

refits the stored parameters (and prints the 5-fold held-out check). Pure numpy/scipy:
the command is the only place that reads or writes files.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.special import gammaln, logsumexp

from pipeline.model.tasks import TaskGraph
from pipeline.simulate.ratings import RatingModel, fit_rating_model, rating_model_from_dict
from pipeline.transfer import N_FEATURES, best_actions, step_q_values, value_iteration

POPULATIONS_DIR = Path(__file__).parent / "populations"
POPULATION_NAMES = ("published", "optimal")
DEFAULT_POPULATION = "published"
TAU_GRID = np.exp(np.arange(np.log(1e-5), np.log(1.0) + 1e-9, 0.25))  # (J,) quadrature nodes
WEIGHT_LOW = 0.2  # `optimal`: weights from U[WEIGHT_LOW, 1)^6


@dataclass(frozen=True)
class FittedPopulation:
    """Dirichlet(alpha) weights, log-normal(mu, sigma) Boltzmann temperatures."""

    alpha: np.ndarray  # (6,)
    mu: float
    sigma: float
    canonical_offset: float = 0.0  # log tau on the canonical task minus log tau on the actual one
    progress_slope: float = 0.0  # log tau at step t is log tau + slope * (1/2 - t / T)
    name: str = "published"
    ratings: RatingModel | None = None  # None: ratings uniform on the scale (ratings.py)

    @property
    def label(self) -> str:
        """How reports name it: fitted weights and noisy demonstrations."""
        return f"`{self.name}` population (fitted, noisy demonstrations)"

    def temperatures(self, temperature: float) -> dict[str, float]:
        """Task role -> the participant's temperature on it."""
        return {"canonical": temperature * float(np.exp(self.canonical_offset)), "actual": temperature}

    def draw(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """(6,) weights and a temperature."""
        weights = rng.dirichlet(self.alpha)
        return weights, float(np.exp(self.mu + self.sigma * rng.standard_normal()))

    def as_dict(self) -> dict[str, object]:
        out = {"model": "w ~ Dirichlet(alpha); log tau ~ Normal(mu, sigma); Boltzmann(Q / tau)",
               "alpha": [float(a) for a in self.alpha], "mu": float(self.mu),
               "sigma": float(self.sigma), "canonical_offset": float(self.canonical_offset),
               "progress_slope": float(self.progress_slope)}
        return out if self.ratings is None else {**out, "ratings": self.ratings.as_dict()}


def load_population(name: str = DEFAULT_POPULATION, *, path: Path | None = None) -> FittedPopulation:
    """The stored parameters of a fitted population (populations/<name>.json)."""
    document = json.loads((path or POPULATIONS_DIR / f"{name}.json").read_text())
    alpha = np.asarray(document["alpha"], dtype=float)
    if alpha.shape != (N_FEATURES,) or not np.all(alpha > 0) or not document["sigma"] >= 0:
        raise ValueError(f"{name}: expected alpha ({N_FEATURES},) > 0 and sigma >= 0")
    ratings = document.get("ratings")
    return FittedPopulation(alpha, float(document["mu"]), float(document["sigma"]),
                            float(document.get("canonical_offset", 0.0)),
                            float(document.get("progress_slope", 0.0)), name,
                            None if ratings is None else rating_model_from_dict(ratings))


def boltzmann_policy(q: np.ndarray, temperature: float) -> np.ndarray:
    """P(a) over the actions of Q values q (A,), -inf where infeasible; temperature 0: uniform
    over the tied best (planning.best_actions), as the optimal demonstrator breaks ties."""
    if temperature <= 0:
        best = best_actions(q)
        return best / best.sum()
    z = np.where(np.isfinite(q), q / temperature, -np.inf)
    z = z - z.max()
    p = np.exp(z)
    return p / p.sum()


def boltzmann_sequence(graph: TaskGraph, phi: np.ndarray, weights: np.ndarray, temperature: float,
                       *, rng: np.random.Generator, progress_slope: float = 0.0) -> tuple[int, ...]:
    """A demonstration: from the start, each action drawn from the Boltzmann policy of Q, at
    temperature * exp(progress_slope * (1/2 - t / T)) on step t."""
    reward = phi @ weights
    values = value_iteration(graph, reward)
    state, sequence = 0, []
    for step in range(graph.n_steps):
        tau = temperature * float(np.exp(progress_slope * (0.5 - step / graph.n_steps)))
        succ = graph.successor[state]
        q = np.where(succ >= 0, reward[state] + values[np.where(succ >= 0, succ, 0)], -np.inf)
        action = int(rng.choice(len(q), p=boltzmann_policy(q, tau)))
        sequence.append(action)
        state = int(succ[action])
    return tuple(sequence)


# ---- fit -------------------------------------------------------------------------------------

def sequence_log_likelihood(graph: TaskGraph, phi: np.ndarray, draws: np.ndarray,
                            sequence: Sequence[int], taus: np.ndarray = TAU_GRID,
                            *, chunk: int = 500) -> np.ndarray:
    """(K, J) log P(sequence | w_k, tau_j) under the Boltzmann policy, draws (K, 6)."""
    true = np.asarray(sequence, dtype=np.int64)
    out = np.zeros((len(draws), len(taus)))
    for start in range(0, len(draws), chunk):
        w = draws[start:start + chunk]
        q = step_q_values(graph, phi @ w.T, true)  # (T, A, k)
        q = q - np.nanmax(np.where(np.isfinite(q), q, -np.inf), axis=1, keepdims=True)
        z = q[..., None] / taus  # (T, A, k, J)
        chosen = z[np.arange(len(true)), true]  # (T, k, J)
        out[start:start + chunk] = (chosen - logsumexp(z, axis=1)).sum(axis=0)
    return out


PROPOSAL = ((1.0, 0.5), (0.3, 0.5))  # (symmetric concentration, share): flat and sparse weights


def proposal_draws(k: int, *, seed: int = 0) -> np.ndarray:
    """(k, 6) weight draws from the mixture PROPOSAL: flat Dirichlet(1) draws alone rarely come
    near the simplex's edges, where a fitted alpha < 1 puts its mass."""
    rng = np.random.default_rng(seed)
    counts = [int(round(k * share)) for _, share in PROPOSAL[:-1]]
    counts.append(k - sum(counts))
    return np.concatenate([rng.dirichlet(np.full(N_FEATURES, c), size=n)
                           for (c, _), n in zip(PROPOSAL, counts, strict=True)])


def _log_proposal(draws: np.ndarray) -> np.ndarray:
    return logsumexp([np.log(share) + _log_dirichlet(draws, np.full(N_FEATURES, c))
                      for c, share in PROPOSAL], axis=0)


def _log_dirichlet(draws: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return (gammaln(alpha.sum()) - gammaln(alpha).sum()
            + ((alpha - 1) * np.log(np.maximum(draws, 1e-300))).sum(axis=1))


def _log_tau_weights(mu: float, sigma: float, taus: np.ndarray = TAU_GRID) -> np.ndarray:
    """Normalised log weights of the grid nodes under Normal(mu, sigma) on log tau."""
    logp = -0.5 * ((np.log(taus) - mu) / sigma) ** 2
    return logp - logsumexp(logp)


def marginal_log_likelihood(ll: np.ndarray, draws: np.ndarray, alpha: np.ndarray, mu: float,
                            sigma: float) -> np.ndarray:
    """(N,) log P(demos_i | alpha, mu, sigma) from ll (N, K, J) of `proposal_draws`."""
    return _Scaled(ll)(draws, alpha, mu, sigma)


class _Scaled:
    """ll as exp(ll - peak_i): the marginal is then a (K,) x (N, K, J) x (J,) product, not a
    logsumexp over N K J terms (what makes the fit's thousands of evaluations cheap). Terms
    below e^-700 of a participant's best underflow to 0; no Dirichlet weight revives them."""

    def __init__(self, ll: np.ndarray) -> None:
        self.peak = ll.max(axis=(1, 2))
        self.scaled = np.exp(ll - self.peak[:, None, None])

    def __call__(self, draws: np.ndarray, alpha: np.ndarray, mu: float, sigma: float) -> np.ndarray:
        log_w = _log_dirichlet(draws, alpha) - _log_proposal(draws)
        # self-normalised: a weighted mean over the draws, so never above the best draw's
        u = np.exp(log_w - logsumexp(log_w))
        v = np.exp(_log_tau_weights(mu, sigma))
        total = np.einsum("k,nkj,j->n", u, self.scaled, v)
        with np.errstate(divide="ignore"):
            return self.peak + np.log(total)


def _unpack(theta: np.ndarray) -> tuple[np.ndarray, float, float]:
    return np.exp(theta[:N_FEATURES]), float(theta[N_FEATURES]), float(np.exp(theta[N_FEATURES + 1]))


def fit(ll: np.ndarray, draws: np.ndarray, *, fixed_sigma: float | None = None) -> FittedPopulation:
    """Maximum marginal likelihood over (log alpha, mu, log sigma); `fixed_sigma`: sigma held
    (a single temperature for everyone, nearly, when small)."""
    scaled = _Scaled(ll)

    def objective(theta: np.ndarray) -> float:
        if fixed_sigma is not None:
            theta = np.append(theta, np.log(fixed_sigma))
        alpha, mu, sigma = _unpack(theta)
        # a weak prior keeps alpha and sigma off the boundaries 19 people cannot pin down
        prior = -0.5 * (np.sum(np.log(alpha) ** 2) / 2.0 ** 2 + np.log(sigma) ** 2)
        return -float(scaled(draws, alpha, mu, sigma).sum() + prior)

    start = np.zeros(N_FEATURES + 2)
    start[N_FEATURES] = np.log(0.01)
    if fixed_sigma is not None:
        start = start[:-1]
    best = minimize(objective, start, method="Powell", options={"maxiter": 20_000, "xtol": 1e-3,
                                                                  "ftol": 1e-6})
    theta = best.x if fixed_sigma is None else np.append(best.x, np.log(fixed_sigma))
    alpha, mu, sigma = _unpack(theta)
    return FittedPopulation(alpha, mu, sigma)


def demo_log_likelihoods(graphs: tuple[TaskGraph, TaskGraph],
                         participants: Sequence[tuple[np.ndarray, np.ndarray, Sequence[int],
                                                      Sequence[int]]],
                         draws: np.ndarray) -> np.ndarray:
    """(N, K, J): per participant (phi canonical, phi actual, canonical demo, actual demo)."""
    canonical, actual = graphs
    return np.stack([sequence_log_likelihood(canonical, pc, draws, sc)
                     + sequence_log_likelihood(actual, pa, draws, sa)
                     for pc, pa, sc, sa in participants])


def folds(n: int, *, size: int = 4, seed: int = 0) -> list[np.ndarray]:
    """Held-back folds of `size` (the last may be smaller), participants shuffled by `seed`."""
    order = np.random.default_rng(seed).permutation(n)
    return [order[i:i + size] for i in range(0, n, size)]


def _published_inputs(data: Path, study_path: Path | None):
    """The study, its task graphs, its participants' data and (phi, phi, demo, demo) of each."""
    from pipeline.io.layout import DEMO_FILES, QUESTIONNAIRE_FILE
    from pipeline.join import join, read_published_demonstrations, read_questionnaire
    from pipeline.model.study import load_study
    from pipeline.model.tasks import build_task_graph
    from pipeline.transfer import state_features

    study = load_study(study_path)
    questionnaire = read_questionnaire(data / QUESTIONNAIRE_FILE, study)
    joined = join(study, questionnaire, [
        read_published_demonstrations(data / DEMO_FILES[key], task, questionnaire.participants)
        for key, task in (("canonical", study.canonical), ("actual", study.actual))])
    graphs = (build_task_graph(study.canonical), build_task_graph(study.actual))
    people = [joined.participant(study, p) for p in joined.participants]
    return study, graphs, people, [(state_features(graphs[0], d.canonical_ratings),
                     state_features(graphs[1], d.actual_ratings),
                     d.canonical_sequence, d.actual_sequence) for d in people]


CALIBRATION_GRID = {"concentration": (1.5, 2.0, 3.0), "mu": (-11.5, -11.0, -10.5, -10.0),
                    "progress_slope": (6.0, 8.0, 10.0)}
CALIBRATION_SIGMA = 1.5
CALIBRATION_OFFSET = 7.0  # the canonical task's; with shaped ratings 5.5-8.5 hardly differ
CALIBRATED = ("paper", "random_weights", "random_actions")
STEP_SE_FLOOR = 0.02  # steps every published participant got right have SE 0


def calibrate(study, published, shape: FittedPopulation, *, studies: int = 8,
              trials: int = 20) -> tuple[FittedPopulation, float]:
    """Stage 2: alpha's shape from the likelihood fit, its concentration and the temperatures
    (mu and the progress slope; sigma and the canonical offset held) by matching the accuracy
    of CALIBRATED on `studies` simulated studies per grid point (seeds 1000..) to the published
    one: the squared error of each method's mean in units of its SE over participants, plus the
    mean over steps of the squared error of its per-step mean in units of that step's SE
    (floored at STEP_SE_FLOOR). Returns the best population and its error."""
    from pipeline.join import ParticipantData
    from pipeline.simulate.study import simulate_participants
    from pipeline.transfer import TransferConfig, transfer_participant

    config = TransferConfig(methods=("paper",), oracle=False, trials=trials)

    def accuracy(people) -> np.ndarray:
        """(participants, methods, T) per-step accuracy."""
        results = [transfer_participant(study, d, config) for d in people]
        return np.array([[r.predictions[m].accuracy for m in CALIBRATED] for r in results])

    def se(x: np.ndarray) -> np.ndarray:
        return x.std(axis=0, ddof=1) / np.sqrt(len(x))

    real = accuracy(published)
    target, target_se = real.mean(axis=(0, 2)), se(real.mean(axis=2))
    profile, profile_se = real.mean(axis=0), np.maximum(se(real), STEP_SE_FLOOR)
    best: tuple[float, FittedPopulation] | None = None
    for c in CALIBRATION_GRID["concentration"]:
        for mu in CALIBRATION_GRID["mu"]:
            for slope in CALIBRATION_GRID["progress_slope"]:
                candidate = FittedPopulation(shape.alpha * c, mu, CALIBRATION_SIGMA,
                                             CALIBRATION_OFFSET, slope, ratings=shape.ratings)
                sims = np.stack([accuracy([ParticipantData(
                    p.participant, p.ratings[study.canonical_task][:, :2],
                    p.ratings[study.actual_task][:, :2], p.sequences[study.canonical_task],
                    p.sequences[study.actual_task])
                    for p in simulate_participants(study, len(published), 1000 + s,
                                                   population=candidate)]).mean(axis=0)
                    for s in range(studies)]).mean(axis=0)  # (methods, T)
                error = float(np.sum(((sims.mean(axis=1) - target) / target_se) ** 2)
                              + np.sum(np.mean(((sims - profile) / profile_se) ** 2, axis=1)))
                if best is None or error < best[0]:
                    best = (error, candidate)
    assert best is not None
    return best[1], best[0]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.simulate.population",
                                     description="fit the `published` population to a study")
    parser.add_argument("--data", type=Path, required=True, help="published-layout study data")
    parser.add_argument("--out", type=Path, required=True, help="parameters to write (JSON)")
    parser.add_argument("--study", type=Path, default=None, help="study declaration")
    parser.add_argument("--draws", type=int, default=4000, help="weight samples per participant")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    study, graphs, data, people = _published_inputs(args.data, args.study)
    draws = proposal_draws(args.draws, seed=args.seed)
    ll = demo_log_likelihoods(graphs, people, draws)
    random_chooser = ll[:, 0, -1]  # tau = 1: ~ uniform over the feasible actions
    rows = []
    for k, held in enumerate(folds(len(people), seed=args.seed)):
        train = np.setdiff1d(np.arange(len(people)), held)
        model = fit(ll[train], draws)
        rows.append({"fold": k, "held_out": [int(i) for i in held],
                     "likelihood_fit": float(marginal_log_likelihood(ll[held], draws, model.alpha,
                                                                     model.mu, model.sigma).mean()),
                     "random_chooser": float(random_chooser[held].mean()),
                     "optimal_zero_likelihood": int(np.sum(ll[held][:, :, 0].max(axis=1) < -50))})
        print(json.dumps(rows[-1]))
    ratings, correlations = fit_rating_model(
        {"canonical": np.stack([d.canonical_ratings for d in data]),
         "actual": np.stack([d.actual_ratings for d in data])},
        tasks={"canonical": study.canonical_task, "actual": study.actual_task},
        scale=study.questionnaire.scale)
    shape = fit(ll, draws)
    population, error = calibrate(study, data, replace(shape, ratings=ratings))
    document = {**population.as_dict(), "likelihood_fit": shape.as_dict(),
                "rating_correlations": correlations,
                "calibration_error": error, "fitted_to": str(args.data), "participants": len(people),
                "draws": args.draws, "seed": args.seed,
                "command": "python -m pipeline.simulate.population --data DATA --out FILE",
                "held_out_folds": rows}
    from pipeline.io.atomic import atomic_path

    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:  # the old parameters stay whole if this fails
        tmp.write_text(json.dumps(document, indent=2) + "\n")
    print(json.dumps(population.as_dict()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
