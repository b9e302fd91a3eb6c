"""Every cosine to the true weights is printed beside the all-ones vector's (where the
IRL fits start), so a learned figure is read against what no learning scores."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest

from pipeline.cli import main, print_truth
from pipeline.jobs import compare_to_truth
from pipeline.model.study import load_study
from pipeline.simulate import design
from pipeline.transfer import FEATURE_NAMES

ROOT = Path(__file__).resolve().parents[1]
W = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
ONES_COSINE = 21 / math.sqrt(6 * 91)  # Σw / (√6 ‖w‖), ‖w‖² = 1 + 4 + … + 36 = 91: 0.8987


def test_truth_comparison_prints_the_all_ones_cosine_beside_the_learned(tmp_path, capsys):
    truth = tmp_path / "truth.csv"
    pd.DataFrame([{"participant": "P1", **dict(zip(FEATURE_NAMES, W, strict=True))},
                  {"participant": "P2", **dict.fromkeys(FEATURE_NAMES, 0.5)}]).to_csv(truth, index=False)
    weights = pd.DataFrame([
        {"participant": "P1", "method": "paper", **dict(zip(FEATURE_NAMES, W, strict=True))},
        {"participant": "P1", "method": "maxent", **dict.fromkeys(FEATURE_NAMES, 1.0)}])
    comparisons = compare_to_truth(weights, truth)
    assert [c.method for c in comparisons] == ["paper", "maxent"]
    assert comparisons[0].mean == pytest.approx(1.0) and comparisons[0].n == 1
    assert comparisons[0].ones_mean == pytest.approx(ONES_COSINE)  # over P1 only: the one compared
    assert comparisons[1].mean == pytest.approx(ONES_COSINE) == comparisons[1].ones_mean
    print_truth(comparisons)
    assert capsys.readouterr().out.splitlines() == [
        "How close the learned weights are to the true ones (cosine similarity; weights matter only "
        "up to scale), beside the untrained all-ones vector the fits start from:",
        "  paper: mean 1.000, min 1.000 over 1 participants (all-ones: mean 0.899)",
        "  maxent: mean 0.899, min 0.899 over 1 participants (all-ones: mean 0.899)",
    ]


@pytest.mark.filterwarnings("ignore:An input array is constant")  # one fixed w: ρ undefined, not asked
def test_design_report_computes_and_prints_the_all_ones_baseline(study):
    fixed = design.Population(low=W, high=W)  # every simulated participant's true weights are W
    report = design.design_report(study, fixed, participants=3)
    assert report.ones_cosine == pytest.approx(ONES_COSINE)
    assert 0 < report.cosine <= 1 and 0 < report.ones_accuracy <= 1
    text = design.format_report(report)
    assert (f"cosine of the learned to the true weights: mean {report.cosine:.3f}; all-ones to the "
            "true weights: mean 0.899") in text.splitlines()
    assert text.splitlines()[-2].endswith(f"with the untrained all-ones weights: {report.ones_accuracy:.3f}")


def test_study_design_prints_the_baseline_rows(capsys):
    assert main(["study", "design", "--study", str(ROOT / "sessions" / "study.toml"),
                 "--participants", "3"]) == 0
    printed = capsys.readouterr().out.splitlines()
    from pipeline.simulate import load_population  # the default population: the fitted one

    reports = design.design_report(load_study(ROOT / "sessions" / "study.toml"),
                                   load_population("published"), participants=3)
    assert f"| cosine to the true weights | {reports.cosine:.3f} |" in " ".join(printed)
    assert f"| … all-ones to the true weights | {reports.ones_cosine:.3f} |" in " ".join(printed)
    assert f"| … with all-ones weights | {reports.ones_accuracy:.3f} |" in " ".join(printed)


def test_a_bad_truth_file_is_refused_before_any_work(tmp_path, capsys):
    """--truth is read first (it is drawn in the weights figure): a file without the feature
    columns is one line and exit 2, and no output folder is made."""
    bad = tmp_path / "truth.csv"
    bad.write_text("participant,back_physical\nP01,0.5\n")
    assert main(["study", "reproduce", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
                 "--truth", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {bad}: header: missing columns") and "\n" not in err, err
    assert not (tmp_path / "out").exists()


def test_pipeline_run_prints_the_all_ones_accuracy_beside_the_learned(study, tmp_path, capsys):
    """`pipeline run` (what `make run` runs) prints, under the methods' mean accuracies, the
    all-ones weights' own accuracy on the session's actual demonstration, computed here by hand."""
    import numpy as np

    from pipeline.model.tasks import build_task_graph
    from pipeline.simulate import simulate_study
    from pipeline.transfer import predict_sequence, state_features

    [person] = simulate_study(study, tmp_path / "data", 1, seed=8, population="published")
    folder = tmp_path / "sessions" / person.participant
    folder.mkdir(parents=True)
    for task in ("canonical", "actual"):
        rows = "".join(f"{k + 1},{a}\n" for k, a in enumerate(person.sequences[task]))
        (folder / f"{task}.csv").write_text("step,action\n" + rows)
    (folder / "session.toml").write_text(
        f'participant = "{person.participant}"\nquestionnaire = "../../data/survey_data.csv"\n'
        '[recordings.canonical]\ndemonstration = "canonical.csv"\n'
        '[recordings.actual]\ndemonstration = "actual.csv"\n')
    assert main(["run", str(folder), "--out", str(tmp_path / "out"), "--trials", "2"]) == 0
    printed = capsys.readouterr().out.splitlines()
    actual = build_task_graph(study.actual)
    ones = predict_sequence(actual, state_features(actual, person.ratings["actual"][:, :2]), np.ones(6),
                            person.sequences["actual"]).mean_accuracy
    at = next(i for i, line in enumerate(printed) if line.startswith("mean accuracy: paper "))
    assert printed[at + 1] == ("  beside the untrained all-ones weights the fits start from: mean accuracy "
                               f"{ones:.3f}")
