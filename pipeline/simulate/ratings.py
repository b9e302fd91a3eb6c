"""Simulated 1-7 effort ratings shaped like the published ones (population `published`).

Real ratings are not uniform: most are 1-3, some actions are rated higher than others, many
are tied, and a participant who rates one action high rates the others (and that action's
other kind of effort) high too. The model is a Gaussian copula with fitted marginals:

    marginal of (task role r, action a, kind k): a categorical over the scale's L values,
    p[r][a, k] (L,) = (count of each value among the N published participants + s q[r, k])
                      / (N + s),
    q[r, k] (L,) the pooled distribution of task r's kind-k ratings over all its actions

    latent z (one per (r, a, k), 2 A_canonical + 2 A_actual of them) ~ Normal(0, C),
    z_{r,a,k} = l_g g + l_t[r] f_r + l_k[r] h_{r,k} + l_a[r] c_{r,a} + l_e[r] e_{r,a,k}
    (g, f, h, c, e independent standard normals; per task l_g^2 + l_t^2 + l_k^2 + l_a^2 + l_e^2 = 1)

    rating = the smallest value v with F_{r,a,k}(v) >= Phi(z), F the marginal's CDF

so each rating has exactly the fitted marginal (ties and per-action levels), and two ratings
of one participant are correlated by C: l_g^2 across the tasks, l_g^2 + l_t^2 within a task,
+ l_k^2 for the same kind (physical with physical), + l_a^2 for the same action's physical and
mental effort. The loadings come from the published ratings' normal-score correlations
(Phi^-1 of each rating's mid-CDF under its marginal), averaged over each kind of pair; the
pseudo-count s is the one of SMOOTHING_GRID with the best leave-one-participant-out log
probability of the held-out participant's ratings. Familiarity ratings (not features) stay
uniform. Tasks whose key, action count or scale differ from the fitted ones keep uniform
ratings: the table says nothing about them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

ROLES = ("canonical", "actual")
SMOOTHING_GRID = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)


@dataclass(frozen=True)
class RatingModel:
    """Fitted marginals and copula loadings of the published effort ratings."""

    scale: tuple[int, int]
    tasks: Mapping[str, str]  # role -> the task key the table was fitted on
    probabilities: Mapping[str, np.ndarray]  # role -> (A, 2, L) categorical over the scale
    loadings: Mapping[str, Mapping[str, float]]  # role -> {"task", "kind", "action", "own"}
    shared: float  # l_g: the participant's level across both tasks
    smoothing: float

    def covers(self, role: str, key: str, n_actions: int, scale: tuple[int, int]) -> bool:
        return (self.tasks.get(role) == key and self.probabilities[role].shape[0] == n_actions
                and tuple(scale) == self.scale)

    def latent_correlation(self) -> np.ndarray:
        """C (M, M) over the (role, action, kind) ratings, roles in ROLES order, action-major."""
        index = [(r, a, k) for r in ROLES for a in range(self.probabilities[r].shape[0])
                 for k in range(2)]
        c = np.empty((len(index), len(index)))
        for x, (r1, a1, k1) in enumerate(index):
            for y, (r2, a2, k2) in enumerate(index):
                load = self.loadings[r1]
                value = self.shared ** 2
                if r1 == r2:
                    value += load["task"] ** 2
                    value += load["kind"] ** 2 * (k1 == k2) + load["action"] ** 2 * (a1 == a2)
                    value += load["own"] ** 2 * (a1 == a2 and k1 == k2)
                c[x, y] = value
        return c

    def draw(self, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """role -> (A, 2) integer physical and mental ratings of one participant."""
        z = {}
        g = rng.standard_normal()
        for role in ROLES:
            load, (n, kinds, _) = self.loadings[role], self.probabilities[role].shape
            z[role] = (self.shared * g + load["task"] * rng.standard_normal()
                       + load["kind"] * rng.standard_normal(kinds)[None, :]
                       + load["action"] * rng.standard_normal(n)[:, None]
                       + load["own"] * rng.standard_normal((n, kinds)))
        lo = self.scale[0]
        out = {}
        for role in ROLES:
            cdf = np.cumsum(self.probabilities[role], axis=-1)  # (A, 2, L)
            u = norm.cdf(z[role])[..., None]
            out[role] = lo + np.minimum((cdf < u).sum(axis=-1), cdf.shape[-1] - 1)
        return out

    def as_dict(self) -> dict[str, object]:
        return {"model": "Gaussian copula: categorical marginals per (task, action, kind), "
                         "factor-structured latent correlation",
                "scale": list(self.scale), "smoothing": self.smoothing, "shared": self.shared,
                "tasks": {r: {"task": self.tasks[r],
                              "loadings": {k: float(v) for k, v in self.loadings[r].items()},
                              "probabilities": np.round(self.probabilities[r], 6).tolist()}
                          for r in ROLES}}


def rating_model_from_dict(document: Mapping[str, object]) -> RatingModel:
    tasks = document["tasks"]
    probabilities = {r: np.asarray(tasks[r]["probabilities"], dtype=float) for r in ROLES}
    scale = tuple(int(v) for v in document["scale"])
    for role, p in probabilities.items():
        if p.ndim != 3 or p.shape[1:] != (2, scale[1] - scale[0] + 1) or np.any(p < 0):
            raise ValueError(f"ratings.{role}: expected (A, 2, {scale[1] - scale[0] + 1}) "
                             f"probabilities >= 0, got shape {p.shape}")
    return RatingModel(scale, {r: str(tasks[r]["task"]) for r in ROLES},
                       {r: p / p.sum(axis=-1, keepdims=True) for r, p in probabilities.items()},
                       {r: {k: float(v) for k, v in tasks[r]["loadings"].items()} for r in ROLES},
                       float(document["shared"]), float(document["smoothing"]))


# ---- fit -------------------------------------------------------------------------------------

def _marginals(ratings: np.ndarray, scale: tuple[int, int], smoothing: float) -> np.ndarray:
    """(A, 2, L) categoricals of ratings (N, A, 2), each shrunk toward its task and kind's
    pooled distribution (over all actions) by `smoothing` pseudo-observations."""
    lo, hi = scale
    counts = np.stack([(ratings == v).sum(axis=0) for v in range(lo, hi + 1)], axis=-1)
    pooled = counts.sum(axis=0, keepdims=True) + 0.5  # (1, 2, L); + 0.5: no value impossible
    pooled = pooled / pooled.sum(axis=-1, keepdims=True)
    return (counts + smoothing * pooled) / (counts.sum(axis=-1, keepdims=True) + smoothing)


def _loo_log_probability(ratings: np.ndarray, scale: tuple[int, int], smoothing: float) -> float:
    total = 0.0
    for i in range(len(ratings)):
        p = _marginals(np.delete(ratings, i, axis=0), scale, smoothing)
        held = (ratings[i] - scale[0]).astype(int)  # (A, 2)
        total += float(np.log(np.take_along_axis(p, held[..., None], axis=-1)).sum())
    return total


def _normal_scores(ratings: np.ndarray, p: np.ndarray, scale: tuple[int, int]) -> np.ndarray:
    """(N, A, 2) Phi^-1 of each rating's mid-CDF under its marginal p (A, 2, L)."""
    cdf = np.concatenate([np.zeros(p.shape[:-1] + (1,)), np.cumsum(p, axis=-1)], axis=-1)
    v = (ratings - scale[0]).astype(int)[..., None]  # (N, A, 2, 1)
    below = np.take_along_axis(np.broadcast_to(cdf, ratings.shape + cdf.shape[-1:]), v, axis=-1)
    upto = np.take_along_axis(np.broadcast_to(cdf, ratings.shape + cdf.shape[-1:]), v + 1, axis=-1)
    return norm.ppf(((below + upto) / 2)[..., 0])


def _mean_correlation(c: np.ndarray, select: np.ndarray) -> float:
    return float(c[select].mean())


def fit_rating_model(ratings: Mapping[str, np.ndarray], *, tasks: Mapping[str, str],
                     scale: tuple[int, int]) -> tuple[RatingModel, dict[str, float]]:
    """The model from published ratings, role -> (N, A, 2) integers; also the pair-class
    correlations it was fitted to (for the record)."""
    both = {r: np.asarray(ratings[r], dtype=int) for r in ROLES}
    smoothing = max(SMOOTHING_GRID, key=lambda s: sum(_loo_log_probability(both[r], scale, s)
                                                      for r in ROLES))
    probabilities = {r: _marginals(both[r], scale, smoothing) for r in ROLES}
    scores = {r: _normal_scores(both[r], probabilities[r], scale).reshape(len(both[r]), -1)
              for r in ROLES}
    observed: dict[str, float] = {}
    within = {}
    for r in ROLES:
        n_actions = both[r].shape[1]
        action, kind = np.divmod(np.arange(2 * n_actions), 2)
        c = np.corrcoef(scores[r].T)
        off = ~np.eye(len(c), dtype=bool)
        same_a, same_k = action[:, None] == action[None, :], kind[:, None] == kind[None, :]
        within[r] = {"neither": _mean_correlation(c, off & ~same_a & ~same_k),
                     "kind": _mean_correlation(c, off & ~same_a & same_k),
                     "action": _mean_correlation(c, off & same_a & ~same_k)}
        observed.update({f"{r}_{k}": v for k, v in within[r].items()})
    cross = np.corrcoef(np.concatenate([scores[r] for r in ROLES], axis=1).T)
    n0 = scores[ROLES[0]].shape[1]
    observed["across_tasks"] = float(cross[:n0, n0:].mean())
    # variance components, each clipped at 0 so that C stays a correlation matrix
    shared2 = max(0.0, min(observed["across_tasks"], *(within[r]["neither"] for r in ROLES)))
    loadings = {}
    for r in ROLES:
        task2 = max(0.0, within[r]["neither"] - shared2)
        kind2 = max(0.0, within[r]["kind"] - shared2 - task2)
        action2 = max(0.0, within[r]["action"] - shared2 - task2)
        scale_down = min(1.0, (1 - shared2) / max(task2 + kind2 + action2, 1e-12))
        task2, kind2, action2 = task2 * scale_down, kind2 * scale_down, action2 * scale_down
        own2 = max(0.0, 1 - shared2 - task2 - kind2 - action2)
        loadings[r] = {"task": task2 ** 0.5, "kind": kind2 ** 0.5, "action": action2 ** 0.5,
                       "own": own2 ** 0.5}
    return RatingModel(tuple(scale), dict(tasks), probabilities, loadings, shared2 ** 0.5,
                       smoothing), observed
