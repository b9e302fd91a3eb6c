"""The answers' figures: self-reported factors against the learned weights and the accuracy,
similarity ratings against the accuracy, as study.toml's [[questionnaire.comparisons]] pair
them, with Spearman's rho printed; in both styles."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from pypdf import PdfReader
from scipy.stats import spearmanr

from pipeline.model.errors import InputError
from pipeline.model.study import ComparisonSpec, parse_study
from pipeline.model.tomlfile import loads_toml
from pipeline.report import figures as fig
from pipeline.report.answer_figures import answers_figure, correlations, panels

# sessions/study.toml's comparisons, written out: the figures follow the data, not code
FACTORS = [(f"{task}_factor_{effort}_effort", f"{side}_{effort}") for effort in ("physical", "mental")
           for task in ("canonical", "actual") for side in ("front", "back")] + [
    (f"{task}_factor_{what}", "accuracy") for what in ("familiarity", "importance")
    for task in ("canonical", "actual")]
SIMILARITY = [("task_similarity", "accuracy"), ("preference_similarity", "accuracy")]


@pytest.fixture(scope="module")
def tables(synthetic_results):
    return synthetic_results.tables()


def by_hand(tables, answer: str, measure: str, method: str) -> tuple[float, float, int]:
    """Spearman's rho from the tables by hand: No/Yes as 0/1, weights or per-participant means."""
    people = tables["participants"].assign(participant=lambda t: t.participant.astype(str))
    x = people.set_index("participant")[answer]
    if isinstance(x.dtype, pd.CategoricalDtype) or x.dtype == object:
        x = x.astype(str).map({"No": 0.0, "Yes": 1.0})
    if measure == "accuracy":
        rows = tables["predictions"][tables["predictions"].method.astype(str) == method]
        y = rows.groupby(rows.participant.astype(str)).accuracy.mean()
    else:
        rows = tables["weights"][tables["weights"].method.astype(str) == method]
        y = rows.set_index(rows.participant.astype(str))[measure]
    both = pd.concat([x.astype(float), y], axis=1).dropna()
    rho, p = spearmanr(both.iloc[:, 0], both.iloc[:, 1])
    return float(rho), float(p), len(both)


def stat_texts(figure) -> dict[str, str]:
    return {t.get_gid(): t.get_text() for ax in figure.axes for t in ax.texts if t.get_gid()}


def test_panels_follow_study_toml(study):
    assert [(a.name, m) for a, m in panels("factors", study.questionnaire)] == FACTORS
    assert [(a.name, m) for a, m in panels("similarity", study.questionnaire)] == SIMILARITY


@pytest.mark.parametrize("style", ["report", "paper"])
def test_each_panel_plots_the_answers_and_prints_spearman(tables, study, style):
    for name, pairs in (("factors", FACTORS), ("similarity", SIMILARITY)):
        item = answers_figure(name, tables, study.questionnaire, style=style)
        assert len(item.figure.axes) == len(pairs)  # one panel per pair, none empty
        texts = stat_texts(item.figure)
        for ax, (answer, measure) in zip(item.figure.axes, pairs, strict=True):
            methods = ["paper", "maxent"]
            for method in methods:
                rho, p, n = by_hand(tables, answer, measure, method)
                text = texts[f"rho/{answer}/{measure}/{method}"]
                assert f"n = {n}" in text and n == 6
                if np.isfinite(rho):
                    assert f"ρ = {rho:+.2f}" in text and (f"p = {p:.3f}" in text or p < 0.001)
                else:
                    assert "ρ undefined" in text
                (markers,) = [c for c in ax.collections
                              if c.get_gid() == f"answers/{answer}/{measure}/{method}"]
                xy = markers.get_offsets()
                assert len(xy) == n
                if measure != "accuracy":
                    weights = tables["weights"][tables["weights"].method == method]
                    expected = weights.sort_values("participant")[measure].to_numpy()
                    np.testing.assert_allclose(xy[:, 1], expected)
            # the statistic sits above the data: every marker below the lowest text line
            top = max(c.get_offsets()[:, 1].max() for c in ax.collections)
            assert top < ax.get_ylim()[1] - 0.2 * (ax.get_ylim()[1] - ax.get_ylim()[0])
        if style == "report":
            assert item.figure.get_suptitle()
        else:
            assert not item.figure.get_suptitle()


def test_written_in_both_styles_with_the_statistic_as_text(tables, study, tmp_path):
    paper = fig.write_figures(tables, tmp_path / "paper", style="paper", questionnaire=study.questionnaire)
    names = [p.name for p in paper]
    assert names[-1] == "captions.md" and {"factors.pdf", "factors.svg", "factors.png",
                                           "similarity.pdf", "similarity.png"} <= set(names)
    text = " ".join(page.extract_text() for page in PdfReader(tmp_path / "paper" / "similarity.pdf").pages)
    rho, p, n = by_hand(tables, "preference_similarity", "accuracy", "paper")
    assert re.search(rf"paper: ρ = {rho:+.2f}, p = {p:.3f}, n = {n}".replace("+", r"\+"), text), text
    assert "How similar" not in text  # no title in the paper style
    captions = (tmp_path / "paper" / "captions.md").read_text()
    assert "## `factors`" in captions and "(a) canonical_factor_physical_effort vs front_physical: paper ρ" \
        in captions
    with Image.open(tmp_path / "paper" / "factors.png") as image:
        assert image.info["dpi"] == pytest.approx((300, 300), abs=0.01)
        pixels = np.asarray(image.convert("RGB"))
    colours = fig.method_colours(["paper", "maxent"], "paper").values()
    for colour in colours:  # the methods' markers are drawn, in the methods' colours
        rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
        assert (np.abs(pixels.astype(int) - rgb).sum(axis=2) < 30).sum() > 200, colour
    report = fig.write_figures(tables, tmp_path / "report", style="report", questionnaire=study.questionnaire)
    assert {"factors.png", "factors.svg", "similarity.png", "similarity.svg"} <= {p.name for p in report}
    with Image.open(tmp_path / "report" / "similarity.png") as image:
        assert image.text["Description"].startswith("Each panel: one questionnaire answer")


def test_without_comparisons_or_answers_there_are_no_answer_figures(tables, study, tmp_path):
    bare = dataclasses.replace(study.questionnaire, comparisons=())
    made = fig.study_figures(tables["predictions"], tables["weights"], tables["summary"], tables["tests"],
                             participants=tables["participants"], questionnaire=bare)
    assert [f.name for f in made] == ["accuracy_per_step", "weights", "participant_accuracy"]
    made = fig.study_figures(tables["predictions"], tables["weights"], tables["summary"], tables["tests"],
                             questionnaire=study.questionnaire)
    assert "factors" not in [f.name for f in made]


def test_the_mapping_is_data(tables, study, tmp_path):
    """Another pairing in study.toml: other panels, and the figure is drawn again."""
    other = dataclasses.replace(study.questionnaire, comparisons=(
        ComparisonSpec("similarity", ("assembly_experience",), ("same_tool", "accuracy")),))
    item = answers_figure("similarity", tables, other)
    assert [t.split("/")[1:3] for t in stat_texts(item.figure) if t.endswith("/paper")] == [
        ["assembly_experience", "same_tool"], ["assembly_experience", "accuracy"]]
    first = fig.write_figures(tables, tmp_path / "a", style="report", questionnaire=study.questionnaire)
    again = fig.write_figures(tables, tmp_path / "b", style="report", questionnaire=other,
                              previous=tmp_path / "a")
    assert (tmp_path / "a" / "weights.png").read_bytes() == (tmp_path / "b" / "weights.png").read_bytes()
    assert (tmp_path / "a" / "similarity.svg").read_bytes() != \
        (tmp_path / "b" / "similarity.svg").read_bytes()
    assert "factors.png" not in {p.name for p in again} and "factors.png" in {p.name for p in first}
    bad = dataclasses.replace(study.questionnaire, comparisons=(
        ComparisonSpec("similarity", ("task_similarity",), ("no_such_feature",)),))
    with pytest.raises(ValueError, match="'no_such_feature' is neither 'accuracy' nor a column"):
        correlations("similarity", tables, bad)


def test_a_comparison_of_a_free_text_answer_is_refused(study):
    text = study.source.read_text().replace(
        'answers = ["task_similarity", "preference_similarity"]',
        'answers = ["task_similarity", "canonical_sequence_reason"]')
    with pytest.raises(InputError, match=r"questionnaire\.comparisons\[3\]\.answers\[1\].*'canonical_"
                       r"sequence_reason' is a text answer: expected the name of a likert or choice"):
        parse_study(loads_toml(text, study.source), study.source)


def test_published_similarity_against_accuracy(published_results, study):
    tables = published_results.tables()
    found = {(c.answer, c.method): c for c in correlations("similarity", tables, study.questionnaire)}
    for answer in ("task_similarity", "preference_similarity"):
        rho, p, n = by_hand(tables, answer, "accuracy", "paper")
        assert found[answer, "paper"].n == n == 19
        assert (found[answer, "paper"].rho, found[answer, "paper"].p) == pytest.approx((rho, p))
    assert (published_results.out / "figures" / "factors.png").is_file()
