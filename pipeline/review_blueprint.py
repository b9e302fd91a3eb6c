"""Viewer layouts saved into the review recordings, so the viewer opens on something useful.

Participant layout: the actual task's video with tag overlays large (canonical in a
second tab), the Q-value bars, running accuracy and learned weights beside it;
segments, text logs and the participant's context below. The time panel opens on
`video_time`, which drives the videos, overlays, segments and (through each step's
start time) the predictions alike.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

ROLES = ("actual", "canonical")  # the actual task is the one predicted: it comes first


def participant_blueprint(q_methods: Sequence[str], video_time: str) -> rrb.Blueprint:
    """The per-participant layout; `q_methods` are the methods that have Q-values."""
    videos = rrb.Tabs(*(rrb.Spatial2DView(name=f"{role} video", origin=f"/{role}/video")
                        for role in ROLES), name="video")
    q_tabs = [rrb.BarChartView(name=f"Q-values: {m}", origin=f"/predictions/{m}/q_values")
              for m in q_methods] or [rrb.TextDocumentView(name="Q-values", origin="/review")]
    side = rrb.Vertical(
        rrb.Tabs(*q_tabs, name="Q-values"),
        rrb.TimeSeriesView(name="running accuracy", origin="/predictions",
                           contents="/predictions/*/accuracy"),
        rrb.Tabs(rrb.BarChartView(name="weights: paper", origin="/weights/paper"),
                 rrb.BarChartView(name="weights: maxent", origin="/weights/maxent"),
                 rrb.TimeSeriesView(name="canonical features", origin="/canonical/features")),
        row_shares=[2, 1, 1],
    )
    segments = rrb.StateTimelineView(name="segments", origin="/",
                                     contents=[f"/{role}/segments/action" for role in ROLES])
    logs = rrb.Tabs(
        rrb.TextLogView(name="segments log", origin="/", contents=[f"/{r}/segments" for r in ROLES]),
        rrb.TextLogView(name="predictions log", origin="/predictions",
                        contents="/predictions/*/log"),
    )
    context = rrb.Tabs(
        rrb.TextDocumentView(name="review notes", origin="/review"),
        rrb.TextDocumentView(name="explanations", origin="/participant/explanations"),
        rrb.TextDocumentView(name="ratings", origin="/participant/ratings",
                             contents="/participant/ratings/*/table"),
        *(rrb.BarChartView(name=f"ratings: {role}", origin=f"/participant/ratings/{role}",
                           contents=f"/participant/ratings/{role}/*") for role in ROLES),
    )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(videos, side, column_shares=[3, 2]),
            rrb.Horizontal(segments, logs, context, column_shares=[2, 2, 2]),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=video_time, state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def study_blueprint(methods: Sequence[str], weight_methods: Sequence[str], step: str) -> rrb.Blueprint:
    """The study layout: accuracy per step (one tab per method), weights of everyone."""
    accuracy = rrb.Tabs(
        rrb.TimeSeriesView(name="mean accuracy", origin="/accuracy", contents="/accuracy/*/mean"),
        *(rrb.TimeSeriesView(name=f"accuracy: {m}", origin=f"/accuracy/{m}") for m in methods),
    )
    weights = rrb.Tabs(*(rrb.BarChartView(name=f"weights: {m}", origin=f"/weights/{m}")
                         for m in weight_methods),
                       rrb.TextDocumentView(name="weights table", origin="/tables"))
    return rrb.Blueprint(
        rrb.Horizontal(accuracy, weights, column_shares=[1, 1]),
        rrb.TimePanel(timeline=step, state="expanded"),
        auto_views=False,
    )
