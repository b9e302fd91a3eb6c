"""`python -m pipeline.report.adaptive_check`: `adaptive` on simulated studies of the fitted
population, its arithmetic checked by hand on a tiny case (2 studies x 3 participants, a small
particle set and grid, one random-weight trial)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.io import doc_blocks
from pipeline.model.tasks import build_task_graph
from pipeline.report import adaptive_check as check
from pipeline.simulate import load_population, simulate_participants
from pipeline.transfer import AdaptiveConfig, predict_sequence, state_features

SMALL = AdaptiveConfig(temperatures=(100.0, 1000.0), prior_widths=(0.5, 2.0), per_scale=4,
                       scales=(0.5, 1.0))
T_975_1, T_975_2 = 12.706204736, 4.302652730  # Student t quantiles, 1 and 2 degrees of freedom


def test_the_interval_of_given_per_study_gains_by_hand():
    # mean 0.01; sd 0.02 (deviations 0, 0.02, -0.02); SE 0.02 / sqrt 3; half-width t(2) * SE
    interval = check.mean_interval([0.01, 0.03, -0.01])
    half = T_975_2 * 0.02 / math.sqrt(3)
    assert (interval.mean, interval.low, interval.high) == pytest.approx((0.01, 0.01 - half, 0.01 + half))
    assert (interval.positive, interval.studies) == (2, 3)
    assert check.mean_interval([0.02]) == check.Interval(0.02, 0.02, 0.02, 1, 1)  # one study: no width


@pytest.fixture(scope="module")
def tiny(study):
    config = check.check_config(trials=1, adaptive=SMALL)
    population = load_population()
    return [check.simulated_study(study, participants=3, seed=seed, population=population, config=config)
            for seed in (0, 1)]


def test_two_tiny_studies_by_hand(study, tiny):
    for run, seed in zip(tiny, (0, 1), strict=True):
        assert run.seed == seed and set(run.accuracy) == set(check.METHODS)
        assert all(a.shape == (3,) and ((a >= 0) & (a <= 1)).all() for a in run.accuracy.values())
        # hindsight's candidates hold the transferred weights: never below `paper`
        assert (run.accuracy["hindsight"] >= run.accuracy["paper"] - 1e-12).all()
    # the true weights' accuracy is their own greedy prediction of the actual demonstration
    person = simulate_participants(study, 3, 1, population=load_population())[2]
    actual = build_task_graph(study.actual)
    own = predict_sequence(actual, state_features(actual, person.ratings[study.actual_task][:, :2]),
                           person.weights, person.sequences[study.actual_task]).mean_accuracy
    assert tiny[1].accuracy["truth"][2] == pytest.approx(own)

    lines = check.table(tiny)
    row = next(line for line in lines if line.startswith("| `adaptive` |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    gains = [float(np.mean(r.accuracy["adaptive"] - r.accuracy["paper"])) for r in tiny]
    mean = (gains[0] + gains[1]) / 2
    half = T_975_1 * abs(gains[0] - gains[1]) / 2  # sd of two values |a - b| / sqrt 2, SE sd / sqrt 2
    means = [r.accuracy["adaptive"].mean() for r in tiny]
    assert cells[1] == f"{(means[0] + means[1]) / 2:.3f}"
    assert cells[2] == f"{100 * mean:+.1f}"
    assert cells[3] == f"{100 * (mean - half):+.1f} – {100 * (mean + half):+.1f}"
    assert cells[4] == f"{sum(g > 0 for g in gains)} of 2"
    per_person = np.concatenate([r.accuracy["adaptive"] - r.accuracy["paper"] for r in tiny])
    assert cells[5] == f"{(per_person > 0).sum()} of 6 ({(per_person < 0).sum()} below)"
    ceiling = [float(np.mean(r.accuracy["hindsight"] - r.accuracy["truth"])) for r in tiny]
    assert f"`hindsight` − true weights: {100 * np.mean(ceiling):+.1f} points" in "\n".join(lines)


def test_the_same_figures_whatever_the_worker_count_and_seeded(study, tiny):
    config = check.check_config(trials=1, adaptive=SMALL)
    again = check.simulated_study(study, participants=3, seed=0, population=load_population(),
                                  config=config, workers=2)
    for m in check.METHODS:
        np.testing.assert_array_equal(again.accuracy[m], tiny[0].accuracy[m])


def test_the_block_names_its_run_and_the_published_column_appears_with_data(tiny):
    run = doc_blocks.RunInfo("2026-12-20 21:00–21:30 UTC", "2 cores, X, load average 1 1 1 at start",
                             "python -m pipeline.report.adaptive_check --studies 2")
    published = check.StudyAccuracy(None, {m: tiny[0].accuracy[m] for m in check.METHODS if m != "truth"})
    body = check.render_block(tiny, run, participants=3, published=published)
    assert doc_blocks.parse_run(body.splitlines()[:3]) == run
    assert "2 simulated studies of 3 participants" in body
    assert "| published study |" in body.splitlines()[6]
    assert "| true weights |" in body and body.count("unknown") == 1  # no truth for real people


def test_a_page_without_the_block_is_refused_before_any_work(tmp_path, capsys):
    page = tmp_path / "page.md"
    page.write_text("# no markers\n")
    assert check.main(["--studies", "1", "--participants", "3", "--page", str(page)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {page}") and "adaptive-check" in err and "\n" not in err
    assert page.read_text() == "# no markers\n"


def test_the_documented_block_is_a_run_of_this_module_and_the_prose_quotes_it():
    """docs/simulated-population.md holds a whole run (20 studies, the command's defaults), and
    the figure docs/beyond-the-paper.md puts beside the published +3.1 is that block's."""
    text = check.PAGE.read_text()
    body = doc_blocks.block(text, check.BLOCK, page=check.PAGE).splitlines()
    run = doc_blocks.parse_run(body[:3])
    assert run.command.startswith("python -m pipeline.report.adaptive_check --studies 20 ")
    table = [line for line in body if line.startswith("|")]
    columns, rows = doc_blocks.parse_table(table)
    adaptive = dict(zip(columns, next(r for r in rows if r[0] == "`adaptive`"), strict=True))
    assert adaptive["studies with a gain > 0"].endswith(" of 20")
    assert adaptive["published study"].endswith("(+3.1)")
    beyond = (check.PAGE.parent / "beyond-the-paper.md").read_text()
    gain = adaptive["gain over `paper` (points)"]
    low, high = adaptive["95 % interval of the mean gain"].split(" – ")
    assert f"`adaptive` gains **{gain} points** over `paper` (95 % interval {low} to {high})" in " ".join(
        beyond.split())
