"""What every study figure shares: the styles and their formats, one colour per method, the
figure with fixed margins and its caption strip, and the per-participant means they plot.

Two styles. `report` (the default): title and caption drawn in the image, PNG at 110 dpi
and SVG. `paper`: no title or caption in the image (the captions go to
`figures/captions.md`), PDF (TrueType text, not paths) + SVG + PNG at 300 dpi, the
Okabe–Ito colourblind-safe palette with one colour per method in every figure, text in
STIX (STYLE_RC), the Times-compatible face of the papers the figures go into, and each
figure laid out at its printed size: at most PAGE_WIDTH wide, no text under MIN_TEXT_PT.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from pipeline.report.labels import method_label, methods_in_role, ordered_methods

STYLES = ("report", "paper")
FORMATS = ("png", "svg")  # the `report` style's; `paper` adds a PDF (STYLE_FORMATS)
DPI = 110
STYLE_FORMATS = {"report": FORMATS, "paper": ("pdf", "svg", "png")}
STYLE_DPI = {"report": DPI, "paper": 300}
CAPTIONS_FILE = "captions.md"  # the `paper` style's captions, beside the figures
# matplotlib settings each style is built and saved under (tick labels are made at drawing
# time, so saving needs them too). `paper`: STIX, shipped with matplotlib, has every glyph the
# figures use (ψ, ε, ρ, −) and, with its small layout tables, costs a PDF less time than
# DejaVu Sans (shaping the text and subsetting the embedded font; docs/published-study.md).
# Text sizes: the paper style's are the print sizes (its figures are laid out at PAGE_WIDTH).
STYLE_RC: dict[str, dict[str, object]] = {
    "report": {},
    "paper": {"font.family": "serif", "font.serif": ["STIXGeneral"], "mathtext.fontset": "stix",
              "font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "xtick.labelsize": 7,
              "ytick.labelsize": 7, "legend.fontsize": 7, "legend.title_fontsize": 7},
}
# The `paper` style's figures are drawn at the size they are printed: a two-column page's text
# width (ACM 7.0 in; IEEE 7.16 in) at most, so that no text is shrunk below MIN_TEXT_PT.
PAGE_WIDTH = 7.0
MIN_TEXT_PT = 6.0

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
LINESTYLES = {"transferred": "-", "reference": ":", "baseline": "--"}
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


def new_figure(width: float, height: float, caption: str, *, left: float, right: float,
                top: float, bottom: float, wspace: float = 0.2, hspace: float = 0.2,
                style: str = "report") -> Figure:
    """A figure on an Agg canvas with fixed margins (inches) and `caption` in a strip below
    (`report`; `paper`: exactly `width` × `height`, its printed size, without the caption,
    and at most PAGE_WIDTH wide).

    Fixed margins rather than constrained layout: the text is ours and known, and the
    layout solver would cost about half of the drawing time.
    """
    if style == "paper":
        if width > PAGE_WIDTH + 1e-9:
            raise ValueError(f"a paper figure {width:.2f} in wide: at most {PAGE_WIDTH} in")
        figure = Figure(figsize=(width, height), dpi=STYLE_DPI[style])
        FigureCanvasAgg(figure)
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


def references_clause(methods: list[str]) -> str:
    """What the references among `methods` are, for a caption (empty without any)."""
    references = methods_in_role(methods, "reference")
    if not references:
        return ""
    names = " and ".join(method_label(m) for m in references)
    one = len(references) == 1
    return (f"{names}, fitted on the very actual-task demonstration {'it is' if one else 'they are'} "
            f"scored on: {'a reference' if one else 'references'} to read the transfer against, "
            f"not {'a prediction' if one else 'predictions'}")


def participant_means(predictions: pd.DataFrame, method: str) -> pd.Series:
    """Each participant's mean accuracy over the steps of the actual task."""
    return accuracy_matrix(predictions, method).mean(axis=1)


def test_text(row: Any) -> str:
    if row is None or not np.isfinite(row.t):
        return "paired t-test: undefined (fewer than 2 participants)"
    p = "p < 0.001" if row.p < 0.001 else f"p = {row.p:.3f}"
    return f"paired t({row.df}) = {row.t:.2f}, {p}"
