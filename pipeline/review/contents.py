"""What a review recording holds: one `review.rrd` per participant and a `study.rrd`.

Entity layout of a participant's recording (application id `assembly-study`, recording
id = participant):

    /{canonical,actual}/video              VideoStream: the MCAP's H.264 samples, as they are
    /{canonical,actual}/video/tags         LineStrips2D: tag outlines + id labels (rejected red)
    /{canonical,actual}/segments           TextLog at each step's start (WARN when flagged) and end
    /{canonical,actual}/segments/action    StateChange: the step's label (and flags) as a span
    /{canonical,actual}/segments/confidence, steps_done   Scalars
    /canonical/features/{feature}          Scalars: the canonical demonstration's features
    /canonical/features/reward/{method}    Scalars: its reward under the learned weights
    /predictions/{method}/q_values         BarChart: Q of every feasible action
    /predictions/{method}/accuracy         Scalars: running accuracy
    /predictions/{method}/row, log         AnyValues (true, predicted, correct) and TextLog
    /weights/{method}/{feature}            BarChart: one named bar per feature
    /weights/table                         TextDocument: the weights as a table
    /participant/ratings/{role}/{kind}     BarCharts per rating kind
    /participant/ratings/{role}/table      TextDocument: the ratings as a table
    /participant/explanations              TextDocument: every free-text answer
    /review/notes, /review/missing         TextDocuments: what is here, what is absent

Timelines: `video_time` (duration from each recording's first frame: the reference of
`actions.t_start`/`t_end`) is shared by both tasks, so one timeline drives every view
and the layout opens on it; each task keeps its own entity root. `frame` is the MCAP
frame index. `step` counts steps done: a step's start entry is at `step = k`, its end
at `k + 1`; predictions for step k sit at `step = k` and, when the actual task is
segmented, at that step's start on `video_time` too, so the Q-value bars follow the video.

Every entity logged is noted in a `Contents`, and the layout saved into the file is built
from it (`blueprint.py`), so no view points at something the recording does not hold.
The canonical features come from the transfer stage's `features` table; nothing here
recomputes the method.

The names and kinds logged, the colours, the inputs and the result live here, below the
writers (`recording`, `video`, `panels`) and the layouts (`blueprint`) that use them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import rerun as rr

from pipeline.io.layout import RERUN_APPLICATION_ID
from pipeline.model.study import Study

APPLICATION_ID = RERUN_APPLICATION_ID  # what the output guard recognises as the pipeline's
VIDEO_TIME, FRAME, STEP = "video_time", "frame", "step"
# Display order; any other method present in the tables follows, by name. Every method
# present is shown, none is required beyond the paper's four (a missing one is reported).
METHODS = ("paper", "maxent", "random_actions", "random_weights", "oracle", "adaptive", "hindsight")
EXPECTED_METHODS = METHODS[:4]
ROLES = ("actual", "canonical")  # the actual task is the one predicted: it comes first
ACCEPTED_RGBA = 0x20DC5AFF  # green
REJECTED_RGBA = 0xF03C3CFF  # red
CORRECTED_RGBA = 0xFFB020FF  # amber: a person edited this step
FLAGGED_RGBA = 0xF0C040FF   # yellow: the segmentation is unsure of this step
PLAIN_RGBA = 0xE0E0E0FF
END_RGBA = 0x909090FF
_NS = 1_000_000_000

# Archetype kinds a `Contents` records (the names Rerun gives them in a chunk's columns).
VIDEO, LINES, TEXT_LOG, STATE = "VideoStream", "LineStrips2D", "TextLog", "StateChange"
SCALARS, BARS, DOCUMENT, VALUES = "Scalars", "BarChart", "TextDocument", "AnyValues"


def present_methods(values: Any) -> list[str]:
    """The distinct methods in `values`, in display order."""
    present = set(values)
    return [m for m in METHODS if m in present] + sorted(present - set(METHODS))


@dataclass(frozen=True)
class RecordingInputs:
    """One task's recording: its video MCAP and the stage outputs derived from it."""

    task: str
    mcap: Path | None
    detections: pd.DataFrame | None
    actions: pd.DataFrame | None


@dataclass(frozen=True)
class ReviewInputs:
    """Everything shown in one participant's review; any table may be missing (None)."""

    study: Study
    participant: str
    recordings: dict[str, RecordingInputs]  # task key -> recording
    predictions: pd.DataFrame | None = None
    weights: pd.DataFrame | None = None
    ratings: pd.DataFrame | None = None
    explanations: pd.DataFrame | None = None
    features: pd.DataFrame | None = None  # the transfer stage's `features` table


@dataclass
class Contents:
    """What a recording holds: entity path -> the archetype logged there, in logging order;
    `titles` names the documents; `flagged` counts flagged steps per role."""

    entities: dict[str, str] = field(default_factory=dict)
    titles: dict[str, str] = field(default_factory=dict)
    flagged: dict[str, int] = field(default_factory=dict)

    def add(self, path: str, kind: str, title: str | None = None) -> None:
        self.entities[path] = kind
        if title is not None:
            self.titles[path] = title

    def paths(self, kind: str, under: str = "/") -> list[str]:
        """Entities of `kind` at `under` or below it."""
        prefix = under.rstrip("/") + "/"
        return [p for p, k in self.entities.items() if k == kind and (p == under or p.startswith(prefix))]

    def methods(self, kind: str, root: str, leaf: str | None = None) -> list[str]:
        """The methods logged as `root/{method}/...` (only `root/{method}/{leaf}` when given),
        in display order: whatever the tables held, `oracle` and `adaptive` included."""
        prefix = root.rstrip("/") + "/"
        found = [p[len(prefix):].split("/") for p in self.paths(kind, root)]
        return present_methods(parts[0] for parts in found
                               if parts[0] and (leaf is None or parts[1:] == [leaf]))


@dataclass(frozen=True)
class ReviewResult:
    path: Path
    warnings: tuple[str, ...]
    video_samples: dict[str, int]  # task key -> samples logged
    bytes: int
    contents: Contents = field(default_factory=Contents, repr=False)


class Log:
    """A RecordingStream that notes every entity it writes into a `Contents`."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.contents = Contents()

    def log(self, entity: str, archetype: Any, kind: str, *, static: bool = False,
            title: str | None = None) -> None:
        self.rec.log(entity, archetype, static=static, strict=True)
        self.contents.add(entity, kind, title)

    def columns(self, entity: str, indexes: list[rr.TimeColumn], columns: Any, kind: str) -> None:
        self.rec.send_columns(entity, indexes=indexes, columns=columns, strict=True)
        self.contents.add(entity, kind)


def role_of(study: Study, task: str) -> str:
    return "canonical" if task == study.canonical_task else "actual"


def video_time_column(ns: Any) -> rr.TimeColumn:
    """A `video_time` index column from (n,) integer nanoseconds after the first frame."""
    return rr.TimeColumn(VIDEO_TIME, duration=np.asarray(ns, dtype=np.int64).astype("timedelta64[ns]"))


def seconds_ns(seconds: Any) -> np.ndarray:
    """(n,) seconds -> (n,) int64 nanoseconds, rounded."""
    return np.round(np.asarray(seconds, dtype=float) * _NS).astype(np.int64)


def is_empty(frame: pd.DataFrame | None) -> bool:
    return frame is None or frame.empty

