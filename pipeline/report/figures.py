"""The study's three figures, drawn from its tables alone (matplotlib, Agg canvas).

`study_figures(predictions, weights, summary, tests)` is pure: tables in, one
`StudyFigure` (a matplotlib `Figure`, its file stem and caption) per figure out.
`write_figures(tables, folder)` saves each as PNG and SVG, atomically.

Two styles. `report` (the default): title and caption drawn in the image, PNG at 110 dpi
and SVG. `paper`: no title or caption in the image (the captions go to
`figures/captions.md`), PDF (TrueType text, not paths) + SVG + PNG at 300 dpi, the
Okabe–Ito colourblind-safe palette with one colour per method in every figure (a
participant who did worse than the baseline is drawn dashed in grey, a colour no method
has), and a grid of only the panels that have data.

Arrays, for a method m with P participants and K steps, acc[p, k] from `predictions`:

1. `accuracy_per_step`: mean_k = (1/P) Σ_p acc[p, k] and a band mean_k ± SE_k,
   SE_k = std_p(acc[p, k], ddof=1) / √P (the standard error of that step's mean over
   participants; none when P = 1). Plotted at step k, numbered as in the tables (0 = the
   first action).
   A reference (`oracle`, `hindsight`: fitted on the demonstration it is scored on) is
   a dotted line without a band, a baseline dashed, a transferred method solid.
2. `weights`: one panel per feature; x = participant, y = that participant's learned
   weight, one marker per method in `weights` (hollow for a reference); with `truth`
   (participant and the six features, e.g. `simulate study`'s true weights), a grey cross
   per participant at the true weight (gid `weights/<feature>/truth`).
3. `participant_accuracy`: one panel per row of `tests` (method vs baseline): each
   participant's mean over steps, (1/K) Σ_k acc[p, k], under the baseline (x = 0)
   joined by a line to the same under the method (x = 1); the thick line joins the means.

Every artist that carries data has a `gid` (`mean/<method>`, `band/<method>`,
`weights/<feature>/<method>`, `pairs/<method>/<baseline>` (a LineCollection, one segment
per participant in sorted order), `pair-mean/<method>/<baseline>`) so tests and notebooks
can read the plotted values back.
Which methods appear is decided by the tables; `labels.py` only orders, names and groups them.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import textwrap
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib import rc_context
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from pipeline import __version__
from pipeline.io.atomic import atomic_path
from pipeline.io.processes import process_map
from pipeline.report.labels import method_label, method_role, methods_in_role, ordered_methods
from pipeline.transfer import BASELINES, FEATURE_NAMES

STYLES = ("report", "paper")
FORMATS = ("png", "svg")  # the `report` style's; `paper` adds a PDF (STYLE_FORMATS)
DPI = 110
STYLE_FORMATS = {"report": FORMATS, "paper": ("pdf", "svg", "png")}
STYLE_DPI = {"report": DPI, "paper": 300}
CAPTIONS_FILE = "captions.md"  # the `paper` style's captions, beside the figures

FEATURE_TEXT = {
    "back_physical": "ψ·εp (physical effort, late)",
    "back_mental": "ψ·εm (mental effort, late)",
    "front_physical": "(1−ψ)·εp (physical effort, early)",
    "front_mental": "(1−ψ)·εm (mental effort, early)",
    "same_part": "same part as the previous action",
    "same_tool": "same tool as the previous action",
}
_COLOURS = {"paper": "#1f77b4", "maxent": "#2ca02c", "adaptive": "#9467bd", "oracle": "#222222",
            "hindsight": "#8c564b", "random_actions": "#8c8c8c", "random_weights": "#ff7f0e"}
# Where each method's row of the weights table comes from (the weights figure's caption).
WEIGHTS_SOURCE = {
    "paper": "the paper IRL on the canonical demonstration",
    "maxent": "max-ent IRL on the canonical demonstration",
    "adaptive": "the paper weights updated step by step along the actual task (after its last step)",
    "oracle": "the paper IRL on the actual-task demonstration",
    "hindsight": "the particle that best predicts the whole actual-task demonstration",
}
_LINESTYLES = {"transferred": "-", "reference": ":", "baseline": "--"}
_SPARE = ("#d62728", "#e377c2", "#17becf", "#bcbd22", "#7f7f00")
# Okabe & Ito (2008), "Color Universal Design": told apart with any colour vision.
OKABE_ITO = {"black": "#000000", "orange": "#E69F00", "sky_blue": "#56B4E9",
             "bluish_green": "#009E73", "yellow": "#F0E442", "blue": "#0072B2",
             "vermillion": "#D55E00", "reddish_purple": "#CC79A7"}
_PAPER_COLOURS = {"paper": OKABE_ITO["blue"], "maxent": OKABE_ITO["bluish_green"],
                  "adaptive": OKABE_ITO["reddish_purple"], "oracle": OKABE_ITO["black"],
                  "hindsight": OKABE_ITO["vermillion"], "random_actions": OKABE_ITO["sky_blue"],
                  "random_weights": OKABE_ITO["orange"]}
# A method the tables bring beyond these: the last Okabe–Ito colour, then darker shades.
_PAPER_SPARE = (OKABE_ITO["yellow"], "#8B6D00", "#2B5C8A", "#6B3A5B")
# Not a method (paper style): greys no method has, told apart by their marks (dashed, crosses).
WORSE_COLOUR = {"report": "#dd8452", "paper": "#888888"}
TRUTH_COLOUR = "#555555"


@dataclass(frozen=True)
class StudyFigure:
    name: str  # file stem: figures/<name>.png and .svg
    figure: Figure
    caption: str


def method_colours(methods: list[str], style: str = "report") -> dict[str, str]:
    """One colour per method; in the `paper` style a method's colour depends on nothing else
    (the same in every figure whichever methods are beside it)."""
    if style == "paper":
        others = [m for m in ordered_methods(methods) if m not in _PAPER_COLOURS]
        spare = _PAPER_SPARE * (1 + len(others) // len(_PAPER_SPARE))
        return {m: _PAPER_COLOURS.get(m) or spare[others.index(m)] for m in methods}
    spare_iter = iter(_SPARE * (1 + len(methods) // len(_SPARE)))
    return {m: _COLOURS.get(m) or next(spare_iter) for m in methods}


def accuracy_matrix(predictions: pd.DataFrame, method: str) -> pd.DataFrame:
    """(participants, steps) accuracy of one method; rows in the table's participant order."""
    rows = predictions[predictions.method == method]
    order = list(dict.fromkeys(rows.participant))
    return rows.pivot(index="participant", columns="step", values="accuracy").loc[order]


def step_mean_and_se(predictions: pd.DataFrame, method: str) -> tuple[np.ndarray, np.ndarray,
                                                                        np.ndarray]:
    """steps (K,), mean over participants (K,), SE over participants (K,; NaN when P = 1)."""
    acc = accuracy_matrix(predictions, method)
    n = acc.count(axis=0).to_numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        se = acc.std(axis=0, ddof=1).to_numpy() / np.sqrt(n)
    return acc.columns.to_numpy(), acc.mean(axis=0).to_numpy(), se


def _new_figure(width: float, height: float, caption: str, *, left: float, right: float,
                top: float, bottom: float, wspace: float = 0.2, hspace: float = 0.2,
                style: str = "report") -> Figure:
    """A figure on an Agg canvas with fixed margins (inches) and `caption` in a strip below
    (`report`; `paper`: no caption strip, and `top` less the title's room).

    Fixed margins rather than constrained layout: the text is ours and known, and the
    layout solver would cost about half of the drawing time.
    """
    if style == "paper":
        height -= 0.16 * (textwrap.fill(caption, int(width * 15.5)).count("\n") + 1) + 0.2
        figure = Figure(figsize=(width, height), dpi=STYLE_DPI[style])
        FigureCanvasAgg(figure)
        top = max(0.15, top - 0.3)
        figure.subplots_adjust(left=left / width, right=1 - right / width, top=1 - top / height,
                               bottom=bottom / height, wspace=wspace, hspace=hspace)
        return figure
    text = textwrap.fill(caption, int(width * 15.5))
    strip = 0.16 * (text.count("\n") + 1) + 0.2  # inches for the 8.5 pt caption lines
    figure = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(figure)
    figure.subplots_adjust(left=left / width, right=1 - right / width, top=1 - top / height,
                           bottom=(strip + bottom) / height, wspace=wspace, hspace=hspace)
    figure.text(0.08 / width, (strip - 0.08) / height, text, fontsize=8.5, va="top", ha="left")
    return figure


def _references_clause(methods: list[str]) -> str:
    """What the references among `methods` are, for a caption (empty without any)."""
    references = methods_in_role(methods, "reference")
    if not references:
        return ""
    names = " and ".join(method_label(m) for m in references)
    one = len(references) == 1
    return (f"{names}, fitted on the very actual-task demonstration {'it is' if one else 'they are'} "
            f"scored on: {'a reference' if one else 'references'} to read the transfer against, "
            f"not {'a prediction' if one else 'predictions'}")


def accuracy_per_step_figure(predictions: pd.DataFrame, summary: pd.DataFrame, *,
                             style: str = "report") -> StudyFigure:
    methods = ordered_methods(predictions.method)
    colours = method_colours(methods, style)
    twice = summary.method[summary.method.duplicated()].tolist()
    if twice:
        raise ValueError(f"summary: one row per method expected; {', '.join(twice)} repeated")
    means = summary.set_index("method")["mean_accuracy"]
    n_participants = predictions.participant.nunique()
    band = (f"Bands: ±1 standard error over participants at each step (sample SD of the "
            f"{n_participants} participants' accuracies at that step / √{n_participants}). "
            if n_participants > 1 else "One participant: no standard error. ")
    references = methods_in_role(methods, "reference")
    caption = (f"Mean accuracy over participants at each step of the actual task, per method. "
               f"{band}This is not the \"SE\" the paper printed in its table (SD of the per-step "
               "means / √steps, the summary's se_timesteps). Accuracy at a step is 1/|ties| when "
               "the true action is among the tied best actions, else 0. Solid: transferred from "
               "the canonical task; dashed: baselines"
               + (f"; dotted, without a band: {_references_clause(methods)}." if references else "."))
    # The legend goes below the axes, two methods a row: inside, it would hide data.
    legend_rows = -(-len(methods) // 2)
    legend_height = 0.19 * (legend_rows + 1) + 0.15
    figure = _new_figure(8.5, 5.6 + legend_height, caption, left=0.7, right=0.2, top=0.4,
                         bottom=0.55 + legend_height, style=style)
    ax = figure.add_subplot()
    for method in methods:
        x, mean, se = step_mean_and_se(predictions, method)  # steps as the tables number them
        role = method_role(method)
        label = method_label(method) + (f": mean {means[method]:.3f}" if method in means else "")
        ax.plot(x, mean, marker="o", markersize=2.5 if role == "reference" else 3.5,
                color=colours[method], linestyle=_LINESTYLES[role],
                linewidth=1.8 if role == "reference" else 1.5, label=label, gid=f"mean/{method}",
                zorder=3 if role == "reference" else 2)
        if role != "reference" and np.isfinite(se).any():
            ax.fill_between(x, mean - se, mean + se, color=colours[method], alpha=0.18,
                            linewidth=0, gid=f"band/{method}")
    ax.set_xlabel("step of the actual task (0 = the first action, as in the tables)")
    ax.set_ylabel("next-action accuracy")
    ax.set_ylim(0, 1.05)
    ax.set_xticks(np.unique(predictions.step))
    ax.grid(alpha=0.3)
    legend_top = figure.subplotpars.bottom - 0.5 / figure.get_figheight()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, legend_top), bbox_transform=figure.transFigure,
              ncols=2, fontsize=8.5, title="method: mean over steps and participants",
              title_fontsize=8.5, frameon=False)
    if style == "report":
        ax.set_title(f"Next-action prediction on the actual task ({n_participants} participants)")
    return StudyFigure("accuracy_per_step", figure, caption)


def weights_figure(weights: pd.DataFrame, *, truth: pd.DataFrame | None = None,
                   style: str = "report") -> StudyFigure:
    methods = ordered_methods(weights.method)
    colours = method_colours(methods, style)
    if truth is not None:
        truth = truth[truth.participant.isin(set(weights.participant))]
    participants = sorted(set(weights.participant))
    index = {p: i for i, p in enumerate(participants)}
    sources = "; ".join(f"{m}, {WEIGHTS_SOURCE[m]}" for m in methods if m in WEIGHTS_SOURCE)
    references = methods_in_role(methods, "reference")
    caption = ("Each participant's learned preference weight per feature (ψ = steps done / total "
               "steps, εp and εm the participant's own physical and mental effort ratings of the "
               "action), one marker per method, a grey line joining a participant's methods"
               + (", hollow for a reference (fitted on the actual-task demonstration)" if references
                  else "") + (f". Weights from: {sources}" if sources else "")
               + ". The IRL fits start from w = 1 (dotted line); weights matter only up to scale "
               "for a greedy policy."
               + (" Grey crosses: the true weights (--truth), as given." if truth is not None else ""))
    width = min(14.0, max(8.0, 0.28 * len(participants) * 2 + 1.5))
    legend_columns = max(1, min(len(methods) + (truth is not None), int((width - 0.3) // 3.3)))
    legend_rows = -(-(len(methods) + (truth is not None)) // legend_columns)
    height = 8.3 + 0.22 * legend_rows
    figure = _new_figure(width, height, caption, left=0.75, right=0.2, top=0.85 + 0.22 * legend_rows,
                         bottom=0.5, wspace=0.04, hspace=0.42, style=style)
    axes = figure.subplots(3, 2, sharex=True, sharey=True).ravel()
    offsets = np.linspace(-0.18, 0.18, len(methods)) if len(methods) > 1 else np.zeros(1)
    shift = dict(zip(methods, offsets, strict=True))
    for ax, feature in zip(axes, FEATURE_NAMES, strict=True):
        wide = weights.pivot(index="participant", columns="method", values=feature)
        wide = wide.reindex(index=participants, columns=methods)
        joins = [np.column_stack([index[p] + np.array([shift[m] for m in row.dropna().index]),
                                  row.dropna().to_numpy()]) for p, row in wide.iterrows()]
        ax.add_collection(LineCollection([j for j in joins if len(j) > 1], colors="#bbbbbb",
                                         linewidths=0.8, zorder=1), autolim=False)
        for offset, method in zip(offsets, methods, strict=True):
            rows = weights[weights.method == method]
            x = rows.participant.map(index).to_numpy() + offset
            hollow = method_role(method) == "reference"
            marker = ({"s": 18, "facecolors": "white", "edgecolors": colours[method],
                       "linewidths": 1.1} if hollow else {"s": 16, "color": colours[method]})
            ax.scatter(x, rows[feature].to_numpy(), zorder=2, label=method_label(method),
                       gid=f"weights/{feature}/{method}", **marker)
        if truth is not None:
            ax.scatter(truth.participant.map(index).to_numpy(), truth[feature].to_numpy(), marker="x",
                       s=22, linewidths=1.2, color=TRUTH_COLOUR, zorder=3, label="true weight (--truth)",
                       gid=f"weights/{feature}/truth")
        ax.axhline(1.0, color="#555555", linewidth=0.7, linestyle=":")
        ax.set_title(f"{feature}\n{FEATURE_TEXT.get(feature, '')}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    for ax in axes[-2:]:
        ax.set_xticks(range(len(participants)), participants, rotation=90, fontsize=7)
    for ax in axes[::2]:
        ax.set_ylabel("learned weight")
    handles, labels = axes[0].get_legend_handles_labels()
    height = figure.get_figheight()
    legend_at = 0.36 if style == "report" else 0.06  # below the title; `paper` has none
    figure.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.05 / width, 1 - legend_at / height),
                  ncols=legend_columns, fontsize=8.5, frameon=False)
    if style == "report":
        learned = ("Weights learned from the canonical demonstration" if not references else
                   "Learned weights per participant")
        figure.suptitle(f"{learned} ({len(participants)} participants)", x=0.02, ha="left")
    return StudyFigure("weights", figure, caption)


def comparisons(predictions: pd.DataFrame, tests: pd.DataFrame | None) -> list[tuple[str, str]]:
    """(method, baseline) pairs: the t-tests' rows, else every method against every baseline."""
    present = set(predictions.method)
    if tests is not None and len(tests):
        pairs = [(m, b) for m, b in zip(tests.method, tests.baseline, strict=True)
                 if m in present and b in present]
    else:
        pairs = [(m, b) for m in ordered_methods(predictions.method) if m not in BASELINES
                 for b in BASELINES if b in present]
    method_rank = {m: i for i, m in enumerate(ordered_methods(m for m, _ in pairs))}
    compared = ordered_methods(b for _, b in pairs)  # baselines first, then `paper` and the like
    base_rank = {b: i for i, b in enumerate(sorted(compared, key=lambda b: b not in BASELINES))}
    return sorted(dict.fromkeys(pairs), key=lambda mb: (method_rank[mb[0]], base_rank[mb[1]]))


def participant_means(predictions: pd.DataFrame, method: str) -> pd.Series:
    """Each participant's mean accuracy over the steps of the actual task."""
    return accuracy_matrix(predictions, method).mean(axis=1)


def participant_accuracy_figure(predictions: pd.DataFrame, tests: pd.DataFrame | None, *,
                                style: str = "report") -> StudyFigure:
    pairs = comparisons(predictions, tests)
    rows = list(dict.fromkeys(m for m, _ in pairs))
    columns = list(dict.fromkeys(b for _, b in pairs))
    colours = method_colours(ordered_methods(predictions.method), style)
    test_rows = ({(r.method, r.baseline): r for r in tests.itertuples()}
                 if tests is not None else {})
    worse = ("orange, labelled" if style == "report" else
             "dashed grey, labelled")
    caption = ("Each thin line is one participant: mean next-action accuracy over the actual "
               f"task's steps under the baseline (left) and under the method (right); {worse}: "
               "the method did worse than the baseline for that participant. The thick "
               f"{'black ' if style == 'report' else ''}line joins the means. These pairs are "
               "what the paired t-tests (tests table) compare."
               + (f" Not transfer: {clause}." if (clause := _references_clause(rows)) else ""))
    if style == "paper":
        return _participant_accuracy_panels(predictions, pairs, test_rows, colours, caption)
    titles = {(m, b): textwrap.fill(f"{method_label(m)} vs {method_label(b)}", 46) for m, b in pairs}
    title_lines = max((t.count("\n") + 2 for t in titles.values()), default=2)
    row_height = 3.2 + 0.16 * title_lines
    figure = _new_figure(max(6.0, 4.0 * len(columns) + 0.6), row_height * max(1, len(rows)) + 1.2,
                         caption, left=0.8, right=0.25, top=0.55 + 0.16 * title_lines, bottom=0.55,
                         wspace=0.06, hspace=(0.75 + 0.16 * title_lines) / (row_height - 0.75))
    grid = figure.subplots(max(1, len(rows)), max(1, len(columns)), sharey=True, squeeze=False)
    n_participants = predictions.participant.nunique()
    for i, method in enumerate(rows):
        for j, baseline in enumerate(columns):
            ax = grid[i][j]
            if (method, baseline) not in pairs:
                ax.set_axis_off()
                continue
            _draw_pairs(ax, predictions, method, baseline, colours[method],
                        reference=method_role(method) == "reference")
            ax.set_title(f"{titles[method, baseline]}\n{_test_text(test_rows.get((method, baseline)))}",
                         fontsize=9)
            if j == 0:
                ax.set_ylabel("participant's mean accuracy")
    what = ("baseline → transferred method" if not methods_in_role(rows, "reference") else
            "left → right, as the paired t-tests compare them")
    figure.suptitle(f"Per-participant mean accuracy: {what} ({n_participants} participants)",
                    x=0.02, ha="left")
    return StudyFigure("participant_accuracy", figure, caption)


def _participant_accuracy_panels(predictions: pd.DataFrame, pairs: list[tuple[str, str]],
                                 test_rows: Mapping[tuple[str, str], Any], colours: Mapping[str, str],
                                 caption: str) -> StudyFigure:
    """The `paper` layout: one panel per compared pair and no empty one, lettered (a), (b), …
    in reading order; what each letter compares, and its t-test, go to the caption."""
    n = max(1, len(pairs))
    columns = min(n, 3)
    rows = -(-n // columns)
    letters = [f"({chr(ord('a') + i)})" for i in range(len(pairs))]
    caption += " " + "; ".join(
        f"{letter} {method_label(m)} vs {method_label(b)}: {_test_text(test_rows.get((m, b)))}"
        for letter, (m, b) in zip(letters, pairs, strict=True)) + ("." if pairs else "")
    row_height = 3.2
    figure = _new_figure(4.0 * columns + 0.6, row_height * rows + 1.2 + 0.36, caption, left=0.8,
                         right=0.25, top=0.65, bottom=0.55, wspace=0.06,
                         hspace=0.75 / (row_height - 0.75), style="paper")
    first = None
    for i, ((method, baseline), letter) in enumerate(zip(pairs, letters, strict=True)):
        ax = figure.add_subplot(rows, columns, i + 1, sharey=first)
        first = first or ax
        _draw_pairs(ax, predictions, method, baseline, colours[method],
                    reference=method_role(method) == "reference", style="paper")
        ax.set_title(letter, fontsize=9, loc="left")
        if i % columns == 0:
            ax.set_ylabel("participant's mean accuracy")
        else:
            ax.tick_params(labelleft=False)
    return StudyFigure("participant_accuracy", figure, caption)


def _test_text(row: Any) -> str:
    if row is None or not np.isfinite(row.t):
        return "paired t-test: undefined (fewer than 2 participants)"
    p = "p < 0.001" if row.p < 0.001 else f"p = {row.p:.3f}"
    return f"paired t({row.df}) = {row.t:.2f}, {p}"


def _draw_pairs(ax: Any, predictions: pd.DataFrame, method: str, baseline: str,
                colour: str, *, reference: bool = False, style: str = "report") -> None:
    ours, theirs = participant_means(predictions, method), participant_means(predictions, baseline)
    both = sorted(ours.index.intersection(theirs.index))
    a, b = theirs[both].to_numpy(), ours[both].to_numpy()
    worse = b < a
    colours = np.where(worse, WORSE_COLOUR[style], colour)
    line = ":" if reference else "-"
    # `paper`: worse is also dashed, so it reads without colour
    styles = [("--" if w else line) for w in worse] if style == "paper" else line
    ax.add_collection(LineCollection([[(0, y0), (1, y1)] for y0, y1 in zip(a, b, strict=True)],
                                     colors=colours, linewidths=1.0, alpha=0.7,
                                     linestyles=styles, gid=f"pairs/{method}/{baseline}"))
    ax.scatter(np.r_[np.zeros(len(a)), np.ones(len(b))], np.r_[a, b], s=9,
               color=np.r_[colours, colours], zorder=2)
    for y, names in _label_groups([(float(y), str(p)) for p, y, w in zip(both, b, worse, strict=True)
                                   if w], tolerance=0.012):
        ax.annotate(", ".join(names), (1, y), xytext=(4, 0), textcoords="offset points",
                    fontsize=7, va="center", color="#a0522d" if style == "report" else "#444444")
    # `paper`: the means in the method's colour too (black is a method's there: `oracle`)
    ax.plot([0, 1], [float(a.mean()), float(b.mean())], linewidth=2.5, marker="s",
            color="black" if style == "report" else colour,
            markersize=5, gid=f"pair-mean/{method}/{baseline}")
    ax.set_xticks([0, 1], [textwrap.fill(method_label(m), 24) for m in (baseline, method)], fontsize=8)
    ax.set_xlim(-0.25, 1.35)
    ax.grid(alpha=0.3, axis="y")


def _label_groups(points: list[tuple[float, str]], *,
                  tolerance: float) -> list[tuple[float, list[str]]]:
    """Names whose y values lie within `tolerance` of their group's lowest share one label."""
    groups: list[tuple[float, list[str]]] = []
    for y, name in sorted(points):
        if groups and y - groups[-1][0] <= tolerance:
            groups[-1][1].append(name)
        else:
            groups.append((y, [name]))
    return groups


# What each figure is drawn from; the costliest first, so that parallel workers finish together.
FIGURE_BUILDERS: dict[str, Callable[..., StudyFigure]] = {
    "weights": lambda t, style="report": weights_figure(t["weights"], truth=t.get("truth"), style=style),
    "participant_accuracy": lambda t, style="report": participant_accuracy_figure(
        t["predictions"], t.get("tests"), style=style),
    "accuracy_per_step": lambda t, style="report": accuracy_per_step_figure(
        t["predictions"], t["summary"], style=style),
}
FIGURE_ORDER = ("accuracy_per_step", "weights", "participant_accuracy")
# The tables each figure is drawn from: its fingerprint (a changed one is redrawn).
FIGURE_TABLES = {"weights": ("weights", "truth"), "participant_accuracy": ("predictions", "tests"),
                 "accuracy_per_step": ("predictions", "summary")}
FIGURE_KEY = "figure"  # the provenance record's entry with the fingerprint


def study_figures(predictions: pd.DataFrame, weights: pd.DataFrame, summary: pd.DataFrame,
                  tests: pd.DataFrame | None = None, *, truth: pd.DataFrame | None = None,
                  style: str = "report") -> list[StudyFigure]:
    """The three figures from the study tables; nothing is read or written."""
    _check_style(style)
    tables = {"predictions": predictions, "weights": weights, "summary": summary, "tests": tests,
              "truth": truth}
    return [FIGURE_BUILDERS[name](tables, style=style) for name in FIGURE_ORDER]


def _check_style(style: str) -> None:
    if style not in STYLES:
        raise ValueError(f"unknown figure style {style!r}; expected one of {', '.join(STYLES)}")


def table_digest(frame: pd.DataFrame | None) -> str | None:
    """SHA-256 of a table's values, columns and types (not of a file: the Parquet files carry
    the time they were written)."""
    import pyarrow as pa

    if frame is None:
        return None
    table = pa.Table.from_pandas(frame, preserve_index=False)  # list columns too (predictions)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return hashlib.sha256(sink.getvalue()).hexdigest()


def figure_fingerprint(name: str, tables: Mapping[str, pd.DataFrame | None], style: str) -> dict[str, Any]:
    """What a figure depends on: its tables' digests, the style and the drawing code's version."""
    return {"name": name, "style": style, "version": __version__,
            "tables": {t: table_digest(tables.get(t)) for t in FIGURE_TABLES[name]}}


def _save_figure(job: tuple[str, Mapping[str, pd.DataFrame], Path, dict[str, Any], str]
                 ) -> tuple[list[Path], str]:
    """Draw one figure and write it in every format (in a worker process, or not); the paths
    and the caption."""
    name, tables, folder, base, style = job
    item = FIGURE_BUILDERS[name](tables, style=style)
    record = json.dumps(base | {FIGURE_KEY: figure_fingerprint(name, tables, style)}, sort_keys=True,
                        default=str)
    written = []
    dpi = STYLE_DPI[style]
    # Text as text: TrueType (42) in PDFs, not Type 3 glyph procedures.
    with rc_context({"svg.hashsalt": "assembly-pipeline", "svg.fonttype": "none", "pdf.fonttype": 42}):
        for fmt in STYLE_FORMATS[style]:
            target = folder / f"{item.name}.{fmt}"
            metadata: dict[str, str | None]
            if fmt == "pdf":  # PDF's own keys; no date, so the same tables give the same file
                metadata = {"Title": item.name, "Subject": item.caption, "Keywords": record,
                            "CreationDate": None}
            else:
                metadata = {"Title": item.name, "Description": item.caption}
            if fmt == "svg":
                metadata |= {"Date": None, "Source": record}
            elif fmt == "png":
                metadata["pipeline.provenance"] = record
            with atomic_path(target, suffix=f".{fmt}") as tmp:
                if fmt == "png" and style == "paper":
                    _save_opaque_png(item.figure, tmp, metadata)
                else:
                    item.figure.savefig(tmp, format=fmt, dpi=dpi, metadata=metadata)
            written.append(target)
    return written, item.caption


def _save_opaque_png(figure: Figure, target: Path, metadata: Mapping[str, str | None]) -> None:
    """The figure as an RGB PNG at its own dpi, zlib level 1: at 300 dpi, encoding the RGBA
    that savefig writes is most of the drawing time; the background is opaque white anyway,
    and level 1 instead of 6 costs ~10 % in size for half the time (bench/bench_figures.py)."""
    import matplotlib
    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    canvas = figure.canvas
    canvas.draw()
    info = PngInfo()
    for key, value in {"Software": f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/",
                       **metadata}.items():
        if value is not None:
            info.add_text(key, value)
    image = Image.frombuffer("RGBA", canvas.get_width_height(), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    image.convert("RGB").save(target, format="png", compress_level=1, pnginfo=info,
                              dpi=(figure.dpi, figure.dpi))


def _unchanged(previous: Path | None, name: str, fingerprint: dict[str, Any], style: str) -> bool:
    """Whether `previous` holds this figure, in every format, drawn from the same tables."""
    from pipeline.io.outputs import figure_provenance

    if previous is None:
        return False
    files = [previous / f"{name}.{fmt}" for fmt in STYLE_FORMATS[style]]
    if not all(f.is_file() and not f.is_symlink() for f in files):
        return False
    svg = previous / f"{name}.svg"
    if figure_provenance(svg).get(FIGURE_KEY) != fingerprint:
        return False
    return style != "paper" or _previous_caption(previous, name) is not None


def _previous_caption(previous: Path, name: str) -> str | None:
    """A figure's caption as the earlier captions.md has it (None: not there)."""
    path = previous / CAPTIONS_FILE
    if not path.is_file():
        return None
    sections = path.read_text(encoding="utf-8").split("\n## ")
    for section in sections[1:]:
        head, _, body = section.partition("\n\n")
        if head.strip() == f"`{name}`":
            return body.rstrip("\n")
    return None


def write_figures(tables: Mapping[str, pd.DataFrame | None], folder: str | Path, *,
                  provenance: Mapping[str, Any] | None = None, workers: int = 1,
                  style: str = "report", previous: str | Path | None = None) -> list[Path]:
    """Save the study figures as `folder/<name>.png` and `.svg` (`paper` style: `.pdf`, `.svg`,
    `.png` and `folder/captions.md`), one figure per worker process at a time; returns the paths
    written, in FIGURE_ORDER (captions.md last).

    `tables` needs `predictions`, `weights` and `summary` (`tests` and `truth`, the true weights,
    are used when present). Each file is renamed into place whole; `provenance`, with the
    figure's fingerprint (its tables' digests, the style, the version) added, goes into the
    PNG's text chunks (`pipeline.provenance`), the SVG's `dc:source` and the PDF's Keywords.
    A figure whose fingerprint is the one its file in `previous` (the figures folder being
    replaced) carries is copied from there, not drawn. SVG ids are salted with a fixed
    string and no date is written, so the same tables give the same files.
    """
    _check_style(style)
    folder = Path(folder)
    previous = Path(previous) if previous is not None else None
    base = dict(provenance) if provenance else {}
    needed = {"predictions", "weights", "summary", "tests", "truth"}
    shared = {name: table for name, table in tables.items() if name in needed}
    kept = {name for name in FIGURE_BUILDERS
            if _unchanged(previous, name, figure_fingerprint(name, shared, style), style)}
    jobs = [(name, shared, folder, base, style) for name in FIGURE_BUILDERS if name not in kept]
    drawn = process_map(_save_figure, jobs, workers=workers)
    written = {job[0]: paths for job, (paths, _) in zip(jobs, drawn, strict=True)}
    captions = {job[0]: caption for job, (_, caption) in zip(jobs, drawn, strict=True)}
    for name in kept:
        assert previous is not None
        paths = []
        for fmt in STYLE_FORMATS[style]:
            target = folder / f"{name}.{fmt}"
            with atomic_path(target, suffix=f".{fmt}") as tmp:
                shutil.copyfile(previous / target.name, tmp)
            paths.append(target)
        written[name] = paths
        if style == "paper":
            captions[name] = _previous_caption(previous, name) or ""
    out = [path for name in FIGURE_ORDER for path in written[name]]
    if style == "paper":
        target = folder / CAPTIONS_FILE
        text = "# Figure captions\n" + "".join(f"\n## `{name}`\n\n{captions[name]}\n"
                                               for name in FIGURE_ORDER)
        with atomic_path(target, suffix=".md") as tmp:
            Path(tmp).write_text(text, encoding="utf-8")
        out.append(target)
    return out
