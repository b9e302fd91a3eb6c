"""The study figures: drawn from the tables' values, written as real images, wired into the jobs."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from matplotlib.figure import Figure
from PIL import Image

from pipeline.io.outputs import figure_provenance
from pipeline.jobs.reproduce import write_tables
from pipeline.report import figures as fig
from pipeline.report.figures import FIGURE_BUILDERS, study_figures, write_figures
from pipeline.transfer import BASELINES, REFERENCES
from pipeline.transfer.features import FEATURE_NAMES
from pipeline.transfer.stage import TransferConfig, summarise_predictions

NAMES = ("accuracy_per_step", "weights", "participant_accuracy")
FILES = sorted(f"{n}.{ext}" for n in NAMES for ext in ("png", "svg"))
# `study reproduce` also draws the answers' figures: study.toml declares their comparisons
REPRODUCED = ("accuracy_per_step", "weights", "participant_accuracy", "factors", "similarity")


@pytest.fixture(scope="module")
def synthetic(synthetic_results):
    """`study reproduce` of six synthetic participants (it wrote the figures too)."""
    return synthetic_results.result, synthetic_results.tables()


def by_gid(figure: Figure, gid: str):
    found = [a for ax in figure.axes for a in [*ax.lines, *ax.collections] if a.get_gid() == gid]
    assert len(found) == 1, (gid, len(found))
    return found[0]


def figures_by_name(tables):
    made = study_figures(tables["predictions"], tables["weights"], tables["summary"], tables["tests"])
    return {f.name: f for f in made}


def gids(figure: Figure) -> set[str]:
    return {a.get_gid() for ax in figure.axes for a in [*ax.lines, *ax.collections]} - {None}


def test_accuracy_per_step_is_the_table_mean_with_its_standard_error(synthetic):
    _, tables = synthetic
    predictions = tables["predictions"]
    figure = figures_by_name(tables)["accuracy_per_step"]
    legend = [t.get_text() for t in figure.figure.axes[0].get_legend().get_texts()]
    methods = sorted(set(predictions.method))
    assert "oracle" in methods and len(legend) == len(methods) == len(tables["summary"])
    steps = np.sort(predictions.step.unique())  # numbered as in the table
    for method in methods:
        acc = predictions[predictions.method == method].pivot(index="participant", columns="step",
                                                             values="accuracy").to_numpy()
        mean, se = acc.mean(axis=0), acc.std(axis=0, ddof=1) / np.sqrt(acc.shape[0])
        line = by_gid(figure.figure, f"mean/{method}")
        np.testing.assert_allclose(line.get_xdata(), steps)
        np.testing.assert_allclose(line.get_ydata(), mean, rtol=1e-12)
        summary_mean = tables["summary"].set_index("method").loc[method, "mean_accuracy"]
        assert any(text.endswith(f"mean {summary_mean:.3f}") for text in legend)
        expected_style = ":" if method in REFERENCES else "--" if method in BASELINES else "-"
        assert line.get_linestyle() == expected_style, method
        if method in REFERENCES:  # a reference line: no band, and the caption says what it is
            assert f"band/{method}" not in gids(figure.figure)
            assert f"{fig.method_label(method)}, fitted on the very actual-task demonstration" \
                in figure.caption
            continue
        band = by_gid(figure.figure, f"band/{method}").get_paths()[0].vertices
        for x, lo, hi in zip(steps, mean - se, mean + se, strict=True):
            ys = band[np.isclose(band[:, 0], x), 1]
            assert ys.min() == pytest.approx(lo) and ys.max() == pytest.approx(hi)
    assert "±1 standard error over participants" in figure.caption
    assert "not the \"SE\" the paper printed" in figure.caption


def test_the_legend_hides_no_data(synthetic):
    """Below the axes: however many methods the tables bring, no curve runs under it."""
    _, tables = synthetic
    figure = figures_by_name(tables)["accuracy_per_step"].figure
    renderer = figure.canvas.get_renderer()
    ax = figure.axes[0]
    legend, plot = ax.get_legend().get_window_extent(renderer), ax.get_window_extent(renderer)
    assert legend.y1 < plot.y0


def test_every_participants_weights_per_feature(synthetic):
    _, tables = synthetic
    weights = tables["weights"]
    figure = figures_by_name(tables)["weights"].figure
    participants = sorted(set(weights.participant))
    assert [t.get_text() for t in figure.axes[-1].get_xticklabels()] == participants
    methods = sorted(set(weights.method))
    assert "oracle" in methods
    for feature in FEATURE_NAMES:
        for method in methods:
            markers = by_gid(figure, f"weights/{feature}/{method}")
            points = markers.get_offsets()
            rows = weights[weights.method == method].set_index("participant").loc[participants]
            np.testing.assert_allclose(points[:, 1], rows[feature].to_numpy())
            assert np.array_equal(np.round(points[:, 0]).astype(int), np.arange(len(participants)))
            hollow = tuple(markers.get_facecolor()[0]) == (1.0, 1.0, 1.0, 1.0)
            assert hollow == (method in REFERENCES), method  # a reference's weights: hollow markers


def test_paired_lines_join_each_participants_means(synthetic):
    _, tables = synthetic
    predictions, tests = tables["predictions"], tables["tests"]
    figure = figures_by_name(tables)["participant_accuracy"].figure
    means = predictions.groupby(["method", "participant"]).accuracy.mean()
    titles = [ax.get_title() for ax in figure.axes if ax.axison]
    assert len(titles) == len(tests) and "oracle" in set(tests.method)  # one panel per t-test
    for row in tests.itertuples():
        pairs = by_gid(figure, f"pairs/{row.method}/{row.baseline}")
        dashes = pairs.get_linestyle()[0][1]
        assert (dashes is not None) == (row.method in REFERENCES)  # a reference's lines are dotted
        segments = pairs.get_segments()
        participants = sorted(set(predictions.participant))
        assert len(segments) == len(participants)
        for segment, participant in zip(segments, participants, strict=True):
            np.testing.assert_allclose(segment[:, 1], [means[row.baseline, participant],
                                                       means[row.method, participant]])
        mean_line = by_gid(figure, f"pair-mean/{row.method}/{row.baseline}")
        np.testing.assert_allclose(mean_line.get_ydata(), [means[row.baseline].mean(),
                                                           means[row.method].mean()])
        assert any(f"t({row.df}) = {row.t:.2f}" in title for title in titles)


def test_methods_come_from_the_tables(synthetic):
    """A method the figures never heard of is drawn; a method absent from the tables is not."""
    _, tables = synthetic
    paper = tables["predictions"].query("method == 'paper'")
    extra = paper.assign(method="adaptive", accuracy=np.clip(paper.accuracy + 0.05, 0, 1))
    novel = paper.assign(method="my_method", accuracy=paper.accuracy * 0.5)
    predictions = pd.concat([tables["predictions"].query("method != 'maxent'"), extra, novel])
    summary, tests = summarise_predictions(predictions, ("paper", "my_method"))
    weights = pd.concat([tables["weights"].query("method != 'maxent'"),
                         tables["weights"].query("method == 'paper'").assign(method="my_method")])
    made = {f.name: f.figure for f in study_figures(predictions, weights, summary, tests)}
    drawn = set().union(*map(gids, made.values()))
    present = set(predictions.method)
    assert present == {"paper", "adaptive", "my_method", "oracle", *BASELINES}
    assert {g.split("/")[1] for g in drawn if g.startswith("mean/")} == present
    assert "weights/same_part/maxent" not in drawn
    assert {g.split("/")[2] for g in drawn if g.startswith("weights/same_part/")} == set(weights.method)
    # one panel per t-test row: each method against each baseline, adaptive and oracle also
    # against paper (they are the methods beyond it)
    assert {g for g in drawn if g.startswith("pairs/")} == {
        f"pairs/{r.method}/{r.baseline}" for r in tests.itertuples()}
    assert {("adaptive", "paper"), ("oracle", "paper"), ("my_method", "random_weights")} <= set(
        zip(tests.method, tests.baseline, strict=True))
    np.testing.assert_allclose(by_gid(made["accuracy_per_step"], "mean/my_method").get_ydata(),
                               novel.groupby("step").accuracy.mean().to_numpy())
    assert by_gid(made["accuracy_per_step"], "mean/my_method").get_linestyle() == "-"  # transferred


def test_methods_are_shown_transferred_then_references_then_baselines():
    from pipeline.report import method_role, ordered_methods

    given = ["random_weights", "hindsight", "my_method", "oracle", "random_actions", "maxent", "paper"]
    assert ordered_methods(given) == ["paper", "maxent", "my_method", "oracle", "hindsight",
                                      "random_actions", "random_weights"]
    assert [method_role(m) for m in ("adaptive", "my_method", "oracle", "hindsight", "random_weights")] \
        == ["transferred", "transferred", "reference", "reference", "baseline"]


def test_a_method_given_twice_is_summarised_once(synthetic):
    """`adaptive` named among the methods and present as a method beyond them: one summary row,
    no t-test twice; a summary that repeats a method is refused with a clear message."""
    _, tables = synthetic
    paper = tables["predictions"].query("method == 'paper'")
    predictions = pd.concat([tables["predictions"], paper.assign(method="adaptive")])
    summary, tests = summarise_predictions(predictions, ("paper", "maxent", "adaptive"))
    assert not summary.method.duplicated().any() and set(summary.method) == set(predictions.method)
    assert not tests[["method", "baseline"]].duplicated().any()
    oracle = summary.set_index("method").mean_accuracy["oracle"]
    np.testing.assert_allclose(summary.oracle_gap, oracle - summary.mean_accuracy)
    twice = pd.concat([summary, summary[summary.method == "adaptive"]])
    with pytest.raises(ValueError, match="summary: one row per method expected; adaptive repeated"):
        study_figures(predictions, tables["weights"], twice, tests)


def test_one_participant_has_no_band_and_no_test(synthetic):
    _, tables = synthetic
    one = {k: v[v.participant == "P01"] if "participant" in v else v for k, v in tables.items()}
    one["summary"], one["tests"] = summarise_predictions(one["predictions"])
    made = {f.name: f for f in study_figures(one["predictions"], one["weights"], one["summary"],
                                             one["tests"])}
    gids = {a.get_gid() for ax in made["accuracy_per_step"].figure.axes for a in ax.collections}
    assert not {g for g in gids if g and g.startswith("band/")}
    assert "One participant: no standard error" in made["accuracy_per_step"].caption
    titles = " ".join(ax.get_title() for ax in made["participant_accuracy"].figure.axes)
    assert "undefined (fewer than 2 participants)" in titles


def assert_real_image(path: Path, figure: Figure) -> None:
    with Image.open(path) as image:
        assert image.format == "PNG"
        width, height = figure.get_size_inches() * fig.DPI
        assert image.size == (round(width), round(height))
        pixels = np.asarray(image.convert("RGB")).reshape(-1, 3).astype(np.int32)
    not_white = (pixels < 245).any(axis=1).mean()
    assert 0.02 < not_white < 0.6, not_white  # drawn on, but not a solid block
    colours = np.unique(pixels[:, 0] << 16 | pixels[:, 1] << 8 | pixels[:, 2])
    assert len(colours) > 50  # lines, bands, text: many colours


def test_written_files_are_real_images_with_provenance(synthetic, tmp_path):
    result, tables = synthetic
    record = {"stage": "test", "inputs": {"x": {"sha256": "0" * 64}}}
    paths = write_figures(tables, tmp_path / "figures", provenance=record)
    assert sorted(p.name for p in paths) == FILES == sorted(p.name for p in (tmp_path / "figures").iterdir())
    made = figures_by_name(tables)
    for name in NAMES:
        assert_real_image(tmp_path / "figures" / f"{name}.png", made[name].figure)
        with Image.open(tmp_path / "figures" / f"{name}.png") as image:
            carried = json.loads(image.text["pipeline.provenance"])
            assert carried.pop("figure")["name"] == name  # its fingerprint (test_paper_figures.py)
            assert carried == record
            assert image.text["Description"] == made[name].caption
        root = ET.parse(tmp_path / "figures" / f"{name}.svg").getroot()
        assert root.tag.endswith("svg") and len(list(root.iter())) > 100
        assert figure_provenance(tmp_path / "figures" / f"{name}.svg") == json.loads(
            image.text["pipeline.provenance"])
    again = write_figures(tables, tmp_path / "again", provenance=record)
    for first, second in zip(paths, again, strict=True):
        assert first.read_bytes() == second.read_bytes(), first.name  # deterministic


def test_a_failed_write_leaves_no_partial_file(synthetic, tmp_path, monkeypatch):
    _, tables = synthetic
    calls = []

    def failing_savefig(self, target, **kwargs):
        calls.append(target)
        Path(target).write_bytes(b"half a picture")
        if len(calls) == 3:
            raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", failing_savefig)
    with pytest.raises(OSError, match="disk full"):
        write_figures(tables, tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    # drawn first (the costliest of those these tables make), then the next one fails
    first = next(name for name in FIGURE_BUILDERS if name in fig.drawable(tables, None))
    assert names == [f"{first}.png", f"{first}.svg"]  # whole files only


def test_study_reproduce_writes_the_figures(synthetic):
    """(The CLI's printed lines are run in tests/test_query.py.)"""
    result, tables = synthetic
    assert sorted(p.name for p in (result.out / "figures").iterdir()) == sorted(
        f"{n}.{e}" for n in REPRODUCED for e in ("png", "svg"))
    assert result.figures == [result.out / "figures" / f"{n}.{e}" for n in REPRODUCED
                              for e in ("png", "svg")]
    made = figures_by_name(tables)
    for name in NAMES:
        assert_real_image(result.out / "figures" / f"{name}.png", made[name].figure)


def test_study_run_outputs_have_figures(study, synthetic, tmp_path):
    from pipeline.jobs.study_tables import write_study_outputs

    result, tables = synthetic
    out = tmp_path / "out"
    participants = sorted(set(tables["predictions"].participant))
    answers = pq.read_table(result.out / "participants.parquet")  # Arrow: its fields carry metadata
    for person in participants:  # what `pipeline run` leaves in each participant folder
        write_tables(out / person, {name: frame[frame.participant == person] for name, frame in
                                    tables.items() if "participant" in frame and name != "participants"}
                     | {"participants": answers.filter(pc.field("participant") == person)}, record={})
    sources = [result.out.parent / "data" / "survey_data.csv"]
    study_dir, written = write_study_outputs(out, participants, sources, config=TransferConfig(trials=5),
                                             study=study)
    assert sorted(p.name for p in (study_dir / "figures").iterdir()) == sorted(
        f"{n}.{e}" for n in REPRODUCED for e in ("png", "svg"))  # the answers' too: from study.toml
    accuracy = figures_by_name(written)["accuracy_per_step"].figure
    np.testing.assert_allclose(by_gid(accuracy, "mean/paper").get_ydata(),
                               tables["predictions"].query("method == 'paper'")
                               .groupby("step").accuracy.mean().to_numpy())
    assert_real_image(study_dir / "figures" / "weights.png", figures_by_name(written)["weights"].figure)


def test_published_figures(published_results):
    """On the published data: the paper method's first point is 11/19, its legend 0.870."""
    result, tables = published_results.result, published_results.tables()
    made = figures_by_name(tables)
    line = by_gid(made["accuracy_per_step"].figure, "mean/paper")
    assert line.get_ydata()[0] == pytest.approx(11 / 19)
    legend = [t.get_text() for t in made["accuracy_per_step"].figure.axes[0].get_legend().get_texts()]
    assert "transferred (paper IRL): mean 0.870" in legend
    assert "paired t(18) = 14.22, p < 0.001" in " ".join(
        ax.get_title() for ax in made["participant_accuracy"].figure.axes)
    for name in NAMES:
        assert_real_image(result.out / "figures" / f"{name}.png", made[name].figure)
