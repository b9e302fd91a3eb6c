"""`pipeline study reproduce`: the published figures, the tables' contracts, atomic output."""

from __future__ import annotations

import shutil

import duckdb
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline.cli import main
from pipeline.io.layout import OUTPUT_MARKER
from pipeline.io.provenance import sha256_file
from pipeline.io.tables import read_provenance, table_schema
from pipeline.jobs.reproduce import reproduce
from pipeline.join import participants_schema
from pipeline.model.errors import OutputError
from pipeline.simulate.study import simulate_study
from pipeline.transfer.stage import TransferConfig

TABLES = ["participants", "ratings", "explanations", "demonstrations", "weights", "predictions", "summary",
          "tests"]


@pytest.fixture(scope="module")
def published(study, study_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("published") / "out"
    return reproduce(study, study_data, out, config=TransferConfig())


def by_method(summary: pd.DataFrame, method: str) -> pd.Series:
    return summary.set_index("method").loc[method]


def test_published_figures(published):
    summary, tests = published.tables.summary, published.tables.tests
    assert set(summary.n_participants) == {19}
    assert by_method(summary, "paper").mean_accuracy == pytest.approx(0.870, abs=0.005)
    assert by_method(summary, "random_actions").mean_accuracy == pytest.approx(0.5431, abs=0.0005)
    assert by_method(summary, "random_weights").mean_accuracy == pytest.approx(0.83, abs=0.015)
    assert by_method(summary, "random_actions").se_timesteps == pytest.approx(0.057, abs=0.002)
    test = tests.set_index(["method", "baseline"])
    assert 12.5 <= test.loc[("paper", "random_actions")].t <= 15.5
    paper_vs_weights = test.loc[("paper", "random_weights")]
    assert 2.0 <= paper_vs_weights.t <= 4.0 and paper_vs_weights.p < 0.05
    assert set(test.df) == {18}
    assert "maxent" in set(summary.method)  # reported beside the paper method


def test_first_step_matches_the_paper(published):
    """Random baselines score 1/3 at step 0; the paper method gets 11 of 19 first actions."""
    first = published.tables.predictions.query("step == 0").groupby("method").accuracy
    assert first.mean()["random_actions"] == pytest.approx(1 / 3)
    assert first.sum()["paper"] == pytest.approx(11)


def test_t_tests_agree_with_scipy(published):
    from scipy import stats

    acc = published.tables.predictions.groupby(["method", "participant"]).accuracy.mean()
    for row in published.tables.tests.itertuples():
        ref = stats.ttest_rel(acc[row.method], acc[row.baseline])
        assert row.t == pytest.approx(ref.statistic) and row.p == pytest.approx(ref.pvalue)


def test_tables_follow_their_contracts(published, study, study_data):
    for name in TABLES:
        path = published.out / f"{name}.parquet"
        schema = pq.read_schema(path)
        # participants: the declared leading column, then the study file's answers
        declared = participants_schema(study) if name == "participants" else table_schema(name)
        assert schema.names == declared.names
        assert [f.type for f in schema] == [f.type for f in declared]
        record = read_provenance(path)
        assert record["inputs"]["questionnaire"]["sha256"] == sha256_file(
            study_data / "survey_data.csv")
        assert record["parameters"]["trials"] == 100 and record["version"]
    predictions = pd.read_parquet(published.out / "predictions.parquet")
    assert len(predictions) == 19 * 17 * 5
    assert set(predictions.method) == {"paper", "maxent", "random_actions", "random_weights", "oracle"}


def test_analysts_can_query_with_duckdb(published):
    rows = duckdb.sql(
        f"select method, avg(accuracy) as acc from '{published.out}/predictions.parquet' "
        "group by method order by acc desc").fetchall()
    assert rows[0][0] in {"paper", "maxent"} and rows[-1][0] == "random_actions"


def test_no_identifying_values_in_any_output(published, study, study_data):
    """No identifying value, and no identifying column (by name or as an answer's Qualtrics id
    in the field metadata), in any table of the output, participants.parquet included."""
    raw = pd.read_csv(study_data / "survey_data.csv", skiprows=[1, 2], dtype=str)
    secrets = {v for c in ("IPAddress", "ResponseId") for v in raw[c].dropna()}
    identifying = set(study.questionnaire.identifying_columns)
    assert {"IPAddress", "LocationLatitude", "RecipientEmail", "ResponseId"} <= identifying
    files = sorted(published.out.rglob("*.parquet"))
    assert {f"{name}.parquet" for name in TABLES} <= {path.name for path in files}
    for path in files:
        table = pq.read_table(path)
        ids = {f.metadata[b"qualtrics_id"].decode() for f in table.schema
               if f.metadata and b"qualtrics_id" in f.metadata}
        assert not (set(table.column_names) | ids) & identifying, path.name
        text = table.to_pandas().to_csv()
        assert not any(secret in text for secret in secrets), path.name


def test_same_inputs_same_outputs(published, study, study_data, tmp_path):
    again = reproduce(study, study_data, tmp_path / "again", config=TransferConfig())
    for name in TABLES:
        pd.testing.assert_frame_equal(pd.read_parquet(published.out / f"{name}.parquet"),
                                      pd.read_parquet(again.out / f"{name}.parquet"))


@pytest.fixture()
def synthetic(study, tmp_path):
    data = tmp_path / "data"
    simulate_study(study, data, n_participants=5, seed=3)
    return data


def test_rerun_replaces_output_whole(study, synthetic, tmp_path):
    """The tables the last run recorded go; the folder is exactly the seven tables, the figures
    and the marker afterwards. A copy of a table (provenance and all) is not in the record: it
    is refused and kept (issue 17 changed this rule; tests/test_ownership.py)."""
    out = tmp_path / "out"
    reproduce(study, synthetic, out, config=TransferConfig(trials=5))
    (out / "summary.parquet").unlink()  # one of its own tables gone: the rest is still its own
    reproduce(study, synthetic, out, config=TransferConfig(trials=7))
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [OUTPUT_MARKER, "figures", *(f"{t}.parquet" for t in TABLES)])
    shutil.copy(out / "summary.parquet", out / "summary_of_an_older_run.parquet")
    with pytest.raises(OutputError, match="summary_of_an_older_run.parquet"):
        reproduce(study, synthetic, out, config=TransferConfig(trials=5))
    assert (out / "summary_of_an_older_run.parquet").read_bytes() == (out / "summary.parquet").read_bytes()


def corrupt_rating(data, value):
    lines = (data / "survey_data.csv").read_text().splitlines()
    header = lines[0].split(",")
    row = lines[4].split(",")
    row[header.index("Q7_2")] = value
    lines[4] = ",".join(row)
    (data / "survey_data.csv").write_text("\n".join(lines) + "\n")


def cli_error(capsys, *argv) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    return err


@pytest.mark.parametrize("value", ["0", "8"])
def test_cli_bad_rating_exits_2_and_writes_nothing(synthetic, tmp_path, capsys, value):
    corrupt_rating(synthetic, value)
    err = cli_error(capsys, "study", "reproduce", "--data", str(synthetic), "--out",
                    str(tmp_path / "out"))
    assert "survey_data.csv" in err and "participant P02" in err and "column Q7_2" in err
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["data"]  # no staging left behind


def test_cli_failure_keeps_previous_output(study, synthetic, tmp_path, capsys):
    out = tmp_path / "out"
    reproduce(study, synthetic, out, config=TransferConfig(trials=5))
    before = pd.read_parquet(out / "weights.parquet")
    corrupt_rating(synthetic, "9")
    cli_error(capsys, "study", "reproduce", "--data", str(synthetic), "--out", str(out))
    pd.testing.assert_frame_equal(pd.read_parquet(out / "weights.parquet"), before)


def test_cli_infeasible_and_unknown_actions(synthetic, tmp_path, capsys):
    demos = synthetic / "complex_demos.csv"
    rows = [line.split(",") for line in demos.read_text().splitlines()]
    original = [r[:] for r in rows]
    rows[0][2] = "7"  # propeller base first: needs all propellers screwed
    demos.write_text("\n".join(",".join(r) for r in rows) + "\n")
    err = cli_error(capsys, "study", "reproduce", "--data", str(synthetic), "--out",
                    str(tmp_path / "out"))
    assert "complex_demos.csv: participant P03, step 0, action 7" in err
    assert "needs 'screw propeller' done" in err
    original[3][0] = "insert bolt"
    demos.write_text("\n".join(",".join(r) for r in original) + "\n")
    err = cli_error(capsys, "study", "reproduce", "--data", str(synthetic), "--out",
                    str(tmp_path / "out"))
    assert "row 4, column 1, participant P01" in err and "got 'insert bolt'" in err
    assert not (tmp_path / "out").exists()


def test_cli_missing_participant_column(synthetic, tmp_path, capsys):
    path = synthetic / "survey_data.csv"
    path.write_text(path.read_text().replace("Q1,", "Q1x,", 1))
    err = cli_error(capsys, "study", "reproduce", "--data", str(synthetic), "--out",
                    str(tmp_path / "out"))
    # a renamed column: the one line names the missing and the unexpected one
    assert "survey_data.csv: row 1: columns do not match the study file's questionnaire mapping: " \
        "missing Q1; unexpected Q1x" in err


def test_cli_malformed_study(synthetic, tmp_path, capsys):
    bad = tmp_path / "study.toml"
    bad.write_text("name = 'x'\ncanonical_task = 'canonical'\n")
    err = cli_error(capsys, "study", "reproduce", "--study", str(bad), "--data", str(synthetic),
                    "--out", str(tmp_path / "out"))
    assert "study.toml" in err and "required property" in err


def test_cli_end_to_end_on_synthetic_study(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "out"
    assert main(["simulate", "study", "--out", str(data), "--participants", "6", "--seed", "1"]) == 0
    assert main(["study", "reproduce", "--data", str(data), "--out", str(out), "--trials", "10",
                 "--truth", str(data / "truth_weights.csv")]) == 0
    printed = capsys.readouterr().out
    assert "random actions" in printed and "t(5)" in printed and "cosine" in printed
    truth = pd.read_csv(data / "truth_weights.csv")
    # the CLI's default population, fitted to the published study: weights on the simplex
    weights = truth.iloc[:, 1:].to_numpy()
    assert len(truth) == 6 and np.all(weights >= 0) and np.allclose(weights.sum(axis=1), 1.0)
    assert len(pd.read_parquet(out / "weights.parquet")) == 6 * 3  # paper, maxent, oracle


def test_synthetic_study_is_deterministic(study, tmp_path):
    simulate_study(study, tmp_path / "a", 4, seed=9)
    simulate_study(study, tmp_path / "b", 4, seed=9)
    for name in ("survey_data.csv", "canonical_demos.csv", "complex_demos.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    shutil.rmtree(tmp_path / "b")
