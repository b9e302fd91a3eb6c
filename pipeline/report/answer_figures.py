"""The questionnaire's answers against what the transfer learned: `factors` (which features
informed the sequence, Q10_x/Q17_x, against the weights of those features or the accuracy) and
`similarity` (how alike the tasks and the preferences felt, Q20/Q21, against the accuracy).

Which answer is set against which measure is data: `[[questionnaire.comparisons]]` of
study.toml (model.study.ComparisonSpec). One panel per (answer, measure), in the declared
order, none empty. For an answer a (P participants; a choice ranked by its declared order,
No = 0 < Yes = 1, a Likert answer by its value) and a measure y (a learned weight's feature, or
`accuracy`: the participant's mean over the actual task's steps, (1/K) Σ_k acc[p, k]), per
transferred method m: one marker per participant at (a_p, y_p[m]), jittered sideways, and
Spearman's ρ(a, y[m]) with its two-sided p and n, the participants with both
(scipy.stats.spearmanr; tied ranks averaged), printed in the panel above the data.

gids: `answers/<answer>/<measure>/<method>` (the markers; their offsets are (a + jitter, y),
participants sorted) and `rho/<answer>/<measure>/<method>` (the statistic's text).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.model.study import ACCURACY_MEASURE, AnswerSpec, ComparisonSpec, QuestionnaireSpec
from pipeline.report.drawing import (
    FEATURE_TEXT,
    PAGE_WIDTH,
    StudyFigure,
    method_colours,
    new_figure,
    participant_means,
)
from pipeline.report.labels import method_label, methods_in_role

ANSWER_FIGURES = ("factors", "similarity")
_TITLES = {"factors": "Self-reported factors against the learned weights and the accuracy",
           "similarity": "How similar the tasks felt, against the accuracy"}


@dataclass(frozen=True)
class Correlation:
    """Spearman's ρ of one answer against one measure under one method."""

    answer: str
    measure: str
    method: str
    rho: float  # NaN: undefined (fewer than 3 participants, or one side constant)
    p: float
    n: int

    def text(self) -> str:
        if not math.isfinite(self.rho):
            why = "fewer than 3 participants" if self.n < 3 else "one side constant"
            return f"ρ undefined ({why}), n = {self.n}"
        p = "p < 0.001" if self.p < 0.001 else f"p = {self.p:.3f}"
        return f"ρ = {self.rho:+.2f}, {p}, n = {self.n}"


def spearman(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(ρ, two-sided p) of (n,) x against (n,) y; NaN, NaN when undefined."""
    from scipy.stats import spearmanr

    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan, math.nan
    result = spearmanr(x, y)
    return float(result.statistic), float(result.pvalue)


def answer_ranks(participants: pd.DataFrame, spec: AnswerSpec) -> pd.Series:
    """The answer per participant (index: participant id as a string) as a number to rank: a
    choice's position in its declared order (NaN unanswered), a Likert answer's value."""
    column = participants[spec.name]
    index = participants.participant.astype(str)
    if spec.kind == "choice":
        order = {c: i for i, c in enumerate(spec.choices)}
        values = column.astype("string").map(lambda v: order.get(v, math.nan) if isinstance(v, str)
                                              else math.nan)
    else:
        values = pd.to_numeric(column, errors="coerce")
    return pd.Series(values.to_numpy(dtype=float), index=index.to_numpy(), name=spec.name)


def measure_values(measure: str, method: str, *, weights: pd.DataFrame, predictions: pd.DataFrame,
                   cache: dict[tuple[str, str], pd.Series] | None = None) -> pd.Series:
    """Per participant (as a string): the method's learned weight of the feature `measure`, or
    with `accuracy` its mean accuracy over the actual task's steps. `cache`: the values already
    found for these tables, by (measure, method) (a figure plots what it correlates)."""
    if cache is not None:
        if (measure, method) not in cache:
            cache[measure, method] = measure_values(measure, method, weights=weights,
                                                    predictions=predictions)
        return cache[measure, method]
    if measure == ACCURACY_MEASURE:
        means = participant_means(predictions, method)
        return pd.Series(means.to_numpy(dtype=float), index=means.index.astype(str))
    rows = weights[weights.method.astype(str) == method]
    return pd.Series(rows[measure].to_numpy(dtype=float), index=rows.participant.astype(str).to_numpy())


def panels(name: str, questionnaire: QuestionnaireSpec) -> list[tuple[AnswerSpec, str]]:
    """(answer, measure) of each panel of figure `name`, in study.toml's order."""
    by_name = {a.name: a for a in questionnaire.answers}
    return [(by_name[answer], measure) for c in questionnaire.comparisons if c.figure == name
            for answer in c.answers for measure in c.against]


def _methods(measure: str, weights: pd.DataFrame, predictions: pd.DataFrame) -> list[str]:
    """The transferred methods that have the measure: weights, or predictions for accuracy."""
    source = predictions if measure == ACCURACY_MEASURE else weights
    return methods_in_role(source.method.astype(str), "transferred")


def correlations(name: str, tables: Mapping[str, pd.DataFrame | None],
                 questionnaire: QuestionnaireSpec,
                 cache: dict[tuple[str, str], pd.Series] | None = None) -> list[Correlation]:
    """Every (answer, measure, method) of figure `name`, with Spearman's ρ."""
    participants, weights, predictions = (tables["participants"], tables["weights"], tables["predictions"])
    assert participants is not None and weights is not None and predictions is not None
    found = []
    for spec, measure in panels(name, questionnaire):
        if measure != ACCURACY_MEASURE and measure not in weights:
            raise ValueError(f"study.toml [[questionnaire.comparisons]]: '{measure}' is neither "
                             f"'{ACCURACY_MEASURE}' nor a column of the weights table "
                             f"({', '.join(FEATURE_TEXT)})")
        if spec.name not in participants:
            raise ValueError(f"participants table: no column '{spec.name}' (study.toml "
                             "[[questionnaire.comparisons]] names it)")
        answers = answer_ranks(participants, spec)
        for method in _methods(measure, weights, predictions):
            both = pd.concat([answers, measure_values(measure, method, weights=weights, cache=cache,
                                                      predictions=predictions)], axis=1).dropna()
            rho, p = spearman(both.iloc[:, 0].to_numpy(), both.iloc[:, 1].to_numpy())
            found.append(Correlation(spec.name, measure, method, rho, p, len(both)))
    return found


def _ticks(spec: AnswerSpec, answers: pd.Series) -> tuple[list[float], list[str]]:
    if spec.kind == "choice":
        return list(range(len(spec.choices))), list(spec.choices)
    lo, hi = spec.scale
    seen = answers.dropna()
    lo, hi = (min(lo, int(seen.min())), max(hi, int(seen.max()))) if len(seen) else (lo, hi)
    return list(range(lo, hi + 1)), [str(v) for v in range(lo, hi + 1)]


def _measure_label(measure: str) -> str:
    if measure == ACCURACY_MEASURE:
        return "participant's mean accuracy"
    return f"weight of {measure}"


def answers_figure(name: str, tables: Mapping[str, pd.DataFrame | None],
                   questionnaire: QuestionnaireSpec, *, style: str = "report") -> StudyFigure:
    """Figure `name` (`factors` or `similarity`) from the participants, weights and predictions
    tables and study.toml's comparisons."""
    participants, weights, predictions = (tables["participants"], tables["weights"], tables["predictions"])
    assert participants is not None and weights is not None and predictions is not None
    cache: dict[tuple[str, str], pd.Series] = {}
    found = correlations(name, tables, questionnaire, cache)
    pairs = panels(name, questionnaire)
    methods = list(dict.fromkeys(c.method for c in found))
    colours = method_colours(methods, style)
    n_participants = participants.participant.nunique()
    letters = [f"({chr(ord('a') + i)})" for i in range(len(pairs))]
    caption = (f"Each panel: one questionnaire answer (x; a choice in its order, a Likert answer by "
               f"its value) against a measure (y): a learned weight of the feature the answer "
               f"names, or the participant's mean next-action accuracy on the actual task; one "
               f"marker per participant and transferred method (jittered sideways). In each panel, "
               f"Spearman's ρ between answer and measure per method, its two-sided p and n, the "
               f"participants with both (scipy.stats.spearmanr, tied ranks averaged; "
               f"{n_participants} participants). Which answer goes with which measure is "
               f"study.toml's [[questionnaire.comparisons]].")
    if style == "paper":
        caption += " " + "; ".join(
            f"{letter} {spec.name} vs {measure}: " + ", ".join(
                f"{c.method} {c.text()}" for c in found if (c.answer, c.measure) == (spec.name, measure))
            for letter, (spec, measure) in zip(letters, pairs, strict=True)) + "."
    paper = style == "paper"
    columns = min(max(1, len(pairs)), 3 if paper else 4)
    rows = -(-max(1, len(pairs)) // columns)
    text_lines = max(1, len(methods))
    if paper:  # print size: three panels a row across the page at most
        plot, gap, column = 1.3 + 0.1 * text_lines, 0.6, (PAGE_WIDTH - 0.65) / 3
        figure = new_figure(column * columns + 0.65, rows * plot + (rows - 1) * gap + 0.2 + 0.5,
                            caption, left=0.55, right=0.1, top=0.2, bottom=0.5, wspace=0.3,
                            hspace=gap / plot, style=style)
    else:
        head = 0.95  # the title and the panels' titles
        row_height = 2.9 + 0.14 * text_lines + 0.25
        figure = new_figure(3.3 * columns + 0.5, row_height * rows + 0.9 + head, caption, left=0.75,
                            right=0.15, top=head, bottom=0.85, wspace=0.35,
                            hspace=1.05 / (row_height - 1.05), style=style)
    by_panel = {(c.answer, c.measure): [] for c in found}
    for c in found:
        by_panel[(c.answer, c.measure)].append(c)
    rng = np.random.default_rng(0)  # the jitter only; the same tables, the same picture
    for i, ((spec, measure), letter) in enumerate(zip(pairs, letters, strict=True)):
        ax = figure.add_subplot(rows, columns, i + 1)
        answers = answer_ranks(participants, spec)
        stats = by_panel.get((spec.name, measure), [])
        offsets = np.linspace(-0.12, 0.12, len(stats)) if len(stats) > 1 else np.zeros(1)
        lo_hi = []
        for offset, stat in zip(offsets, stats, strict=False):
            values = measure_values(measure, stat.method, weights=weights, predictions=predictions,
                                    cache=cache)
            both = pd.concat([answers, values], axis=1).dropna().sort_index()
            x = both.iloc[:, 0].to_numpy() + offset + rng.uniform(-0.05, 0.05, len(both))
            y = both.iloc[:, 1].to_numpy()
            ax.scatter(x, y, s=6 if paper else 12, alpha=0.75, color=colours[stat.method], linewidths=0,
                       label=method_label(stat.method), gid=f"answers/{spec.name}/{measure}/{stat.method}")
            lo_hi += [y.min(), y.max()] if len(y) else []
        lo, hi = (min(lo_hi), max(lo_hi)) if lo_hi else (0.0, 1.0)
        span = (hi - lo) or max(abs(hi), 1.0) * 0.1
        # room above the data for the statistic, so that it hides no marker
        # a line of the statistic, as a share of the panel's height (paper: 6 pt on `plot` in)
        line, headroom = (6 / 72 * 1.3 / plot, 0.1) if paper else (0.085, 0.13)
        ax.set_ylim(lo - 0.08 * span, hi + span * (0.12 + headroom * len(stats)))
        for k, stat in enumerate(stats):
            ax.text(0.03, 0.97 - line * k, f"{stat.method}: {stat.text()}", transform=ax.transAxes,
                    fontsize=6 if paper else 6.5, va="top", ha="left", color=colours[stat.method],
                    gid=f"rho/{spec.name}/{measure}/{stat.method}")
        ticks, labels = _ticks(spec, answers)
        ax.set_xticks(ticks, labels, fontsize=6.5 if paper else 7)
        ax.set_xlim(ticks[0] - 0.5, ticks[-1] + 0.5)
        ax.tick_params(axis="y", labelsize=6.5 if paper else 7)
        ax.set_xlabel(textwrap.fill(spec.name, 34), fontsize=7 if paper else 7.5)
        ax.set_ylabel(_measure_label(measure), fontsize=7 if paper else 7.5)
        ax.grid(alpha=0.3, axis="y")
        if paper:
            ax.set_title(letter, fontsize=8, loc="left")
        else:
            ax.set_title(textwrap.fill(spec.description or spec.name, 48), fontsize=7)
    if style == "report":
        figure.suptitle(f"{_TITLES.get(name, name)} ({n_participants} participants)", x=0.02, ha="left")
    return StudyFigure(name, figure, caption)


def has_answers(name: str, tables: Mapping[str, pd.DataFrame | None],
                questionnaire: QuestionnaireSpec | None) -> bool:
    """Whether figure `name` can be drawn: the study declares its comparisons and the tables
    have a participants table with rows."""
    participants = tables.get("participants")
    return (questionnaire is not None and bool(panels(name, questionnaire))
            and participants is not None and len(participants) > 0)


def comparisons_record(name: str, questionnaire: QuestionnaireSpec | None) -> list[dict[str, object]]:
    """What of study.toml figure `name` depends on (its fingerprint): the panels' answers with
    their kinds and choices, and the measures."""
    if questionnaire is None:
        return []
    return [{"answer": spec.name, "kind": spec.kind, "choices": list(spec.choices),
             "scale": list(spec.scale), "measure": measure}
            for spec, measure in panels(name, questionnaire)]


__all__: Sequence[str] = ("ANSWER_FIGURES", "ComparisonSpec", "Correlation", "answers_figure",
                          "comparisons_record", "correlations", "has_answers", "panels", "spearman")
