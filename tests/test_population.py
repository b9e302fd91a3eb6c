"""The fitted participant population: its parameters load, its noisy chooser is the Boltzmann
policy computed by hand, the simulator stays deterministic per seed, and a few simulated studies
reproduce the report's figure (docs/simulated-population.md)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from pipeline.model.errors import InputError
from pipeline.model.tasks import build_task_graph
from pipeline.simulate.population import (
    FittedPopulation,
    boltzmann_policy,
    boltzmann_sequence,
    load_population,
    sequence_log_likelihood,
)
from pipeline.simulate.study import simulate_participant, simulate_participants, synthetic_participant_rng
from pipeline.transfer import state_features, value_iteration
from pipeline.transfer.stage import TransferConfig
from tests.helpers import run_cli

DOCS = Path(__file__).resolve().parents[1] / "docs" / "simulated-population.md"


def test_the_fitted_parameters_load_and_draw_weights_on_the_simplex():
    population = load_population("published")
    assert population.alpha.shape == (6,) and np.all(population.alpha > 0)
    assert population.sigma > 0
    weights, temperature = population.draw(np.random.default_rng(0))
    assert weights.shape == (6,) and np.all(weights >= 0) and weights.sum() == pytest.approx(1.0)
    assert temperature > 0


def test_a_two_action_state_chooses_with_the_boltzmann_probabilities():
    # Q = (1, 0, infeasible) at temperature 0.5: e^2 / (e^2 + 1) and 1 / (e^2 + 1), by hand.
    p = boltzmann_policy(np.array([1.0, 0.0, -np.inf]), 0.5)
    assert p == pytest.approx([0.880797, 0.119203, 0.0], abs=1e-6)
    # temperature 0: the optimal demonstrator, ties split evenly
    assert boltzmann_policy(np.array([2.0, 2.0, 1.0]), 0.0) == pytest.approx([0.5, 0.5, 0.0])


@pytest.mark.parametrize("temperature", [0.0, 1e-12])
def test_a_cold_chooser_demonstrates_an_optimal_sequence(study, temperature):
    graph = build_task_graph(study.actual)
    rng = np.random.default_rng(3)
    phi = state_features(graph, rng.integers(1, 8, size=(graph.task.n_actions, 2)))
    weights = rng.dirichlet(np.ones(6))
    sequence = boltzmann_sequence(graph, phi, weights, temperature, rng=rng)
    reward = phi @ weights
    path = graph.path(sequence)
    # its return is the optimal value of the start state
    assert reward[path].sum() == pytest.approx(value_iteration(graph, reward)[0], rel=1e-12)


def test_a_hot_chooser_deviates_and_the_fit_scores_its_choices_as_the_simulator_makes_them(study):
    graph = build_task_graph(study.canonical)
    rng = np.random.default_rng(5)
    phi = state_features(graph, rng.integers(1, 8, size=(graph.task.n_actions, 2)))
    weights = rng.dirichlet(np.ones(6))
    sequence = boltzmann_sequence(graph, phi, weights, 0.01, rng=rng)
    reward = phi @ weights
    values = value_iteration(graph, reward)
    expected, state = 0.0, 0
    for action in sequence:  # log P(a | s) of the simulator's own policy, step by step
        succ = graph.successor[state]
        q = np.where(succ >= 0, reward[state] + values[np.where(succ >= 0, succ, 0)], -np.inf)
        expected += np.log(boltzmann_policy(q, 0.01)[action])
        state = int(succ[action])
    got = sequence_log_likelihood(graph, phi, weights[None], sequence, np.array([0.01]))
    assert got.shape == (1, 1) and got[0, 0] == pytest.approx(expected, rel=1e-9)


def test_the_simulator_is_deterministic_per_seed_with_the_fitted_population(study):
    def people(seed: int) -> list[tuple]:
        return [(p.weights.tolist(), p.temperature, p.sequences,
                 {k: r.tolist() for k, r in p.ratings.items()})
                for p in simulate_participants(study, 3, seed, population="published")]

    assert people(4) == people(4)
    assert people(4) != people(5)
    # a participant is the same alone as in a study (one generator per participant)
    alone = simulate_participant(study, 2, synthetic_participant_rng(4, 2), population="published")
    assert alone.sequences == people(4)[1][2]
    # the optimal population is still there, and noiseless
    assert all(p.temperature == 0 for p in simulate_participants(study, 2, 4, population="optimal"))


def test_the_cli_simulates_the_published_population_by_default_and_the_optimal_one_on_request(tmp_path):
    def study_files(name: str, *flags: str) -> dict[str, bytes]:
        run_cli("simulate", "study", "--out", tmp_path / name, "--participants", "3", "--seed", "9", *flags)
        return {p.name: p.read_bytes() for p in sorted((tmp_path / name).iterdir())
                if p.suffix == ".csv"}

    default = study_files("default")
    assert default == study_files("again")
    assert default == study_files("published", "--population", "published")
    optimal = study_files("optimal", "--population", "optimal")
    assert optimal["truth_weights.csv"] != default["truth_weights.csv"]


def test_three_simulated_studies_reproduce_the_reports_paper_and_random_actions_accuracy(study):
    """The docs' simulated mean of `paper` (20 studies), from 3 studies of 19: their mean's SD
    across seed sets is ~0.012 (the studies' SD ~0.02 / sqrt 3), so 0.04 is > 3 SD."""
    from pipeline.report.population import simulated_study

    row = next(line for line in DOCS.read_text().splitlines() if line.startswith("| paper |"))
    documented = float(re.split(r"\s*\|\s*", row)[3].split()[0])
    config = TransferConfig(methods=("paper",), oracle=False, trials=5)
    population = load_population("published")
    assert isinstance(population, FittedPopulation)
    runs = [simulated_study(study, 19, seed, population, config) for seed in range(3)]
    assert np.mean([r["paper"].mean() for r in runs]) == pytest.approx(documented, abs=0.04)
    # random actions depend only on the states visited (the ratings and the temperatures):
    # the studies' SD ~0.012, so 0.025 is > 3 SD of a 3-study mean
    row = next(line for line in DOCS.read_text().splitlines() if line.startswith("| random actions |"))
    documented = float(re.split(r"\s*\|\s*", row)[3].split()[0])
    assert np.mean([r["random_actions"].mean() for r in runs]) == pytest.approx(documented, abs=0.025)


def test_the_bundled_example_is_drawn_from_the_fitted_population_and_learning_shows(study):
    """sessions/example names the `published` population, and its seed makes a participant
    whose `paper` weights, learned from the canonical demonstration, predict the actual one
    better than the all-ones vector the fit starts from, and lie closer to the true weights."""
    from pipeline.model.session import load_session
    from pipeline.transfer import cosine_to_truth, fit_weights, predict_sequence

    session = load_session(Path(__file__).resolve().parents[1] / "sessions" / "example", study,
                           check_files=False)
    simulated = session.simulated
    assert simulated is not None and simulated.population == "published"
    person = simulate_participant(study, simulated.user_id,
                                  synthetic_participant_rng(simulated.seed, simulated.user_id),
                                  population=simulated.population)
    assert person.temperature > 0 and person.participant == session.participant
    canonical, actual = build_task_graph(study.canonical), build_task_graph(study.actual)
    phi = state_features(actual, person.ratings[study.actual_task][:, :2])
    learned = fit_weights(canonical, state_features(canonical, person.ratings[study.canonical_task][:, :2]),
                          person.sequences[study.canonical_task], method="paper").weights
    demo = person.sequences[study.actual_task]
    accuracy = predict_sequence(actual, phi, learned, demo).mean_accuracy
    ones = predict_sequence(actual, phi, np.ones(6), demo).mean_accuracy
    assert accuracy > ones + 0.05
    cosines = cosine_to_truth(np.array([learned, np.ones(6)]), np.array([person.weights] * 2))
    assert cosines[0] > cosines[1] + 0.05


def test_a_simulated_sessions_population_survives_its_manifest(study, tmp_path):
    """`[simulated] population` is written and read back, so the files rendered on first use
    are those of the participant the manifest names (the optimal population stays the default)."""
    from pipeline.model.session import Simulated, load_session
    from pipeline.simulate.session import manifest_text

    for population in ("published", "optimal"):
        folder = tmp_path / population
        folder.mkdir()
        text = manifest_text("P03", ("canonical", "actual"), Simulated(5, 3, population=population))
        (folder / "session.toml").write_text(text)
        assert ("population" in text) == (population != "optimal")
        loaded = load_session(folder, study, check_files=False)
        assert loaded.simulated is not None and loaded.simulated.population == population
    bad = tmp_path / "bad"
    bad.mkdir()
    noisy = text.replace("\n[simulated]\n", '\n[simulated]\npopulation = "noisy"\n')
    (bad / "session.toml").write_text(noisy)
    with pytest.raises(InputError, match="population"):
        load_session(bad, study, check_files=False)


def test_simulate_study_with_video_names_its_population_in_every_session(tmp_path, monkeypatch):
    """`simulate study --video`: each rendered session's [simulated] table says the population
    its participant came from, so a re-render on first use draws the same person (the renderer
    itself is stubbed out: only the settings it is given matter here)."""
    from pipeline.cli import main
    from pipeline.simulate import session as session_module

    given = []
    monkeypatch.setattr(session_module, "render_session",
                        lambda study, out, person, *, simulated, progress=None: given.append(
                            (person.temperature, simulated.population)))
    assert main(["simulate", "study", "--out", str(tmp_path / "s"), "--participants", "2",
                 "--seed", "3", "--video"]) == 0
    assert len(given) == 2 and all(t > 0 and p == "published" for t, p in given)


def test_the_rating_tables_marginals_are_counts_shrunk_toward_the_pooled_distribution():
    """By hand: 4 participants, 2 actions, scale 1-3. Physical ratings of action 0 are
    1, 1, 1, 2; the pooled physical ratings (both actions) 1 x5, 2 x2, 3 x1, + 0.5 each,
    so pooled = (5.5, 2.5, 1.5) / 9.5; with 2 pseudo-observations p = (3 + 2 pooled_v ...) / 6."""
    from pipeline.simulate.ratings import _marginals

    ratings = np.array([[[1, 1], [2, 3]], [[1, 2], [1, 3]], [[1, 2], [3, 3]], [[2, 2], [1, 3]]])
    p = _marginals(ratings, (1, 3), 2.0)
    pooled = np.array([5.5, 2.5, 1.5]) / 9.5
    assert p.shape == (2, 2, 3)
    assert p[0, 0] == pytest.approx((np.array([3, 1, 0]) + 2 * pooled) / 6)
    assert p.sum(axis=-1) == pytest.approx(np.ones((2, 2)))


def test_simulated_ratings_have_the_fitted_marginals_and_are_correlated_as_fitted(study):
    """4000 participants' ratings: each (task, action, kind)'s frequencies are its stored
    categorical (SE of a frequency <= 0.008, so 0.035 is > 4 SE); the latent correlation is a
    correlation matrix, and the same action's physical and mental ratings go together."""
    model = load_population("published").ratings
    assert model is not None
    assert model.covers("actual", study.actual_task, study.actual.n_actions, study.questionnaire.scale)
    assert not model.covers("actual", study.actual_task, study.actual.n_actions + 1, (1, 7))
    rng = np.random.default_rng(0)
    draws = [model.draw(rng) for _ in range(4000)]
    for role in ("canonical", "actual"):
        got = np.stack([d[role] for d in draws])  # (4000, A, 2)
        table = model.probabilities[role]  # (A, 2, 7)
        assert got.shape == (4000, *table.shape[:2]) and got.min() >= 1 and got.max() <= 7
        freq = np.stack([(got == v).mean(axis=0) for v in range(1, 8)], axis=-1)
        assert np.abs(freq - table).max() < 0.035
    c = model.latent_correlation()
    assert np.diag(c) == pytest.approx(1.0) and np.linalg.eigvalsh(c).min() > -1e-9
    actual = np.stack([d["actual"] for d in draws]).astype(float)
    same_action = np.mean([np.corrcoef(actual[:, a, 0], actual[:, a, 1])[0, 1] for a in range(8)])
    other_action = np.mean([np.corrcoef(actual[:, a, 0], actual[:, (a + 1) % 8, 1])[0, 1] for a in range(8)])
    assert same_action > other_action + 0.1 > 0.1


def test_the_published_population_draws_shaped_ratings_and_optimal_stays_uniform(study):
    """A participant of `published` has the stored model's ratings; the `optimal` one's ratings
    are still uniform draws (its outputs are unchanged)."""
    people = simulate_participants(study, 40, 1, population="published")
    actual = np.stack([p.ratings[study.actual_task][:, :2] for p in people])
    optimal = np.stack([p.ratings[study.actual_task][:, :2]
                        for p in simulate_participants(study, 40, 1, population="optimal")])
    # published ratings are mostly low (mean ~2.3), uniform ones average 4
    assert actual.mean() < 3.0 < optimal.mean()


def test_the_stored_rating_model_is_what_the_fit_computes_from_the_published_ratings(study, study_data):
    """The fit command's rating part, run on the published ratings, gives the stored tables
    (rounded to 6 decimals in the file) and loadings."""
    from pipeline.simulate.population import _published_inputs
    from pipeline.simulate.ratings import fit_rating_model

    _, _, data, _ = _published_inputs(study_data, None)
    model, correlations = fit_rating_model(
        {"canonical": np.stack([d.canonical_ratings for d in data]),
         "actual": np.stack([d.actual_ratings for d in data])},
        tasks={"canonical": study.canonical_task, "actual": study.actual_task},
        scale=study.questionnaire.scale)
    stored = load_population("published").ratings
    assert stored is not None and model.smoothing == stored.smoothing
    for role in ("canonical", "actual"):
        assert model.probabilities[role] == pytest.approx(stored.probabilities[role], abs=2e-6)
        assert model.loadings[role] == pytest.approx(stored.loadings[role])
    assert model.shared == pytest.approx(stored.shared)
    assert set(correlations) >= {"across_tasks", "actual_action", "canonical_kind"}


def test_a_rating_table_of_the_wrong_shape_is_refused(tmp_path):
    """A stored table that is not (A, 2, scale size) per task is an error naming the task."""
    import json

    from pipeline.simulate.population import POPULATIONS_DIR

    document = json.loads((POPULATIONS_DIR / "published.json").read_text())
    document["ratings"]["tasks"]["actual"]["probabilities"] = [[[0.5, 0.5]] * 2] * 8
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"ratings\.actual: expected \(A, 2, 7\)"):
        load_population("published", path=bad)
