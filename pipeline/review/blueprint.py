"""Viewer layouts saved into the review recordings, built from what each recording holds.

Every view is made from the `Contents` of the recording it goes into: a method, task or
table that was not logged gets no view, so no view can point at nothing. Queries name
exact entity paths or whole subtrees (`/path/**`); Rerun's entity-path queries have no
wildcard in the middle of a path. A text-document view shows exactly one document.

Participant layout: the actual task's video with tag overlays large (canonical in a
second tab), the Q-value bars, running accuracy and learned weights beside it;
segments, text logs (with a `flagged steps` log: the WARN lines) and the participant's
context below. The time panel opens on `video_time`, which drives the videos, overlays,
segments and (through each step's start time) the predictions alike.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from pipeline.review.contents import (
    BARS,
    DOCUMENT,
    LINES,
    ROLES,
    SCALARS,
    STATE,
    TEXT_LOG,
    VIDEO,
    Contents,
)

Part = rrb.View | rrb.Container


def subtree(path: str) -> str:
    """The query for `path` and everything below it."""
    return path.rstrip("/") + "/**"


def _tabs(parts: Sequence[Part | None], name: str) -> Part | None:
    kept = [p for p in parts if p is not None]
    if not kept:
        return None
    return kept[0] if len(kept) == 1 else rrb.Tabs(*kept, name=name)


def _split(kind: type[rrb.Horizontal] | type[rrb.Vertical], parts: Sequence[tuple[Part | None, float]],
           ) -> Part | None:
    kept = [(p, share) for p, share in parts if p is not None]
    if not kept:
        return None
    if len(kept) == 1:
        return kept[0][0]
    shares = [share for _, share in kept]
    views = [p for p, _ in kept]
    if kind is rrb.Horizontal:
        return rrb.Horizontal(*views, column_shares=shares)
    return rrb.Vertical(*views, row_shares=shares)


def documents(contents: Contents, under: str = "/") -> list[rrb.View]:
    """One text-document view per document: a view shows one document at a time."""
    return [rrb.TextDocumentView(name=contents.titles.get(path, path), origin=path, contents=path)
            for path in contents.paths(DOCUMENT, under)]


def participant_blueprint(contents: Contents, video_time: str) -> rrb.Blueprint:
    """The per-participant layout, from what the recording holds."""
    videos = _tabs([rrb.Spatial2DView(name=f"{role} video", origin=f"/{role}/video",
                                      contents=subtree(f"/{role}/video"))
                    for role in ROLES
                    if contents.paths(VIDEO, f"/{role}/video") or contents.paths(LINES, f"/{role}/video")],
                   "video")
    q_values = _tabs([rrb.BarChartView(name=f"Q-values: {m}", origin=f"/predictions/{m}/q_values",
                                       contents=f"/predictions/{m}/q_values")
                      for m in contents.methods(BARS, "/predictions", "q_values")], "Q-values")
    accuracy = [f"/predictions/{m}/accuracy" for m in contents.methods(SCALARS, "/predictions", "accuracy")]
    running = (rrb.TimeSeriesView(name="running accuracy", origin="/predictions", contents=accuracy)
               if accuracy else None)
    weights = _tabs([
        *(rrb.BarChartView(name=f"weights: {m}", origin=f"/weights/{m}", contents=subtree(f"/weights/{m}"))
          for m in contents.methods(BARS, "/weights")),
        rrb.TimeSeriesView(name="canonical features", origin="/canonical/features",
                           contents=subtree("/canonical/features"))
        if contents.paths(SCALARS, "/canonical/features") else None,
    ], "weights")
    side = _split(rrb.Vertical, [(q_values, 2), (running, 1), (weights, 1)])

    lanes = [p for role in ROLES for p in contents.paths(STATE, f"/{role}/segments")]
    segments = rrb.StateTimelineView(name="segments", origin="/", contents=lanes) if lanes else None
    segment_logs = [p for role in ROLES for p in contents.paths(TEXT_LOG, f"/{role}/segments")]
    flagged = sum(contents.flagged.values())
    prediction_logs = [f"/predictions/{m}/log" for m in contents.methods(TEXT_LOG, "/predictions", "log")]
    logs = _tabs([
        rrb.TextLogView(name="flagged steps", origin="/", contents=segment_logs,
                        rows=rrb.archetypes.TextLogRows(filter_by_log_level=["WARN"]))
        if flagged and segment_logs else None,
        rrb.TextLogView(name="segments log", origin="/", contents=segment_logs) if segment_logs else None,
        rrb.TextLogView(name="predictions log", origin="/predictions", contents=prediction_logs)
        if prediction_logs else None,
    ], "logs")
    ratings = [rrb.BarChartView(name=f"ratings: {role}", origin=f"/participant/ratings/{role}",
                                contents=subtree(f"/participant/ratings/{role}"))
               for role in ROLES if contents.paths(BARS, f"/participant/ratings/{role}")]
    context = _tabs([*documents(contents, "/review"), *documents(contents, "/participant"), *ratings,
                     *documents(contents, "/weights")], "context")
    layout = _split(rrb.Vertical, [
        (_split(rrb.Horizontal, [(videos, 3), (side, 2)]), 3),
        (_split(rrb.Horizontal, [(segments, 2), (logs, 2), (context, 2)]), 2),
    ])
    return rrb.Blueprint(
        *([layout] if layout is not None else []),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=video_time, state="collapsed"),
        auto_views=False,
    )


def study_blueprint(contents: Contents, step: str) -> rrb.Blueprint:
    """The study layout: accuracy per step (the mean of every method, one tab per method),
    everyone's weights and the weights table."""
    means = [f"/accuracy/{m}/mean" for m in contents.methods(SCALARS, "/accuracy", "mean")]
    accuracy = _tabs([
        rrb.TimeSeriesView(name="mean accuracy", origin="/accuracy", contents=means) if means else None,
        *(rrb.TimeSeriesView(name=f"accuracy: {m}", origin=f"/accuracy/{m}",
                             contents=subtree(f"/accuracy/{m}"))
          for m in contents.methods(SCALARS, "/accuracy")),
    ], "accuracy")
    weights = _tabs([
        *(rrb.BarChartView(name=f"weights: {m}", origin=f"/weights/{m}", contents=subtree(f"/weights/{m}"))
          for m in contents.methods(BARS, "/weights")),
        *documents(contents, "/tables"),
    ], "weights")
    layout = _split(rrb.Horizontal, [(accuracy, 1), (weights, 1)])
    return rrb.Blueprint(
        *([layout] if layout is not None else []),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.TimePanel(timeline=step, state="expanded"),
        auto_views=False,
    )
