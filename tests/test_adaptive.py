"""`adaptive`: one Bayesian update by hand, and a cross-validation that never sees its fold."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.jobs.reproduce import load_published_study, locate_inputs
from pipeline.join.stage import JoinedStudy
from pipeline.simulate.study import simulate_study
from pipeline.transfer import adaptive
from pipeline.transfer.adaptive import AdaptiveConfig, AdaptiveParams
from pipeline.transfer.stage import TransferConfig, transfer_study
from tests.builders import annotated_sessions
from tests.helpers import toy_task_features

A, B, C = 0, 1, 2  # the toy task: a, b, then c (which needs a)
LOG4 = math.log(4.0)


@pytest.fixture(scope="module")
def toy():
    """Hand-made features on the three-action toy task (orders abc, acb, bac):
    after b: feature 0 = 2; after a, b: feature 2 = 1; after a, c: feature 1 = 1; else 0.
    Two particles around w0 = 1: w_0 = 1/6 each, and w_1 = (1, 4, 1, 1, 1, 1) / 9."""
    graph, phi = toy_task_features()
    offsets = np.zeros((2, 6))
    offsets[1, 1] = LOG4
    particles = adaptive.particle_set(graph, phi, np.ones(6), sequence=(A, C, B), offsets=offsets)
    return graph, phi, particles


def test_particles_and_their_q_values_by_hand(toy):
    """Q_k(s, a) = R(s) + V(s'): at the start, w_0 gives a: max(1/6, 1/6) = 1/6 and b: 2/6;
    w_1 gives a: max(1/9, 4/9) = 4/9 and b: 2/9. After a: w_0 ties b and c at 1/6;
    w_1 gives b 1/9, c 4/9."""
    _, _, particles = toy
    np.testing.assert_allclose(particles.weights, [[1 / 6] * 6, np.array([1, 4, 1, 1, 1, 1]) / 9])
    # |clr(w_1) - clr(w_0)|^2 = (5/6 log 4)^2 + 5 (log 4 / 6)^2 = 5/6 (log 4)^2
    np.testing.assert_allclose(particles.distance2, [0.0, 5 / 6 * LOG4 ** 2])
    q = particles.q
    np.testing.assert_allclose(q[0, [A, B], 0], [1 / 6, 2 / 6])
    np.testing.assert_allclose(q[0, [A, B], 1], [4 / 9, 2 / 9])
    np.testing.assert_allclose(q[1, [B, C], 0], [1 / 6, 1 / 6])
    np.testing.assert_allclose(q[1, [B, C], 1], [1 / 9, 4 / 9])
    assert np.isneginf(q[0, C]).all() and np.isneginf(q[2, [A, C]]).all()  # infeasible
    # w_0 predicts b first (wrong), then ties b and c (1/2); w_1 predicts a, then c
    np.testing.assert_allclose(particles.accuracy, [[0, 1], [0.5, 1], [1, 1]])


def test_one_update_by_hand(toy):
    """Temperature 9: after observing a at the start,
    log pi_0(a) = -log(1 + e^(9 (2/6 - 1/6))) = -log(1 + e^1.5),
    log pi_1(a) = -log(1 + e^(9 (2/9 - 4/9))) = -log(1 + e^-2).
    With prior width 1, L_1 = -5/6 (log 4)^2 / 2 - log(1 + e^-2) = -0.928 beats
    L_0 = -log(1 + e^1.5) = -1.701: the mode moves to w_1, which predicts c next (right).
    With prior width 0.5 the prior, -3.20, outweighs the evidence: the mode stays at w_0."""
    _, _, particles = toy
    prior_1 = -5 / 6 * LOG4 ** 2 / 2
    ll0, ll1 = -math.log(1 + math.exp(1.5)), -math.log(1 + math.exp(-2.0))
    wide = AdaptiveParams(temperature=9.0, prior_width=1.0)
    posterior = adaptive.log_posterior(particles, wide)
    np.testing.assert_allclose(posterior[0], [0.0, prior_1])
    np.testing.assert_allclose(posterior[1], [ll0, prior_1 + ll1])
    assert posterior[1, 1] == pytest.approx(-0.928, abs=1e-3) and posterior[1, 0] == pytest.approx(-1.701,
                                                                                                   abs=1e-3)
    result = adaptive.adapt(particles, wide)
    assert result.modes.tolist() == [0, 1, 1, 1]
    assert result.predictions.accuracy.tolist() == [0.0, 1.0, 1.0]
    assert [p.tolist() for p in result.predictions.predicted] == [[B], [C], [B]]
    np.testing.assert_allclose(result.weights, np.array([1, 4, 1, 1, 1, 1]) / 9)

    narrow = adaptive.adapt(particles, AdaptiveParams(temperature=9.0, prior_width=0.5))
    assert narrow.modes.tolist() == [0, 0, 0, 0]
    assert narrow.predictions.accuracy.tolist() == [0.0, 0.5, 1.0]  # = w_0 throughout
    # the one-action last step carries no evidence: log pi = 0
    np.testing.assert_allclose(adaptive.step_log_likelihood(particles.q, particles.true_action, 9.0)[2],
                               [0.0, 0.0])


def test_hindsight_is_the_best_single_particle(toy):
    _, _, particles = toy
    predictions, weights, k = adaptive.hindsight(particles)
    assert k == 1 and predictions.accuracy.tolist() == [1.0, 1.0, 1.0]
    np.testing.assert_allclose(weights, particles.weights[1])


def test_grid_scores_equal_one_run_per_grid_point(toy):
    _, _, particles = toy
    grid = AdaptiveConfig(temperatures=(1.0, 9.0), prior_widths=(0.5, 1.0)).grid()
    assert [(p.prior_width, p.temperature) for p in grid] == [(0.5, 1.0), (0.5, 9.0), (1.0, 1.0),
                                                              (1.0, 9.0)]
    expected = [adaptive.adapt(particles, p).predictions.accuracy.mean() for p in grid]
    np.testing.assert_allclose(adaptive.grid_scores(particles, grid), expected)


# ---------------------------------------------------------------- cross-validation


def test_lopo_selection_never_reads_the_held_out_row():
    rng = np.random.default_rng(3)
    scores = rng.random((6, 5))
    chosen, training = adaptive.lopo_select(scores)
    for p in range(6):
        np.testing.assert_allclose(training[p], np.delete(scores, p, axis=0).mean(axis=0).max())
        poisoned = scores.copy()
        poisoned[p] = 0.0
        poisoned[p, (chosen[p] + 1) % 5] = 1e6  # the held-out participant "wants" another point
        again, again_training = adaptive.lopo_select(poisoned)
        assert again[p] == chosen[p] and again_training[p] == training[p]
        # ... while the other folds, which do train on row p, follow it
        assert all(again[q] == (chosen[p] + 1) % 5 for q in range(6) if q != p)
    with pytest.raises(ValueError, match="at least 2"):
        adaptive.lopo_select(scores[:1])


SMALL = AdaptiveConfig(temperatures=(30.0, 300.0), prior_widths=(0.5, 2.0), per_scale=8,
                       scales=(0.5, 1.0))


@pytest.fixture(scope="module")
def synthetic_joined(study, tmp_path_factory):
    data = tmp_path_factory.mktemp("adaptive") / "data"
    simulate_study(study, data, n_participants=5, seed=11)
    return load_published_study(study, locate_inputs(data))


def replace_actual(study, joined: JoinedStudy, participant: str, donor: str) -> JoinedStudy:
    """`participant`'s actual-task demonstration and ratings replaced by `donor`'s."""
    demos, ratings = joined.demonstrations, joined.ratings
    task = study.actual_task
    keep = ~((demos.participant == participant) & (demos.task == task))
    given = demos[(demos.participant == donor) & (demos.task == task)].assign(participant=participant)
    keep_r = ~((ratings.participant == participant) & (ratings.task == task))
    given_r = ratings[(ratings.participant == donor) & (ratings.task == task)].assign(
        participant=participant)
    return JoinedStudy(joined.participants, pd.concat([ratings[keep_r], given_r], ignore_index=True),
                       joined.explanations, pd.concat([demos[keep], given], ignore_index=True))


def test_held_out_participant_never_reaches_the_selection(study, synthetic_joined):
    """Changing P03's actual-task data changes P03's own adaptive predictions and the other
    folds' selection scores (they train on P03), but not the hyperparameters chosen for
    P03 nor the training accuracy behind that choice."""
    config = TransferConfig(trials=2, adaptive=SMALL)
    before = transfer_study(study, synthetic_joined, config)
    changed = replace_actual(study, synthetic_joined, "P03", "P05")
    after = transfer_study(study, changed, config)
    h_before = before.hyperparameters.set_index("participant")
    h_after = after.hyperparameters.set_index("participant")
    assert set(h_before.source) == {"lopo"} and set(h_before.training_participants) == {4}
    pd.testing.assert_series_equal(h_before.loc["P03"], h_after.loc["P03"])
    others = h_before.index != "P03"
    assert (h_before.training_accuracy[others] != h_after.training_accuracy[others]).any()
    p03 = {name: t.predictions.query("participant == 'P03' and method == 'adaptive'").true_action_id.tolist()
           for name, t in (("before", before), ("after", after))}
    assert p03["before"] != p03["after"]


def test_tiny_prior_width_is_the_paper_method(study, synthetic_joined):
    """sigma -> 0: the mode never leaves the transferred weights, every prediction is paper's."""
    config = TransferConfig(trials=2, adaptive=AdaptiveConfig(prior_widths=(1e-6,), temperatures=(300.0,),
                                                              per_scale=8, scales=(1.0,)))
    tables = transfer_study(study, synthetic_joined, config)
    rows = tables.predictions.set_index(["participant", "step"])
    paper, adapted = rows[rows.method == "paper"], rows[rows.method == "adaptive"]
    assert paper.accuracy.tolist() == adapted.accuracy.tolist()
    assert [list(p) for p in paper.predicted_action_ids] == [list(p) for p in adapted.predicted_action_ids]


def test_cross_validation_needs_three_participants(study, synthetic_joined):
    from pipeline.model.errors import InputError

    two = JoinedStudy(synthetic_joined.participants[:2], synthetic_joined.ratings,
                      synthetic_joined.explanations, synthetic_joined.demonstrations)
    with pytest.raises(InputError, match="at least 3 participants"):
        transfer_study(study, two, TransferConfig(trials=2, adaptive=SMALL))


# ---------------------------------------------------------------- sessions and the study


@pytest.fixture(scope="module")
def sessions(study, tmp_path_factory):
    """Three synthetic participants as annotated sessions, and a study file with [adaptive]."""
    from tests.helpers import ROOT

    root = tmp_path_factory.mktemp("sessions")
    annotated_sessions(study, root, 3, seed=4)
    given = root / "study-with-adaptive.toml"
    given.write_text((ROOT / "sessions" / "study.toml").read_text()
                     + "\n[adaptive]\ntemperature = 300.0\nprior_width = 2.0\n")
    return root, given


def test_single_session_without_given_hyperparameters_says_why_no_adaptive(sessions, capsys):
    root, _ = sessions
    session = str(root / "sessions" / "P01")
    assert main(["run", session, "--out", str(root / "plain"), "--trials", "5"]) == 0
    printed = capsys.readouterr().out
    assert "adaptive: not reported for a single session" in printed
    assert "cross-validation" in printed
    plain = pd.read_parquet(root / "plain" / "P01" / "predictions.parquet")
    assert "adaptive" not in set(plain.method) and "oracle" in set(plain.method)
    assert not (root / "plain" / "P01" / "hyperparameters.parquet").exists()


def test_study_run_cross_validates_like_study_reproduce(sessions, capsys):
    """Each session's `pipeline run` (inside `study run`) reports `adaptive` with the study
    file's hyperparameters and says so; `study run --adaptive` replaces them with the
    cross-validated ones, and its tables equal `study reproduce --adaptive`'s."""
    root, given = sessions
    out, reproduced = root / "run", root / "reproduced"
    assert main(["study", "run", str(root / "sessions"), "--out", str(out), "--trials", "5",
                 "--study", str(given), "--adaptive"]) == 0
    capsys.readouterr()
    status = pd.read_parquet(out / "study" / "status.parquet")
    transfers = status[status.stage == "transfer"].detail.tolist()
    assert len(transfers) == 3 and all(f"adaptive: hyperparameters from {given}" in d for d in transfers)
    assert all("not cross-validated" in d for d in transfers)
    chosen = pd.read_parquet(out / "P01" / "hyperparameters.parquet")
    assert chosen[["participant", "temperature", "prior_width", "source", "training_participants"]
                  ].values.tolist() == [["P01", 300.0, 2.0, "study.toml", 0]]
    assert chosen.training_accuracy.isna().all()
    assert {"adaptive", "hindsight"} <= set(pd.read_parquet(out / "P01" / "predictions.parquet").method)
    assert main(["study", "reproduce", "--data", str(root / "data"), "--out", str(reproduced),
                 "--trials", "5", "--adaptive"]) == 0
    printed = capsys.readouterr().out
    assert "of 3 leave-one-participant-out folds" in " ".join(printed.split())  # as wrapped on screen
    for name in ("weights", "predictions", "summary", "tests", "hyperparameters"):
        pd.testing.assert_frame_equal(pd.read_parquet(out / "study" / f"{name}.parquet"),
                                      pd.read_parquet(reproduced / f"{name}.parquet"),
                                      check_exact=False, rtol=1e-12)
    assert set(pd.read_parquet(out / "study" / "hyperparameters.parquet").source) == {"lopo"}
    assert (out / "study" / "study.rrd").is_file()
    # run again without [adaptive]: the session's hyperparameters table goes with its rows
    assert main(["run", str(root / "sessions" / "P01"), "--out", str(out), "--trials", "5"]) == 0
    assert not (out / "P01" / "hyperparameters.parquet").exists()
    assert "adaptive" not in set(pd.read_parquet(out / "P01" / "predictions.parquet").method)
