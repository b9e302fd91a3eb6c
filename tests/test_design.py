"""`pipeline study design`: which weights can a canonical task teach?"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.jobs.design import run_design
from pipeline.model.study import load_study
from pipeline.simulate import design
from pipeline.simulate.design import Population
from tests.helpers import ROOT, toy_task_features

A, B, C = 0, 1, 2
VARIANT = ROOT / "sessions" / "design" / "canonical-two-tools.toml"
N = 60  # simulated participants per report in these tests (the command's default is 200)


def test_optimality_ranges_by_hand():
    """Toy task, orders abc, acb, bac, with feature counts e2, e1 and 2 e0 (hand-made
    features). The demo a, c, b is optimal iff w1 >= w2 and w1 >= 2 w0. At w = (1, 4, 1, ...):
    w0 may go from 0 to 2x, w1 from 0.5x up, w2 from 0 to 4x; w3..w5 are never exercised."""
    graph, phi = toy_task_features()
    ranges = design.optimality_ranges(graph, phi, np.array([1.0, 4.0, 1.0, 1.0, 1.0, 1.0]), (A, C, B))
    np.testing.assert_array_equal(ranges, [[0, 2], [0.5, np.inf], [0, 4], [0, np.inf], [0, np.inf],
                                           [0, np.inf]])


def one_at_a_time(feature: str) -> Population:
    """Only `feature` varies, U[0.2, 1); the others are fixed at 0.6."""
    low, high = [0.6] * 6, [0.6] * 6
    i = design.FEATURE_NAMES.index(feature)
    low[i], high[i] = 0.2, 1.0
    return Population(tuple(low), tuple(high))


def test_recovers_an_exercised_weight_and_flags_one_that_is_not(study):
    """The published canonical task orders actions of different effort early or late, so
    the front effort weights shape the demonstration: varied alone, front_physical is
    recovered (rho >= 0.7). Only one pair of its actions shares a tool, so same_tool barely
    matters: varied alone it is not identifiable, and for most participants the
    demonstration stays optimal however large that weight gets."""
    exercised = design.design_report(study, one_at_a_time("front_physical"), participants=N)
    assert exercised.feature("front_physical").identifiable
    assert exercised.feature("front_physical").spearman >= 0.7
    idle = design.design_report(study, one_at_a_time("same_tool"), participants=N).feature("same_tool")
    assert not idle.identifiable and idle.spearman < 0.5
    assert idle.optimal_at_top >= 0.9 and np.isinf(idle.range_high)


def test_printed_reports_for_both_optimal_populations(capsys):
    assert main(["study", "design", "--study", str(ROOT / "sessions" / "study.toml"), "--study",
                 str(VARIANT), "--participants", "5", "--population", "optimal"]) == 0
    printed = capsys.readouterr().out
    for label in ("U[0.2, 1)^6", "U[0, 1)^6"):
        assert printed.count(f"weights {label} · 5 simulated participants") == 2  # one per study file
    assert printed.count("| same_tool |") == 5  # four reports and the comparison, one row each
    assert "| feature | Spearman ρ | identifiable (ρ ≥ 0.7) |" in printed
    assert printed.count("accuracy on the actual task with the learned weights") == 4
    assert "canonical-two-tools.toml U[0, 1)^6 |" in printed.splitlines()[-12]  # the comparison's head


def test_the_variant_identifies_same_tool_better(study):
    reports = run_design([ROOT / "sessions" / "study.toml", VARIANT], participants=N, population="optimal")
    published, variant = reports[:2], reports[2:]
    for p, v in zip(published, variant, strict=True):
        assert p.population == v.population
        assert v.feature("same_tool").spearman > p.feature("same_tool").spearman + 0.15
        assert 0.9 <= p.actual_accuracy <= 1.0 and 0.9 <= v.actual_accuracy <= 1.0
    comparison = design.format_comparison(reports)
    assert comparison.splitlines()[0].count("|") == 6  # feature + four reports
    assert f"{published[0].feature('same_tool').spearman:.2f}" in comparison


def test_variant_is_data_and_same_seed_same_report():
    variant = load_study(VARIANT)
    assert [a.tool for a in variant.canonical.actions].count("wire pliers") == 2
    population = design.populations()[1]
    first = design.design_report(variant, population, participants=10, seed=5)
    assert first == design.design_report(variant, population, participants=10, seed=5)
    assert first != design.design_report(variant, population, participants=10, seed=6)


@pytest.mark.parametrize(("argv", "where"), [
    (["--participants", "2"], "--participants"),
    (["--study", "missing.toml"], "missing.toml"),
])
def test_bad_input_is_one_line_exit_2(argv, where, capsys, tmp_path):
    assert main(["study", "design", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and where in err and "\n" not in err


def test_the_default_is_the_fitted_population_with_noisy_demonstrations(capsys):
    """`study design` simulates the population fitted to the published study unless told
    `--population optimal`; its canonical demonstrations are often not optimal for the true
    weights, and the report says for how many (the optimality ranges are over those that are)."""
    from pipeline.simulate import load_population

    study = load_study(ROOT / "sessions" / "study.toml")
    assert main(["study", "design", "--study", str(ROOT / "sessions" / "study.toml"),
                 "--participants", "3", "--seed", "2"]) == 0
    printed = capsys.readouterr().out
    report = design.design_report(study, load_population("published"), participants=3, seed=2)
    assert printed.count("weights `published` population (fitted, noisy demonstrations) · "
                         "3 simulated participants, seed 2") == 1
    assert "U[0.2, 1)^6" not in printed
    assert report.demo_optimal < 1  # the canonical task's temperatures are high: noisy demonstrations
    assert (f"canonical demonstrations optimal for the true weights: {report.demo_optimal:.0%}"
            in printed)
    assert f"with the untrained all-ones weights: {report.ones_accuracy:.3f}" in printed


def test_a_demonstration_not_optimal_for_the_weights_has_no_range():
    """Toy task: a, c, b is optimal iff w1 >= w2 and w1 >= 2 w0; at w = (1, 1, 4, ...) it is not."""
    graph, phi = toy_task_features()
    ranges = design.optimality_ranges(graph, phi, np.array([1.0, 1.0, 4.0, 1.0, 1.0, 1.0]), (A, C, B))
    assert ranges.shape == (6, 2) and np.isnan(ranges).all()
