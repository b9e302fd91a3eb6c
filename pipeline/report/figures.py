"""The study's three figures, drawn from its tables alone (matplotlib, Agg canvas).

`study_figures(predictions, weights, summary, tests)` is pure: tables in, one
`StudyFigure` (a matplotlib `Figure`, its file stem and caption) per figure out.
`write_figures(tables, folder)` saves each as PNG and SVG, atomically.

Arrays, for a method m with P participants and K steps, acc[p, k] from `predictions`:

1. `accuracy_per_step`: mean_k = (1/P) Σ_p acc[p, k] and a band mean_k ± SE_k,
   SE_k = std_p(acc[p, k], ddof=1) / √P (the standard error of that step's mean over
   participants; none when P = 1). Plotted at step k + 1 (1 = the first action).
   A reference (`oracle`, `hindsight`: fitted on the demonstration it is scored on) is
   a dotted line without a band, a baseline dashed, a transferred method solid.
2. `weights`: one panel per feature; x = participant, y = that participant's learned
   weight, one marker per method in `weights` (hollow for a reference).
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

import json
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

from pipeline.io.atomic import atomic_path
from pipeline.io.processes import process_map
from pipeline.report.labels import method_label, method_role, methods_in_role, ordered_methods
from pipeline.transfer import BASELINES, FEATURE_NAMES

FORMATS = ("png", "svg")
DPI = 110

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


@dataclass(frozen=True)
class StudyFigure:
    name: str  # file stem: figures/<name>.png and .svg
    figure: Figure
    caption: str


def method_colours(methods: list[str]) -> dict[str, str]:
    spare = iter(_SPARE * (1 + len(methods) // len(_SPARE)))
    return {m: _COLOURS.get(m) or next(spare) for m in methods}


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
                top: float, bottom: float, wspace: float = 0.2, hspace: float = 0.2) -> Figure:
    """A figure on an Agg canvas with fixed margins (inches) and `caption` in a strip below.

    Fixed margins rather than constrained layout: the text is ours and known, and the
    layout solver would cost about half of the drawing time.
    """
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


def accuracy_per_step_figure(predictions: pd.DataFrame, summary: pd.DataFrame) -> StudyFigure:
    methods = ordered_methods(predictions.method)
    colours = method_colours(methods)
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
                         bottom=0.55 + legend_height)
    ax = figure.add_subplot()
    for method in methods:
        steps, mean, se = step_mean_and_se(predictions, method)
        x = steps + 1
        role = method_role(method)
        label = method_label(method) + (f": mean {means[method]:.3f}" if method in means else "")
        ax.plot(x, mean, marker="o", markersize=2.5 if role == "reference" else 3.5,
                color=colours[method], linestyle=_LINESTYLES[role],
                linewidth=1.8 if role == "reference" else 1.5, label=label, gid=f"mean/{method}",
                zorder=3 if role == "reference" else 2)
        if role != "reference" and np.isfinite(se).any():
            ax.fill_between(x, mean - se, mean + se, color=colours[method], alpha=0.18,
                            linewidth=0, gid=f"band/{method}")
    ax.set_xlabel("step of the actual task (1 = the first action)")
    ax.set_ylabel("next-action accuracy")
    ax.set_ylim(0, 1.05)
    ax.set_xticks(np.unique(predictions.step) + 1)
    ax.grid(alpha=0.3)
    legend_top = figure.subplotpars.bottom - 0.5 / figure.get_figheight()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, legend_top), bbox_transform=figure.transFigure,
              ncols=2, fontsize=8.5, title="method: mean over steps and participants",
              title_fontsize=8.5, frameon=False)
    ax.set_title(f"Next-action prediction on the actual task ({n_participants} participants)")
    return StudyFigure("accuracy_per_step", figure, caption)


def weights_figure(weights: pd.DataFrame) -> StudyFigure:
    methods = ordered_methods(weights.method)
    colours = method_colours(methods)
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
               "for a greedy policy.")
    width = min(14.0, max(8.0, 0.28 * len(participants) * 2 + 1.5))
    legend_columns = max(1, min(len(methods), int((width - 0.3) // 3.3)))
    legend_rows = -(-len(methods) // legend_columns)
    height = 8.3 + 0.22 * legend_rows
    figure = _new_figure(width, height, caption, left=0.75, right=0.2, top=0.85 + 0.22 * legend_rows,
                         bottom=0.5, wspace=0.04, hspace=0.42)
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
            style = ({"s": 18, "facecolors": "white", "edgecolors": colours[method], "linewidths": 1.1}
                     if hollow else {"s": 16, "color": colours[method]})
            ax.scatter(x, rows[feature].to_numpy(), zorder=2, label=method_label(method),
                       gid=f"weights/{feature}/{method}", **style)
        ax.axhline(1.0, color="#555555", linewidth=0.7, linestyle=":")
        ax.set_title(f"{feature}\n{FEATURE_TEXT.get(feature, '')}", fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    for ax in axes[-2:]:
        ax.set_xticks(range(len(participants)), participants, rotation=90, fontsize=7)
    for ax in axes[::2]:
        ax.set_ylabel("learned weight")
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.05 / width, 1 - 0.36 / height),
                  ncols=legend_columns, fontsize=8.5, frameon=False)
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


def participant_accuracy_figure(predictions: pd.DataFrame,
                                tests: pd.DataFrame | None) -> StudyFigure:
    pairs = comparisons(predictions, tests)
    rows = list(dict.fromkeys(m for m, _ in pairs))
    columns = list(dict.fromkeys(b for _, b in pairs))
    colours = method_colours(ordered_methods(predictions.method))
    caption = ("Each thin line is one participant: mean next-action accuracy over the actual "
               "task's steps under the baseline (left) and under the method (right); orange, "
               "labelled: the method did worse than the baseline for that participant. The thick "
               "black line joins the means. These pairs are what the paired t-tests (tests "
               "table) compare."
               + (f" Not transfer: {clause}." if (clause := _references_clause(rows)) else ""))
    titles = {(m, b): textwrap.fill(f"{method_label(m)} vs {method_label(b)}", 46) for m, b in pairs}
    title_lines = max((t.count("\n") + 2 for t in titles.values()), default=2)
    row_height = 3.2 + 0.16 * title_lines
    figure = _new_figure(max(6.0, 4.0 * len(columns) + 0.6), row_height * max(1, len(rows)) + 1.2,
                         caption, left=0.8, right=0.25, top=0.55 + 0.16 * title_lines, bottom=0.55,
                         wspace=0.06, hspace=(0.75 + 0.16 * title_lines) / (row_height - 0.75))
    grid = figure.subplots(max(1, len(rows)), max(1, len(columns)), sharey=True, squeeze=False)
    test_rows = ({(r.method, r.baseline): r for r in tests.itertuples()}
                 if tests is not None else {})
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


def _test_text(row: Any) -> str:
    if row is None or not np.isfinite(row.t):
        return "paired t-test: undefined (fewer than 2 participants)"
    p = "p < 0.001" if row.p < 0.001 else f"p = {row.p:.3f}"
    return f"paired t({row.df}) = {row.t:.2f}, {p}"


def _draw_pairs(ax: Any, predictions: pd.DataFrame, method: str, baseline: str,
                colour: str, *, reference: bool = False) -> None:
    ours, theirs = participant_means(predictions, method), participant_means(predictions, baseline)
    both = sorted(ours.index.intersection(theirs.index))
    a, b = theirs[both].to_numpy(), ours[both].to_numpy()
    worse = b < a
    colours = np.where(worse, "#dd8452", colour)
    ax.add_collection(LineCollection([[(0, y0), (1, y1)] for y0, y1 in zip(a, b, strict=True)],
                                     colors=colours, linewidths=1.0, alpha=0.7,
                                     linestyles=":" if reference else "-",
                                     gid=f"pairs/{method}/{baseline}"))
    ax.scatter(np.r_[np.zeros(len(a)), np.ones(len(b))], np.r_[a, b], s=9,
               color=np.r_[colours, colours], zorder=2)
    for y, names in _label_groups([(float(y), str(p)) for p, y, w in zip(both, b, worse, strict=True)
                                   if w], tolerance=0.012):
        ax.annotate(", ".join(names), (1, y), xytext=(4, 0), textcoords="offset points",
                    fontsize=7, va="center", color="#a0522d")
    ax.plot([0, 1], [float(a.mean()), float(b.mean())], color="black", linewidth=2.5, marker="s",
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
FIGURE_BUILDERS: dict[str, Callable[[Mapping[str, pd.DataFrame]], StudyFigure]] = {
    "weights": lambda t: weights_figure(t["weights"]),
    "participant_accuracy": lambda t: participant_accuracy_figure(t["predictions"], t.get("tests")),
    "accuracy_per_step": lambda t: accuracy_per_step_figure(t["predictions"], t["summary"]),
}
FIGURE_ORDER = ("accuracy_per_step", "weights", "participant_accuracy")


def study_figures(predictions: pd.DataFrame, weights: pd.DataFrame, summary: pd.DataFrame,
                  tests: pd.DataFrame | None = None) -> list[StudyFigure]:
    """The three figures from the study tables; nothing is read or written."""
    tables = {"predictions": predictions, "weights": weights, "summary": summary, "tests": tests}
    return [FIGURE_BUILDERS[name](tables) for name in FIGURE_ORDER]


def _save_figure(job: tuple[str, Mapping[str, pd.DataFrame], Path, str | None]) -> list[Path]:
    """Draw one figure and write it in every format (in a worker process, or not)."""
    name, tables, folder, record = job
    item = FIGURE_BUILDERS[name](tables)
    written = []
    with rc_context({"svg.hashsalt": "assembly-pipeline", "svg.fonttype": "none"}):
        for fmt in FORMATS:
            target = folder / f"{item.name}.{fmt}"
            metadata: dict[str, str | None] = {"Title": item.name, "Description": item.caption}
            if fmt == "svg":
                metadata |= {"Date": None, **({"Source": record} if record else {})}
            elif record:
                metadata["pipeline.provenance"] = record
            with atomic_path(target, suffix=f".{fmt}") as tmp:
                item.figure.savefig(tmp, format=fmt, dpi=DPI, metadata=metadata)
            written.append(target)
    return written


def write_figures(tables: Mapping[str, pd.DataFrame], folder: str | Path, *,
                  provenance: Mapping[str, Any] | None = None, workers: int = 1) -> list[Path]:
    """Save the study figures as `folder/<name>.png` and `.svg` (one figure per worker process
    at a time); returns the paths written, in FIGURE_ORDER.

    `tables` needs `predictions`, `weights` and `summary` (`tests` is used when present).
    Each file is renamed into place whole; `provenance` goes into the PNG's text chunks
    (`pipeline.provenance`) and the SVG's `dc:source`. SVG ids are salted with a fixed
    string and no date is written, so the same tables give the same files.
    """
    folder = Path(folder)
    record = json.dumps(dict(provenance), sort_keys=True, default=str) if provenance else None
    needed = {"predictions", "weights", "summary", "tests"}
    shared = {name: table for name, table in tables.items() if name in needed}
    jobs = [(name, shared, folder, record) for name in FIGURE_BUILDERS]
    written = dict(zip(FIGURE_BUILDERS, process_map(_save_figure, jobs, workers=workers), strict=True))
    return [path for name in FIGURE_ORDER for path in written[name]]
