"""`--figures paper`: text as text, captions outside the image, one colour per method, no empty
panel, steps as in the tables, the true weights drawn; figures redrawn only when their tables
change."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from matplotlib import rc_context
from PIL import Image
from pypdf import PdfReader

from pipeline.cli import main
from pipeline.io.outputs import figure_provenance
from pipeline.report import figures as fig
from pipeline.report.figures import OKABE_ITO, study_figures, write_figures
from pipeline.transfer.features import FEATURE_NAMES

NAMES = ("accuracy_per_step", "weights", "participant_accuracy")
SVG = "{http://www.w3.org/2000/svg}"


@pytest.fixture(scope="module")
def tables(synthetic_results):
    """The synthetic study's tables, true weights, and a first participant the transfer did worse
    for than random actions (the synthetic study has none; the figures only draw the values)."""
    tables = synthetic_results.tables()
    people = sorted(set(tables["weights"].participant))
    predictions = tables["predictions"].copy()
    worse = (predictions.participant == people[0]) & (predictions.method == "paper")
    predictions.loc[worse, "accuracy"] = 0.0
    tables["predictions"] = predictions
    rng = np.random.default_rng(3)
    truth = pd.DataFrame({"participant": people,
                          **{f: rng.uniform(0.2, 1.0, len(people)) for f in FEATURE_NAMES}})
    return {**tables, "truth": truth}


@pytest.fixture(scope="module")
def paper(tables, tmp_path_factory):
    folder = tmp_path_factory.mktemp("paper") / "figures"
    written = write_figures(tables, folder, provenance={"stage": "test"}, style="paper")
    made = {f.name: f for f in study_figures(tables["predictions"], tables["weights"], tables["summary"],
                                             tables["tests"], truth=tables["truth"], style="paper")}
    return folder, written, made


def pdf_text_and_fonts(path: Path) -> tuple[str, set[str]]:
    reader = PdfReader(path)
    text = " ".join(page.extract_text() for page in reader.pages)
    subtypes = set()
    for page in reader.pages:
        for font in page["/Resources"]["/Font"].values():
            font = font.get_object()
            if font["/Subtype"] == "/Type0":  # a composite font: what its glyphs are is below
                font = font["/DescendantFonts"][0].get_object()
            subtypes.add(str(font["/Subtype"]))
    return text, subtypes


def test_paper_style_writes_pdf_svg_300dpi_png_and_captions(paper):
    folder, written, made = paper
    assert [p.name for p in written] == [f"{n}.{e}" for n in NAMES for e in ("pdf", "svg", "png")] \
        + ["captions.md"]
    assert sorted(p.name for p in folder.iterdir()) == sorted(p.name for p in written)
    captions = (folder / "captions.md").read_text()
    for name in NAMES:
        assert f"## `{name}`\n\n{made[name].caption}\n" in captions
        with Image.open(folder / f"{name}.png") as image:
            assert image.info["dpi"] == pytest.approx((300, 300), abs=0.01)
            width, height = made[name].figure.get_size_inches() * 300
            assert image.size == (round(width), round(height))
        assert figure_provenance(folder / f"{name}.svg")["stage"] == "test"


def test_pdf_text_is_text_and_holds_no_title_or_caption(paper):
    folder, _, made = paper
    expected = {"accuracy_per_step": "next-action accuracy", "weights": "learned weight",
                "participant_accuracy": "participant's mean accuracy"}
    for name in NAMES:
        text, fonts = pdf_text_and_fonts(folder / f"{name}.pdf")
        assert expected[name] in text  # extractable: glyphs, not paths
        assert fonts and fonts <= {"/TrueType", "/CIDFontType2"}  # fonttype 42: no /Type3
        caption_start = made[name].caption[:40]
        assert caption_start not in text and caption_start[:25] not in text
        for title in ("Next-action prediction", "Weights learned", "Learned weights per",
                      "Per-participant mean accuracy", "paired t("):
            assert title not in text, (name, title)
        assert not made[name].figure.get_suptitle()
    assert not made["accuracy_per_step"].figure.axes[0].get_title()


def pdf_font_names(path: Path) -> set[str]:
    """The base font names of every font on every page, without their subset prefixes."""
    names = set()
    for page in PdfReader(path).pages:
        for font in page["/Resources"]["/Font"].values():
            names.add(str(font.get_object()["/BaseFont"]).split("+")[-1])
    return names


def test_paper_text_is_set_in_stix_tick_labels_included(paper):
    """Tick labels are made when a figure is drawn: the typeface must hold at saving too."""
    folder, _, _ = paper
    for name in NAMES:
        assert pdf_font_names(folder / f"{name}.pdf") == {"STIXGeneral-Regular"}, name
        families = {e.get("style", "") for e in ET.parse(folder / f"{name}.svg").iter(f"{SVG}text")}
        assert families and all("font-family: 'STIXGeneral', serif" in f for f in families), name


def test_report_style_keeps_title_and_caption_in_the_image(tables):
    made = {f.name: f for f in study_figures(tables["predictions"], tables["weights"], tables["summary"],
                                             tables["tests"])}
    texts = [t.get_text() for t in made["accuracy_per_step"].figure.texts]
    assert any(made["accuracy_per_step"].caption[:40] in t.replace("\n", " ") for t in texts)
    assert made["accuracy_per_step"].figure.axes[0].get_title().startswith("Next-action prediction")


def svg_colours(path: Path) -> dict[str, set[str]]:
    """The fill and stroke colours inside each `<g id=...>` an artist's gid made."""
    out: dict[str, set[str]] = {}
    for group in ET.parse(path).getroot().iter(f"{SVG}g"):
        gid = group.get("id", "")
        if "/" not in gid:
            continue
        colours = set()
        for element in group.iter():
            style = element.get("style", "")
            for key in ("fill", "stroke"):
                found = re.search(rf"(?:^|;)\s*{key}:\s*(#[0-9a-fA-F]{{6}})", style)
                if found:
                    colours.add(found.group(1).lower())
        out[gid] = colours - {"#ffffff"}  # a reference's hollow marker is filled white
    return out


def test_one_colour_per_method_in_every_figure(paper, tables):
    folder, _, _ = paper
    per_method: dict[str, set[str]] = {}
    worse_seen = set()
    for name in NAMES:
        for gid, colours in svg_colours(folder / f"{name}.svg").items():
            kind, *rest = gid.split("/")
            if kind in ("mean", "band"):
                method = rest[0]
            elif kind == "weights":
                method = rest[1]
                if method == "truth":
                    assert colours == {fig.TRUTH_COLOUR.lower()}
                    continue
            elif kind in ("pairs", "pair-mean"):
                method = rest[0]
                worse_seen |= colours & {fig.WORSE_COLOUR["paper"].lower()}
                colours = colours - {fig.WORSE_COLOUR["paper"].lower()}
            else:
                continue
            per_method.setdefault(method, set()).update(colours)
    methods = set(tables["predictions"].method)
    assert set(per_method) == methods
    for method, colours in per_method.items():
        assert len(colours) == 1, (method, colours)  # the same colour in all three figures
    colour_of = {m: next(iter(c)) for m, c in per_method.items()}
    assert len(set(colour_of.values())) == len(colour_of)  # and one method per colour
    assert set(colour_of.values()) <= {c.lower() for c in OKABE_ITO.values()}
    for other in (fig.WORSE_COLOUR["paper"], fig.TRUTH_COLOUR):  # "did worse", "true": no method
        assert other.lower() not in colour_of.values()
    assert worse_seen  # the synthetic study has participants a method did worse for


def test_colours_do_not_depend_on_which_methods_are_beside():
    alone = fig.method_colours(["random_weights"], "paper")
    together = fig.method_colours(["paper", "maxent", "random_weights", "my_method"], "paper")
    assert alone["random_weights"] == together["random_weights"] == OKABE_ITO["orange"]
    assert fig.method_colours(["my_method"], "paper") == {"my_method": together["my_method"]}


def axes_with_data(figure) -> list:
    return [ax for ax in figure.axes if ax.lines or ax.collections]


def test_no_empty_panels(paper, tables):
    _, _, made = paper
    for name in NAMES:
        assert len(axes_with_data(made[name].figure)) == len(made[name].figure.axes), name
    pairs = fig.comparisons(tables["predictions"], tables["tests"])
    assert len(made["participant_accuracy"].figure.axes) == len(pairs)
    report = fig.participant_accuracy_figure(tables["predictions"], tables["tests"])
    assert len(axes_with_data(report.figure)) == len(pairs)  # the report grid: only its layout differs
    for letter, (method, baseline) in zip("abcdefgh", pairs, strict=False):
        assert f"({letter}) {fig.method_label(method)} vs {fig.method_label(baseline)}: paired t(" \
            in made["participant_accuracy"].caption


def test_steps_are_numbered_as_in_the_tables(paper, tables):
    _, _, made = paper
    report = fig.accuracy_per_step_figure(tables["predictions"], tables["summary"])
    steps = np.sort(tables["predictions"].step.unique())
    assert steps[0] == 0
    for figure in (made["accuracy_per_step"].figure, report.figure):
        line = next(a for a in figure.axes[0].lines if a.get_gid() == "mean/paper")
        np.testing.assert_array_equal(line.get_xdata(), steps)
        assert list(figure.axes[0].get_xticks()) == list(steps)


def test_true_weights_are_drawn(paper, tables):
    _, _, made = paper
    truth = tables["truth"]
    people = sorted(set(tables["weights"].participant))
    for feature in FEATURE_NAMES:
        found = [c for ax in made["weights"].figure.axes for c in ax.collections
                 if c.get_gid() == f"weights/{feature}/truth"]
        assert len(found) == 1
        xy = found[0].get_offsets()
        np.testing.assert_array_equal(xy[:, 0], [people.index(p) for p in truth.participant])
        np.testing.assert_allclose(xy[:, 1], truth[feature])
    without = fig.weights_figure(tables["weights"], style="paper")
    assert not any(str(c.get_gid()).endswith("/truth") for ax in without.figure.axes for c in ax.collections)


def drawn(monkeypatch) -> list[str]:
    calls: list[str] = []
    for name in ("weights_figure", "participant_accuracy_figure", "accuracy_per_step_figure"):
        original = getattr(fig, name)

        def wrapper(*args, _original=original, _name=name, **kwargs):
            calls.append(_name.removesuffix("_figure"))
            return _original(*args, **kwargs)
        monkeypatch.setattr(fig, name, wrapper)
    return calls


def test_figures_are_redrawn_only_when_their_tables_change(paper, tables, tmp_path, monkeypatch):
    folder, first, _ = paper
    calls = drawn(monkeypatch)
    again = write_figures(tables, tmp_path / "same", provenance={"stage": "later"}, style="paper",
                          previous=folder)
    assert calls == []  # nothing drawn: the same tables
    for a, b in zip(first, again, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert figure_provenance(tmp_path / "same" / "weights.svg")["stage"] == "test"  # the drawn one's

    changed = {**tables, "weights": tables["weights"].assign(same_tool=tables["weights"].same_tool * 2)}
    write_figures(changed, tmp_path / "changed", provenance={"stage": "later"}, style="paper",
                  previous=folder)
    assert calls == ["weights"]
    assert figure_provenance(tmp_path / "changed" / "weights.svg")["stage"] == "later"
    assert (tmp_path / "changed" / "accuracy_per_step.pdf").read_bytes() == \
        (folder / "accuracy_per_step.pdf").read_bytes()
    assert (tmp_path / "changed" / "captions.md").read_text() == (folder / "captions.md").read_text()

    calls.clear()
    write_figures(tables, tmp_path / "report", style="report", previous=folder)
    assert sorted(calls) == ["accuracy_per_step", "participant_accuracy", "weights"]  # another style
    calls.clear()
    (tmp_path / "gone").mkdir()
    for path in first:
        (tmp_path / "gone" / path.name).write_bytes(path.read_bytes())
    (tmp_path / "gone" / "weights.pdf").unlink()
    write_figures(tables, tmp_path / "refilled", style="paper", previous=tmp_path / "gone")
    assert calls == ["weights"]  # a format missing: that figure is drawn again
    calls.clear()
    monkeypatch.setattr(fig, "DRAWING_VERSION", fig.DRAWING_VERSION + 1)
    write_figures(tables, tmp_path / "restyled", style="paper", previous=folder)
    assert sorted(calls) == ["accuracy_per_step", "participant_accuracy", "weights"]  # drawn anew


def test_reproduce_twice_draws_once_and_prints_the_all_ones_baseline(tmp_path, capsys, monkeypatch):
    data, out = tmp_path / "data", tmp_path / "out"
    assert main(["simulate", "study", "--out", str(data), "--participants", "4", "--seed", "2"]) == 0
    argv = ["study", "reproduce", "--data", str(data), "--out", str(out), "--trials", "5",
            "--workers", "1", "--figures", "paper", "--truth", str(data / "truth_weights.csv")]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "figures written to " in printed and "accuracy_per_step.pdf" in printed \
        and "captions.md" in printed
    truth = pd.read_csv(data / "truth_weights.csv").set_index("participant")[list(FEATURE_NAMES)]
    # by hand: cos(1, w) = Σw / (√6 ‖w‖)
    ones = np.mean(truth.sum(axis=1) / (np.sqrt(6) * np.sqrt((truth ** 2).sum(axis=1))))
    weights = pd.read_parquet(out / "weights.parquet")
    lines = printed.splitlines()
    head = lines.index(next(line for line in lines if line.startswith("How close the learned")))
    assert "beside the untrained all-ones vector" in lines[head]
    for i, method in enumerate(dict.fromkeys(weights.method)):
        learned = weights[weights.method == method].set_index("participant")[list(FEATURE_NAMES)]
        w, t = learned.to_numpy(), truth.loc[learned.index].to_numpy()
        cos = (w * t).sum(axis=1) / (np.linalg.norm(w, axis=1) * np.linalg.norm(t, axis=1))
        assert lines[head + 1 + i] == (f"  {method}: mean {cos.mean():.3f}, min {cos.min():.3f} over 4 "
                                       f"participants (all-ones: mean {ones:.3f})")
    first = {p.name: figure_provenance(p) for p in (out / "figures").glob("*.svg")}
    calls = drawn(monkeypatch)
    assert main(argv) == 0
    assert calls == []
    assert {p.name: figure_provenance(p) for p in (out / "figures").glob("*.svg")} == first


def test_study_run_outputs_in_paper_style_are_kept_when_unchanged(synthetic_results, tmp_path, monkeypatch):
    """`study run --figures paper`'s study folder (written through write_study_outputs, as
    tests/test_figures.py does): the paper files, and a second write draws nothing."""
    from pipeline.jobs.reproduce import write_tables
    from pipeline.jobs.study_tables import write_study_outputs
    from pipeline.transfer.stage import TransferConfig

    tables = synthetic_results.tables()
    out = tmp_path / "out"
    participants = sorted(set(tables["predictions"].participant))
    answers = pq.read_table(synthetic_results.result.out / "participants.parquet")  # fields carry metadata
    for person in participants:
        write_tables(out / person, {name: frame[frame.participant == person] for name, frame in
                                    tables.items() if "participant" in frame and name != "participants"}
                     | {"participants": answers.filter(pc.field("participant") == person)}, record={})
    sources = [synthetic_results.result.out.parent / "data" / "survey_data.csv"]
    study_dir, _ = write_study_outputs(out, participants, sources, config=TransferConfig(trials=5),
                                       figures="paper")
    names = sorted(p.name for p in (study_dir / "figures").iterdir())
    assert names == sorted([f"{n}.{e}" for n in NAMES for e in ("pdf", "svg", "png")] + ["captions.md"])
    before = {n: (study_dir / "figures" / n).read_bytes() for n in names}
    calls = drawn(monkeypatch)
    write_study_outputs(out, participants, sources, config=TransferConfig(trials=5), figures="paper")
    assert calls == []
    assert {n: (study_dir / "figures" / n).read_bytes() for n in names} == before


def drawn_texts(figure) -> list:
    """The texts a reader sees once `figure` is drawn: visible, not empty, and, for tick labels,
    only those of ticks inside their axis' view (matplotlib keeps the others, undrawn)."""
    from matplotlib.text import Text

    figure.canvas.draw()
    hidden = set()
    for ax in figure.axes:
        for axis in (ax.xaxis, ax.yaxis):
            lo, hi = sorted(axis.get_view_interval())
            span = hi - lo
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not lo - 1e-9 * span <= tick.get_loc() <= hi + 1e-9 * span:
                    hidden |= {id(tick.label1), id(tick.label2)}
    return [t for t in figure.findobj(Text)
            if t.get_visible() and t.get_text().strip() and id(t) not in hidden]


@pytest.fixture(scope="module", params=["synthetic", "published"])
def print_sized(request, study):
    """Every figure of the paper style (the answers' two included), from the synthetic study's
    tables and from the published study's 19 participants (the crowded case)."""
    results = request.getfixturevalue(f"{request.param}_results")
    tables = results.tables()
    return study_figures(tables["predictions"], tables["weights"], tables["summary"], tables["tests"],
                         participants=tables["participants"], questionnaire=study.questionnaire,
                         style="paper")


def test_paper_figures_are_laid_out_at_print_size(print_sized):
    """At most a two-column page wide, no text under 6 pt at that size, and no text overlapping
    another or cut by the figure's edge: what a journal's reader sees, not a shrunk poster."""
    assert {f.name for f in print_sized} == {*NAMES, "factors", "similarity"}
    for item in print_sized:
        assert_print_sized(item)


def test_many_participants_name_every_kth_in_the_weights_figure():
    """45 participants do not fit a 6 pt label each under a 3.2 in panel: every k-th is named."""
    rng = np.random.default_rng(0)
    people = [f"P{i:03d}" for i in range(45)]
    weights = pd.DataFrame([{"participant": p, "method": m, **{f: rng.uniform(0.3, 2) for f in FEATURE_NAMES}}
                            for p in people for m in ("paper", "maxent")])
    item = fig.weights_figure(weights, style="paper")
    assert_print_sized(item)
    labels = [t.get_text() for t in item.figure.axes[-1].get_xticklabels()]
    assert len(labels) == 45 and labels[0] == "P000" and "" in labels
    named = [i for i, label in enumerate(labels) if label]
    assert len(set(np.diff(named))) == 1 and all(labels[i] == people[i] for i in named)


def assert_print_sized(item) -> None:
    figure = item.figure
    width, height = figure.get_size_inches()
    assert width <= fig.PAGE_WIDTH + 1e-9, item.name
    with rc_context(fig.STYLE_RC["paper"]):  # as write_figures draws it
        texts = drawn_texts(figure)
        boxes = [t.get_window_extent() for t in texts]
    sizes = {round(t.get_fontsize(), 2) for t in texts}
    assert min(sizes) >= fig.MIN_TEXT_PT, (item.name, sorted(sizes))
    pixel = 1.0  # at 300 dpi: text may touch, not overlap
    for text, box in zip(texts, boxes, strict=True):
        assert box.x0 >= -pixel and box.y0 >= -pixel and box.x1 <= width * figure.dpi + pixel \
            and box.y1 <= height * figure.dpi + pixel, (item.name, text.get_text())
    for i, a in enumerate(boxes):
        for j in range(i + 1, len(boxes)):
            assert not overlap(a, boxes[j], pixel), (item.name, texts[i].get_text(), texts[j].get_text())
    # nor inside another panel (a figure's own text, e.g. its legend: inside none)
    panels = [(ax, ax.get_window_extent()) for ax in figure.axes]
    for text, box in zip(texts, boxes, strict=True):
        for ax, panel in panels:
            assert ax is text.axes or not overlap(box, panel, pixel), (item.name, text.get_text())


def overlap(a, b, margin: float) -> bool:
    """Whether boxes `a` and `b` share more than `margin` pixels each way."""
    return min(a.x1, b.x1) - max(a.x0, b.x0) > margin and min(a.y1, b.y1) - max(a.y0, b.y0) > margin


def test_paper_pdfs_are_page_wide_at_most_with_no_text_under_6_pt(paper):
    """The PDF as a typesetter places it: its page at most PAGE_WIDTH wide, every text it sets
    (font size from its `Tf` operators) at least 6 pt."""
    folder, _, _ = paper
    for name in NAMES:
        page = PdfReader(folder / f"{name}.pdf").pages[0]
        assert float(page.mediabox.width) <= fig.PAGE_WIDTH * 72 + 0.01, name
        sizes: list[float] = []

        def set_size(text, cm, tm, font, size, sizes=sizes) -> None:
            if text.strip():  # the size as set: Tf's, times the text and current matrices' scale
                sizes.append(size * abs(tm[3] or tm[1]) * abs(cm[3] or cm[1]))

        page.extract_text(visitor_text=set_size)
        assert sizes and min(sizes) >= fig.MIN_TEXT_PT - 0.01, (name, sorted(set(sizes))[:5])
