"""The methods beyond the paper on the published data: the paper's rows unchanged, the
oracle's gap, `adaptive` under leave-one-participant-out cross-validation, as printed."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main
from pipeline.jobs.reproduce import load_published_study, locate_inputs, reproduce
from pipeline.model.tasks import build_task_graph
from pipeline.transfer.features import FEATURE_NAMES, state_features
from pipeline.transfer.predict import predict_sequence
from pipeline.transfer.stage import BASELINES, TransferConfig, gap_by_step

PAPER_METHODS = ("paper", "maxent", *BASELINES)
TABLES = ("weights", "predictions", "summary", "tests", "hyperparameters")


@pytest.fixture(scope="module")
def paper_only(study, study_data, tmp_path_factory):
    """The tables as they were before the methods beyond the paper, as written."""
    result = reproduce(study, study_data, tmp_path_factory.mktemp("paper") / "out",
                       config=TransferConfig(oracle=False))
    return {name: pd.read_parquet(path) for name, path in result.files.items()}


@pytest.fixture(scope="module")
def beyond(study_data, tmp_path_factory):
    """`pipeline study reproduce --adaptive`, its tables and what it printed."""
    out = tmp_path_factory.mktemp("beyond") / "out"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["study", "reproduce", "--data", str(study_data), "--out", str(out), "--adaptive"]) == 0
    return {name: pd.read_parquet(out / f"{name}.parquet") for name in TABLES}, printed.getvalue()


def test_the_papers_rows_are_unchanged(paper_only, beyond):
    tables, _ = beyond
    for name, methods in (("predictions", PAPER_METHODS), ("weights", ("paper", "maxent"))):
        ours = tables[name][tables[name].method.isin(methods)].reset_index(drop=True)
        pd.testing.assert_frame_equal(ours, paper_only[name], check_exact=True)
    old = paper_only["summary"]
    assert old.oracle_gap.isna().all()  # no oracle rows: no gap
    pd.testing.assert_frame_equal(tables["summary"].iloc[:4].drop(columns="oracle_gap"),
                                  old.drop(columns="oracle_gap"), check_exact=True)
    pd.testing.assert_frame_equal(tables["tests"].iloc[:4], paper_only["tests"], check_exact=True)
    assert tables["summary"].method.tolist() == [*PAPER_METHODS, "oracle", "adaptive", "hindsight"]


def test_oracle_is_the_paper_irl_on_the_actual_demonstration(study, study_data, beyond):
    tables, _ = beyond
    weights = tables["weights"].set_index(["method", "participant"])
    oracle = weights.loc["oracle"]
    assert len(oracle) == 19 and oracle.converged.all()
    data = load_published_study(study, locate_inputs(study_data)).participant(study, "P04")
    graph = build_task_graph(study.actual)
    again = predict_sequence(graph, state_features(graph, data.actual_ratings),
                             oracle.loc["P04", list(FEATURE_NAMES)].to_numpy(float), data.actual_sequence)
    rows = tables["predictions"].query("method == 'oracle' and participant == 'P04'").sort_values("step")
    np.testing.assert_array_equal(rows.accuracy, again.accuracy)
    summary = tables["summary"].set_index("method")
    np.testing.assert_allclose(summary.oracle_gap, summary.mean_accuracy["oracle"] - summary.mean_accuracy)
    # docs/beyond-the-paper.md's finding: fitted on the actual demo itself, the paper IRL does no better
    assert abs(summary.oracle_gap["paper"]) < 0.01


def test_gap_by_step_is_the_difference_of_the_step_means(beyond):
    tables, printed = beyond
    predictions = tables["predictions"]
    gap = gap_by_step(predictions, "oracle", "paper")
    means = predictions.groupby(["method", "step"]).accuracy.mean()
    np.testing.assert_allclose(gap.gap, means["oracle"] - means["paper"])
    assert len(gap) == 17
    assert "oracle − paper: " + f"{gap.gap.mean():+.3f}" in printed
    assert " ".join(f"{g:+.2f}" for g in gap.gap) in " ".join(printed.split())  # as wrapped


def test_adaptive_beats_paper_by_the_target_under_cross_validation(beyond):
    tables, printed = beyond
    summary = tables["summary"].set_index("method").mean_accuracy
    assert summary["adaptive"] - summary["paper"] >= 0.015
    chosen = tables["hyperparameters"]
    assert len(chosen) == 19 and set(chosen.source) == {"lopo"}
    assert set(chosen.training_participants) == {18} and chosen.method.eq("adaptive").all()
    tests = tables["tests"].set_index(["method", "baseline"])
    for baseline in (*BASELINES, "paper"):
        assert tests.loc[("adaptive", baseline)].t > 0
    assert "leave-one-participant-out folds" in printed and "adaptive − paper: +" in printed
    # hindsight searches the particles, the transferred weights among them: never below paper
    per = tables["predictions"].groupby(["method", "participant"]).accuracy.mean()
    assert (per["hindsight"] >= per["paper"] - 1e-12).all()
