"""The study's three figures of the methods, each drawn from the study tables alone: tables in,
a `StudyFigure` (a matplotlib `Figure` on an Agg canvas, its file stem and caption) out.
`paper` style: a participant who did worse than the baseline is drawn dashed in grey, a
colour no method has, and a grid of only the panels that have data.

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

import textwrap
from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.collections import LineCollection

from pipeline.report.drawing import (
    FEATURE_TEXT,
    LINESTYLES,
    PAGE_WIDTH,
    TRUTH_COLOUR,
    WEIGHTS_SOURCE,
    WORSE_COLOUR,
    StudyFigure,
    method_colours,
    new_figure,
    participant_means,
    references_clause,
    step_mean_and_se,
    test_text,
)
from pipeline.report.labels import method_label, method_role, methods_in_role, ordered_methods
from pipeline.transfer import BASELINES, FEATURE_NAMES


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
               + (f"; dotted, without a band: {references_clause(methods)}." if references else "."))
    # The legend goes below the axes, two methods a row: inside, it would hide data.
    paper = style == "paper"
    legend_rows = -(-len(methods) // 2)
    legend_height = (0.15 if paper else 0.19) * (legend_rows + 1) + 0.15
    below = 0.45 if paper else 0.55  # the step numbers and the axis label
    if paper:  # its print size: the plot 3 in high, the page's width
        figure = new_figure(PAGE_WIDTH, 0.1 + 3.0 + below + legend_height, caption, left=0.55,
                            right=0.1, top=0.1, bottom=below + legend_height, style=style)
    else:
        figure = new_figure(8.5, 5.6 + legend_height, caption, left=0.7, right=0.2, top=0.4,
                            bottom=below + legend_height, style=style)
    ax = figure.add_subplot()
    for method in methods:
        x, mean, se = step_mean_and_se(predictions, method)  # steps as the tables number them
        role = method_role(method)
        label = method_label(method) + (f": mean {means[method]:.3f}" if method in means else "")
        ax.plot(x, mean, marker="o", markersize=2.5 if role == "reference" else 3.5,
                color=colours[method], linestyle=LINESTYLES[role],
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
    legend_top = figure.subplotpars.bottom - (below - 0.05 * paper) / figure.get_figheight()
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, legend_top), bbox_transform=figure.transFigure,
              ncols=2, fontsize=7 if paper else 8.5, title="method: mean over steps and participants",
              title_fontsize=7 if paper else 8.5, frameon=False)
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
    paper = style == "paper"
    entries = len(methods) + (truth is not None)
    if paper:  # print size: the page's width, panels 1.35 in high
        width = PAGE_WIDTH
        legend_columns = max(1, min(entries, int((width - 0.3) // 2.2)))
        legend_rows = -(-entries // legend_columns)
        plot, gap, top = 1.35, 0.45, 0.45 + 0.17 * legend_rows
        figure = new_figure(width, top + 3 * plot + 2 * gap + 0.35, caption, left=0.6, right=0.1,
                            top=top, bottom=0.35, wspace=0.04, hspace=gap / plot, style=style)
    else:
        width = min(14.0, max(8.0, 0.28 * len(participants) * 2 + 1.5))
        legend_columns = max(1, min(entries, int((width - 0.3) // 3.3)))
        legend_rows = -(-entries // legend_columns)
        height = 8.3 + 0.22 * legend_rows
        figure = new_figure(width, height, caption, left=0.75, right=0.2, top=0.85 + 0.22 * legend_rows,
                            bottom=0.5, wspace=0.04, hspace=0.42, style=style)
    axes = figure.subplots(3, 2, sharex=True, sharey=True).ravel()
    size = 0.55 if paper else 1.0  # markers at print size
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
            marker = ({"s": 18 * size, "facecolors": "white", "edgecolors": colours[method],
                       "linewidths": 1.1 * size ** 0.5} if hollow else
                      {"s": 16 * size, "color": colours[method]})
            ax.scatter(x, rows[feature].to_numpy(), zorder=2, label=method_label(method),
                       gid=f"weights/{feature}/{method}", **marker)
        if truth is not None:
            ax.scatter(truth.participant.map(index).to_numpy(), truth[feature].to_numpy(), marker="x",
                       s=22 * size, linewidths=1.2 * size ** 0.5, color=TRUTH_COLOUR, zorder=3,
                       label="true weight (--truth)", gid=f"weights/{feature}/truth")
        ax.axhline(1.0, color="#555555", linewidth=0.7, linestyle=":")
        ax.set_title(f"{feature}\n{FEATURE_TEXT.get(feature, '')}", fontsize=7.5 if paper else 9)
        ax.grid(alpha=0.3, axis="y")
    # every participant named where the panel has room for a 6 pt label a tenth of an inch
    # apart (paper: about 30), else every k-th
    panel_width = (width - (0.7 if paper else 0.95)) / 2
    every = max(1, int(-(-len(participants) * 0.1 // panel_width))) if paper else 1
    for ax in axes[-2:]:
        ax.set_xticks(range(len(participants)))
        ax.set_xticklabels([p if i % every == 0 else "" for i, p in enumerate(participants)],
                           rotation=90, fontsize=6 if paper else 7)
    for ax in axes[::2]:
        ax.set_ylabel("learned weight")
    handles, labels = axes[0].get_legend_handles_labels()
    height = figure.get_figheight()
    legend_at = 0.36 if style == "report" else 0.06  # below the title; `paper` has none
    figure.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.05 / width, 1 - legend_at / height),
                  ncols=legend_columns, fontsize=7 if paper else 8.5, frameon=False)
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
               + (f" Not transfer: {clause}." if (clause := references_clause(rows)) else ""))
    if style == "paper":
        return _participant_accuracy_panels(predictions, pairs, test_rows, colours, caption)
    titles = {(m, b): textwrap.fill(f"{method_label(m)} vs {method_label(b)}", 46) for m, b in pairs}
    title_lines = max((t.count("\n") + 2 for t in titles.values()), default=2)
    row_height = 3.2 + 0.16 * title_lines
    figure = new_figure(max(6.0, 4.0 * len(columns) + 0.6), row_height * max(1, len(rows)) + 1.2,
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
            ax.set_title(f"{titles[method, baseline]}\n{test_text(test_rows.get((method, baseline)))}",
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
        f"{letter} {method_label(m)} vs {method_label(b)}: {test_text(test_rows.get((m, b)))}"
        for letter, (m, b) in zip(letters, pairs, strict=True)) + ("." if pairs else "")
    plot, gap, column = 1.6, 0.7, (PAGE_WIDTH - 0.65) / 3  # print size: three panels a row at most
    figure = new_figure(column * columns + 0.65, rows * plot + (rows - 1) * gap + 0.2 + 0.45, caption,
                        left=0.5, right=0.15, top=0.2, bottom=0.45, wspace=0.06,
                        hspace=gap / plot, style="paper")
    first = None
    for i, ((method, baseline), letter) in enumerate(zip(pairs, letters, strict=True)):
        ax = figure.add_subplot(rows, columns, i + 1, sharey=first)
        first = first or ax
        _draw_pairs(ax, predictions, method, baseline, colours[method],
                    reference=method_role(method) == "reference", style="paper")
        ax.set_title(letter, fontsize=8, loc="left")
        if i % columns == 0:
            ax.set_ylabel("participant's mean accuracy", fontsize=7.5)
        else:
            ax.tick_params(labelleft=False)
    return StudyFigure("participant_accuracy", figure, caption)



def _draw_pairs(ax: Any, predictions: pd.DataFrame, method: str, baseline: str,
                colour: str, *, reference: bool = False, style: str = "report") -> None:
    ours, theirs = participant_means(predictions, method), participant_means(predictions, baseline)
    both = sorted(ours.index.intersection(theirs.index))
    a, b = theirs[both].to_numpy(), ours[both].to_numpy()
    worse = b < a
    colours = np.where(worse, WORSE_COLOUR[style], colour)
    line = ":" if reference else "-"
    paper = style == "paper"  # at print size: thinner lines, smaller marks and text
    # `paper`: worse is also dashed, so it reads without colour
    styles = [("--" if w else line) for w in worse] if paper else line
    ax.add_collection(LineCollection([[(0, y0), (1, y1)] for y0, y1 in zip(a, b, strict=True)],
                                     colors=colours, linewidths=0.8 if paper else 1.0, alpha=0.7,
                                     linestyles=styles, gid=f"pairs/{method}/{baseline}"))
    ax.scatter(np.r_[np.zeros(len(a)), np.ones(len(b))], np.r_[a, b], s=5 if paper else 9,
               color=np.r_[colours, colours], zorder=2)
    # paper: 6 pt names on a 1.6 in panel of about 0.6 accuracy stay apart 0.03 apart
    for y, names in _label_groups([(float(y), str(p)) for p, y, w in zip(both, b, worse, strict=True)
                                   if w], tolerance=0.03 if paper else 0.012):
        ax.annotate(", ".join(names), (1, y), xytext=(3 if paper else 4, 0), textcoords="offset points",
                    fontsize=6 if paper else 7, va="center", color="#444444" if paper else "#a0522d")
    # `paper`: the means in the method's colour too (black is a method's there: `oracle`)
    ax.plot([0, 1], [float(a.mean()), float(b.mean())], linewidth=1.8 if paper else 2.5, marker="s",
            color=colour if paper else "black",
            markersize=3.5 if paper else 5, gid=f"pair-mean/{method}/{baseline}")
    ax.set_xticks([0, 1], [textwrap.fill(method_label(m), 22 if paper else 24) for m in (baseline, method)],
                  fontsize=6.5 if paper else 8)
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
