"""The Rerun review recordings, read back through the SDK (and the `rerun` CLI)."""

from __future__ import annotations

import os

os.environ["CI"] = "1"  # Rerun sends anonymous usage data unless CI is set: before importing it

import contextlib
import shutil
import signal
import subprocess
import sys
import urllib.request
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from urllib.parse import urlsplit

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from rerun.components import LineStrip2DBatch, VideoSampleBatch

from pipeline.cli import main
from pipeline.ingest.stage import ingest_recording
from pipeline.io import hints
from pipeline.io.mcap_video import iter_video_messages
from pipeline.jobs.reproduce import reproduce
from pipeline.model.errors import InputError
from pipeline.model.study import Study
from pipeline.review import (
    RecordingInputs,
    ReviewInputs,
    ReviewResult,
    viewer,
    webpage,
    write_review,
    write_study_review,
)
from pipeline.review import contents as review
from pipeline.review.video import LINE_STRIP2D_TYPE, POINT2D_TYPE, VIDEO_SAMPLE_TYPE
from pipeline.simulate.study import simulate_study
from pipeline.transfer import AdaptiveConfig
from pipeline.transfer.features import FEATURE_NAMES
from pipeline.transfer.stage import TransferConfig
from tests.builders import read_rrd
from tests.procs import alive, descendants, listening, needs_proc
from tests.video_fixtures import garbage, truncate, write_video

ROOT = Path(__file__).resolve().parents[1]
FRAMES = {"canonical": 36, "actual": 48}
PARTICIPANT = "P01"
CI_ENV = {**os.environ, "CI": "1"}


@pytest.fixture(autouse=True)
def _no_telemetry(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "1")


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def tables(study: Study, tmp_path_factory: pytest.TempPathFactory) -> dict[str, pd.DataFrame]:
    """Real predictions/weights/ratings/... of two synthetic participants."""
    root = tmp_path_factory.mktemp("study")
    simulate_study(study, root / "data", 2, seed=0)
    result = reproduce(study, root / "data", root / "out", config=TransferConfig(trials=5))
    tables = {name: pd.read_parquet(path) for name, path in result.files.items()}
    return {**tables, "features": result.tables.features}


@pytest.fixture(scope="module")
def mcaps(study: Study, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("video")
    out = {}
    for role, frames in FRAMES.items():
        task = getattr(study, f"{role}_task")
        source = write_video(root / f"{role}.mp4", frames=frames)
        out[task] = ingest_recording(source, root / f"{role}.mcap", participant=PARTICIPANT,
                                     task=task).path
    return out


def detections_for(mcap: Path, task: str) -> pd.DataFrame:
    """Three tags per frame (tag 9 rejected), none on every 7th frame."""
    rows = []
    for frame, (t_ns, _msg) in enumerate(iter_video_messages(mcap)):
        if frame % 7 == 3:
            continue
        for tag in (1, 4, 9):
            cx, cy = 40.0 + 60 * tag % 280 + frame, 60.0 + 10 * tag
            corners = [cx - 8, cy - 8, cx + 8, cy - 8, cx + 8, cy + 8, cx - 8, cy + 8]
            accepted = tag != 9
            rows.append({"participant": PARTICIPANT, "task": task, "frame": frame, "t_ns": t_ns,
                         "time": pd.Timestamp(t_ns, unit="ns", tz="UTC"), "tag_id": tag,
                         "cx": cx, "cy": cy, "corners": corners,
                         "decision_margin": 50.0, "hamming": 0, "table_x_cm": None, "table_y_cm": None,
                         "accepted": accepted, "reject_reason": None if accepted else "unknown_id"})
    return pd.DataFrame(rows)


def actions_for(study: Study, task: str, sequence: list[int], duration_s: float) -> pd.DataFrame:
    spec = study.tasks[task]
    edges = np.linspace(0.0, duration_s, len(sequence) + 1)
    n = len(sequence)
    return pd.DataFrame({
        "participant": PARTICIPANT, "task": task, "step": np.arange(n), "action_id": sequence,
        "action": [spec.actions[a].name for a in sequence], "t_start": edges[:-1],
        "t_end": edges[1:] - 0.01, "confidence": np.linspace(0.9, 0.5, n),
        # step 3's flag is one the review has no special case for: shown like any other
        "flags": [["low_confidence"] if i == 1 else ["uncertain_time"] if i == 3 else [] for i in range(n)],
        "evidence_tags": [[1] for _ in range(n)], "frame_start": np.arange(n), "frame_end": np.arange(n),
        "corrected": [i == 2 for i in range(n)],
    })


@pytest.fixture(scope="module")
def inputs(study: Study, mcaps: dict[str, Path], tables: dict[str, pd.DataFrame]) -> ReviewInputs:
    demos = tables["demonstrations"]
    recordings = {}
    for task, mcap in mcaps.items():
        sequence = demos[(demos.participant == PARTICIPANT) & (demos.task == task)].sort_values("step")
        duration = FRAMES[review_role(study, task)] / 30
        recordings[task] = RecordingInputs(task, mcap, detections_for(mcap, task),
                                           actions_for(study, task, sequence.action_id.tolist(), duration))
    return ReviewInputs(study=study, participant=PARTICIPANT, recordings=recordings,
                        predictions=tables["predictions"], weights=tables["weights"],
                        ratings=tables["ratings"], explanations=tables["explanations"],
                        features=tables["features"])


def review_role(study: Study, task: str) -> str:
    return "canonical" if task == study.canonical_task else "actual"


@pytest.fixture(scope="module")
def written(inputs: ReviewInputs, tmp_path_factory: pytest.TempPathFactory) -> ReviewResult:
    return write_review(inputs, tmp_path_factory.mktemp("review") / PARTICIPANT / "review.rrd")




@pytest.fixture(scope="module")
def rrd(written: ReviewResult) -> dict[str, list[dict]]:
    return read_rrd(written.path)


def temporal(rows: list[dict], column: str, timeline: str = "frame") -> list[tuple[int, object]]:
    """(time, value) of the rows that carry `column` on `timeline`, sorted by time."""
    return sorted(((r[timeline], r[column]) for r in rows if r.get(timeline) is not None
                   and r.get(column) is not None), key=lambda tv: tv[0])


def as_ns(value: object) -> int:
    return int(pd.Timedelta(value).value)


# --------------------------------------------------------------------------- participant review


def test_entity_paths_and_warnings(written: ReviewResult, rrd: dict[str, list[dict]],
                                   inputs: ReviewInputs) -> None:
    assert written.warnings == ()
    assert "/review/missing" not in rrd
    for role in ("canonical", "actual"):
        for suffix in ("video", "video/tags", "segments", "segments/action", "segments/confidence"):
            assert f"/{role}/{suffix}" in rrd, f"/{role}/{suffix}"
    for method in ("paper", "maxent", "random_weights"):
        assert f"/predictions/{method}/q_values" in rrd
    for method in review.present_methods(inputs.predictions.method):  # every one, none fixed
        assert {f"/predictions/{method}/{s}" for s in ("accuracy", "row", "log")} <= set(rrd)
    assert "/predictions/random_actions/q_values" not in rrd  # it has no Q-values
    assert {f"/weights/paper/{f}" for f in FEATURE_NAMES} <= set(rrd)
    assert {f"/canonical/features/{f}" for f in FEATURE_NAMES} <= set(rrd)
    assert {"/participant/ratings/canonical/table", "/participant/explanations"} <= set(rrd)


def test_timelines(written: ReviewResult) -> None:
    timelines = {t for chunk in RrdReader(written.path).stream() for t in chunk.timeline_names}
    assert timelines == {"video_time", "frame", "step"}  # no wall-clock log_time


def test_recording_identity(written: ReviewResult) -> None:
    [store] = RrdReader(written.path).recordings()
    assert (store.application_id, store.recording_id) == (review.APPLICATION_ID, PARTICIPANT)
    names = [r["RecordingInfo:name"] for r in read_rrd(written.path)["/__properties"]
             if r.get("RecordingInfo:name")]
    assert names and PARTICIPANT in names[0][0]


def test_video_samples_are_the_mcap_messages_and_decode(written: ReviewResult, study: Study,
                                                        rrd: dict[str, list[dict]],
                                                        mcaps: dict[str, Path]) -> None:
    for task, mcap in mcaps.items():
        role = review_role(study, task)
        messages = list(iter_video_messages(mcap))
        samples = temporal(rrd[f"/{role}/video"], "VideoStream:sample")
        assert written.video_samples[task] == len(messages) == len(samples) == FRAMES[role]
        assert [f for f, _ in samples] == list(range(len(messages)))
        # The same bytes: not re-encoded.
        assert all(bytes(s[0]) == bytes(m.data) for (_, s), (_, m) in zip(samples, messages, strict=True))
        times = sorted(as_ns(r["video_time"]) for r in rrd[f"/{role}/video"]
                       if r.get("video_time") is not None)
        assert times == [t - messages[0][0] for t, _ in messages]
        codec = av.CodecContext.create("h264", "r")
        decoded = sum(len(codec.decode(av.Packet(bytes(s[0])))) for _, s in samples)
        decoded += len(codec.decode(None))
        assert decoded == FRAMES[role]
        keys = temporal(rrd[f"/{role}/video"], "VideoStream:is_keyframe")
        assert keys[0][1] == [True]


def test_tag_overlays_match_detections(study: Study, inputs: ReviewInputs,
                                       rrd: dict[str, list[dict]]) -> None:
    for task, recording in inputs.recordings.items():
        role = review_role(study, task)
        rows = rrd[f"/{role}/video/tags"]
        strips = dict(temporal(rows, "LineStrips2D:strips"))
        colors = dict(temporal(rows, "LineStrips2D:colors"))
        labels = dict(temporal(rows, "LineStrips2D:labels"))
        det = recording.detections
        assert sorted(strips) == list(range(FRAMES[role]))  # every frame, empty ones clear the overlay
        for frame in range(FRAMES[role]):
            expected = det[det.frame == frame].sort_values("tag_id")
            assert len(strips[frame]) == len(expected)
            for strip, corners in zip(strips[frame], expected.corners, strict=True):
                assert np.allclose(np.asarray(strip)[:4].reshape(-1), corners)
                assert np.allclose(strip[0], strip[4])  # closed outline
            if len(expected):
                rejected = ~expected.accepted.to_numpy()
                assert [c == review.REJECTED_RGBA for c in colors[frame]] == rejected.tolist()
                assert labels[frame] == ["1", "4", "9 ✗ unknown_id"]
        static = [r for r in rows if r.get("frame") is None]
        assert any(r.get("LineStrips2D:show_labels") == [True] for r in static)


def test_predictions_match_table(inputs: ReviewInputs, rrd: dict[str, list[dict]]) -> None:
    predictions = inputs.predictions[inputs.predictions.participant == PARTICIPANT]
    actual = inputs.recordings[inputs.study.actual_task].actions
    for method, expected in predictions.groupby("method"):
        expected = expected.sort_values("step")
        rows = rrd[f"/predictions/{method}/row"]
        true = temporal(rows, "true_action", "step")
        assert [s for s, _ in true] == expected.step.tolist()  # one row per step
        assert [v[0] for _, v in true] == expected.true_action_id.tolist()
        assert [list(v) for _, v in temporal(rows, "predicted", "step")] == \
               [list(p) for p in expected.predicted_action_ids]
        accuracy = rrd[f"/predictions/{method}/accuracy"]
        running = [v[0] for _, v in temporal(accuracy, "Scalars:scalars", "step")]
        assert np.allclose(running, expected.accuracy.cumsum() / np.arange(1, len(expected) + 1))
        # On video time too, at each step's start, so the bars follow the video.
        starts = sorted(as_ns(r["video_time"]) for r in rows if r.get("video_time") is not None)
        assert starts == [int(round(t * 1e9)) for t in actual.t_start]
        if method == "random_actions":
            continue
        bars = rrd[f"/predictions/{method}/q_values"]
        values = dict(temporal(bars, "BarChart:values", "step"))
        abscissa = dict(temporal(bars, "BarChart:abscissa", "step"))
        assert sorted(values) == expected.step.tolist()
        for step, q in zip(expected.step, expected.q_values, strict=True):
            q = np.asarray(q)
            feasible = np.flatnonzero(np.isfinite(q))
            assert np.allclose(tensor(values[step]), q[feasible])
            assert np.allclose(tensor(abscissa[step]), feasible)


def tensor(cell: list[dict]) -> np.ndarray:
    """The numbers of a TensorData cell (a struct with shape and a typed buffer union)."""
    [data] = cell
    buffer = data["buffer"]
    return np.asarray(buffer[1] if isinstance(buffer, tuple) else buffer, dtype=float)


def test_weights_and_features(inputs: ReviewInputs, rrd: dict[str, list[dict]]) -> None:
    weights = inputs.weights[(inputs.weights.participant == PARTICIPANT)].set_index("method")
    for method in ("paper", "maxent"):
        for i, name in enumerate(FEATURE_NAMES):
            [row] = [r for r in rrd[f"/weights/{method}/{name}"] if r.get("BarChart:values")]
            assert np.allclose(tensor(row["BarChart:values"]), [weights.loc[method, name]])
            assert np.allclose(tensor(row["BarChart:abscissa"]), [i])
    canonical_steps = inputs.study.canonical.n_steps
    ends = inputs.recordings[inputs.study.canonical_task].actions.t_end
    for name in FEATURE_NAMES:
        series = temporal(rrd[f"/canonical/features/{name}"], "Scalars:scalars", "step")
        assert [s for s, _ in series] == list(range(canonical_steps))
        times = temporal(rrd[f"/canonical/features/{name}"], "Scalars:scalars", "video_time")
        assert [as_ns(t) for t, _ in times] == [int(round(t * 1e9)) for t in ends]
    reward = temporal(rrd["/canonical/features/reward/paper"], "Scalars:scalars", "step")
    assert len(reward) == canonical_steps


def test_segments_are_spans(study: Study, inputs: ReviewInputs, rrd: dict[str, list[dict]]) -> None:
    actions = inputs.recordings[study.actual_task].actions
    logs = [r for r in rrd["/actual/segments"] if r.get("TextLog:text")]
    assert len(logs) == 2 * len(actions)
    by_text = {r["TextLog:text"][0]: r for r in logs}
    first = next(r for t, r in by_text.items() if t.startswith("start step 0 "))
    end0 = next(r for t, r in by_text.items() if t.startswith("end step 0 "))
    assert (first["step"], end0["step"]) == (0, 1)  # the step index advances at t_end
    assert as_ns(end0["video_time"]) == int(round(actions.t_end[0] * 1e9))
    assert any("corrected by a person" in t and t.startswith("start step 2 ") for t in by_text)
    assert any("FLAGGED low_confidence" in t and t.startswith("start step 1 ") for t in by_text)
    assert any("FLAGGED uncertain_time" in t and t.startswith("start step 3 ") for t in by_text)
    states = [r["StateChange:state"][0] for r in rrd["/actual/segments/action"] if r.get("StateChange:state")]
    assert states[:2] == [f"0: {actions.action[0]}", ""]
    assert states[2] == f"1: {actions.action[1]} [low_confidence]"
    assert states[4] == f"2: {actions.action[2]} [corrected]"


def test_every_flagged_step_has_one_warning_and_a_marked_span(study: Study, inputs: ReviewInputs,
                                                                rrd: dict[str, list[dict]]) -> None:
    for task, recording in inputs.recordings.items():
        role = review_role(study, task)
        actions = recording.actions
        rows = zip(actions["step"], actions["flags"], actions["corrected"], strict=True)
        flagged = [int(k) for k, flags, corrected in rows if len(flags) or corrected]
        logs = [r for r in rrd[f"/{role}/segments"] if r.get("TextLog:text")]
        warnings = sorted(r["step"] for r in logs if r["TextLog:level"] == ["WARN"])
        assert warnings == flagged and flagged  # the start line of each flagged step, nothing else
        [config] = [r for r in rrd[f"/{role}/segments/action"] if r.get("StateConfiguration:values")]
        labels = config["StateConfiguration:values"]
        assert [int(label.split(":")[0]) for label in labels] == flagged
        assert all(label.endswith("]") for label in labels)
        colors = dict(zip(labels, config["StateConfiguration:colors"], strict=True))
        corrected = next(label for label in labels if label.endswith("[corrected]"))
        assert colors[corrected] == review.CORRECTED_RGBA
        assert {c for label, c in colors.items() if label != corrected} == {review.FLAGGED_RGBA}


def test_context_documents(inputs: ReviewInputs, rrd: dict[str, list[dict]]) -> None:
    [doc] = [r["TextDocument:text"][0] for r in rrd["/participant/explanations"]
             if r.get("TextDocument:text")]
    answers = inputs.explanations[inputs.explanations.participant == PARTICIPANT]
    assert set(answers.task) == {"canonical", "actual"}
    assert all(a in doc for a in answers.answer)  # both tasks' answers in one document
    assert doc.index("### canonical") < doc.index("### actual")
    [table] = [r["TextDocument:text"][0] for r in rrd["/participant/ratings/actual/table"]
               if r.get("TextDocument:text")]
    assert inputs.study.actual.actions[0].name in table


def test_blueprint_is_saved(written: ReviewResult) -> None:
    reader = RrdReader(written.path)
    [blueprint] = reader.blueprints()
    assert blueprint.application_id == review.APPLICATION_ID
    rows = read_rrd_store(reader, blueprint)
    # The time panel opens on video time.
    assert [r["TimePanelBlueprint:timeline"] for r in rows["/time_panel"]] == [["video_time"]]
    origins = {r["ViewBlueprint:space_origin"][0] for p, rs in rows.items() if p.startswith("/view/")
               for r in rs if r.get("ViewBlueprint:space_origin")}
    assert {"/actual/video", "/canonical/video", "/predictions/paper/q_values", "/predictions"} <= origins


# --------------------------------------------------------------------------- views read back

# What each view class draws (the archetypes a view needs at least one entity of).
VIEW_KINDS = {"2D": {"VideoStream", "LineStrips2D"}, "BarChart": {"BarChart"}, "TimeSeries": {"Scalars"},
              "TextLog": {"TextLog"}, "TextDocument": {"TextDocument"}, "StateTimeline": {"StateChange"}}


@dataclass(frozen=True)
class View:
    name: str
    kind: str
    origin: str
    query: tuple[str, ...]


def saved_views(path: Path) -> list[View]:
    """The views of the blueprint saved in an .rrd, with their queries, read back."""
    reader = RrdReader(path)
    [blueprint] = reader.blueprints()
    rows = read_rrd_store(reader, blueprint)
    views = []
    for entity, entity_rows in rows.items():
        if entity.count("/") != 2 or not entity.startswith("/view/"):
            continue
        info = {k: v for r in entity_rows for k, v in r.items() if v is not None}
        query = [q for r in rows.get(f"{entity}/ViewContents", [])
                 for q in (r.get("ViewContents:query") or [])]
        views.append(View(info["ViewBlueprint:display_name"][0], info["ViewBlueprint:class_identifier"][0],
                          info["ViewBlueprint:space_origin"][0], tuple(query)))
    return views


def matches(rule: str, origin: str, entity: str) -> bool:
    """Whether one include rule of an entity-path query matches `entity` (`/**` subtrees only)."""
    path = rule.removeprefix("+").strip().replace("$origin", origin.rstrip("/") or "/")
    assert "*" not in path.removesuffix("/**"), f"wildcard inside a path: {rule}"
    if path.endswith("/**"):
        root = path.removesuffix("/**") or "/"
        return root == "/" or entity == root or entity.startswith(root.rstrip("/") + "/")
    return entity == path


def data_kinds(rrd_rows: dict[str, list[dict]]) -> dict[str, set[str]]:
    """Entity -> archetypes that have data there (a non-null component column)."""
    return {entity: {key.split(":")[0] for r in rows for key, value in r.items()
                     if ":" in key and value is not None}
            for entity, rows in rrd_rows.items()}


def check_views(path: Path) -> list[View]:
    """Every view's query matches an entity with data it draws; a text-document view, exactly one."""
    kinds = data_kinds(read_rrd(path))
    views = saved_views(path)
    assert views
    for view in views:
        assert view.query, view
        assert not any(rule.lstrip().startswith("-") for rule in view.query), view  # includes only
        shown = [e for e, k in kinds.items() if k & VIEW_KINDS[view.kind]
                 and any(matches(rule, view.origin, e) for rule in view.query)]
        assert shown, f"view '{view.name}' ({view.kind}, {view.query}) matches no entity with data"
        if view.kind == "TextDocument":
            assert len(shown) == 1, f"view '{view.name}' would get {len(shown)} documents: {shown}"
    return views


def test_every_view_of_the_review_shows_data(written: ReviewResult) -> None:
    views = {v.name: v for v in check_views(written.path)}
    # The panels the issue found empty or broken are there and hold data.
    for name in ("running accuracy", "predictions log", "explanations", "ratings table: actual",
                 "ratings table: canonical", "ratings: actual", "ratings: canonical", "flagged steps",
                 "segments", "segments log", "actual video", "canonical video", "review notes"):
        assert name in views, name
    assert not [v for v in views.values() if v.kind == "TextDocument" and v.origin == "/review/missing"]


def test_views_follow_what_the_recording_holds(inputs: ReviewInputs, tmp_path: Path) -> None:
    """Without predictions, a canonical recording only and no explanations: no view for them,
    and the rest still checks out."""
    study = inputs.study
    partial = replace(inputs, predictions=None, explanations=None,
                      recordings={study.canonical_task: inputs.recordings[study.canonical_task]})
    result = write_review(partial, tmp_path / "review.rrd")
    views = {v.name: v for v in check_views(result.path)}
    assert "canonical video" in views and "absent" in views
    assert not {"actual video", "running accuracy", "predictions log", "explanations"} & set(views)
    assert not [v for v in views.values() if v.origin.startswith("/predictions")]


def with_method(frame: pd.DataFrame, source: str, method: str) -> pd.DataFrame:
    """`frame` plus a copy of `source`'s rows under another method name."""
    return pd.concat([frame, frame[frame.method == source].assign(method=method)], ignore_index=True)


def test_views_follow_the_methods_logged(inputs: ReviewInputs, tables: dict[str, pd.DataFrame],
                                         tmp_path: Path) -> None:
    """The methods come from the tables: `oracle` (computed by default), `adaptive` (here the
    paper's rows relabelled, as `--adaptive` would add them) and a method the review has never
    heard of all get their views, in participant and study recordings alike."""
    predictions = with_method(with_method(tables["predictions"], "paper", "adaptive"), "maxent", "zz_new")
    weights = with_method(with_method(tables["weights"], "paper", "adaptive"), "maxent", "zz_new")
    assert "oracle" in set(predictions.method) and "oracle" in set(weights.method)
    result = write_review(replace(inputs, predictions=predictions, weights=weights), tmp_path / "review.rrd")
    views = {v.name for v in check_views(result.path)}
    for method in ("paper", "oracle", "adaptive", "zz_new"):
        assert {f"Q-values: {method}", f"weights: {method}"} <= views, method
    running = next(v for v in saved_views(result.path) if v.name == "running accuracy")
    assert set(running.query) == {f"/predictions/{m}/accuracy" for m in set(predictions.method)}
    study = write_study_review(predictions, weights, tmp_path / "study.rrd")
    views = {v.name for v in check_views(study)}
    for method in ("oracle", "adaptive", "zz_new", "random_actions"):
        assert f"accuracy: {method}" in views, method
    assert {"weights: oracle", "weights: adaptive", "weights: zz_new"} <= views


def test_views_of_an_adaptive_study(study: Study, inputs: ReviewInputs, tmp_path: Path) -> None:
    """`study reproduce --adaptive` tables (adaptive and hindsight, cross-validated over three
    participants, few particles): both recordings show every method and pass the check."""
    simulate_study(study, tmp_path / "data", 3, seed=3)
    config = TransferConfig(trials=2, adaptive=AdaptiveConfig(per_scale=5))
    tables = reproduce(study, tmp_path / "data", tmp_path / "out", config=config).tables
    methods = set(tables.predictions.method)
    assert {"oracle", "adaptive", "hindsight"} <= methods
    study_views = {v.name for v in check_views(write_study_review(tables.predictions, tables.weights,
                                                                  tmp_path / "study.rrd"))}
    assert {f"accuracy: {m}" for m in methods} <= study_views
    assert {f"weights: {m}" for m in set(tables.weights.method)} <= study_views
    mine = replace(inputs, participant="P01", predictions=tables.predictions, weights=tables.weights)
    views = {v.name for v in check_views(write_review(mine, tmp_path / "review.rrd").path)}
    assert {f"Q-values: {m}" for m in methods - {"random_actions"}} <= views


def test_study_views_show_data(tables: dict[str, pd.DataFrame], tmp_path: Path) -> None:
    path = write_study_review(tables["predictions"], tables["weights"], tmp_path / "study.rrd")
    views = {v.name: v for v in check_views(path)}
    assert {"mean accuracy", "accuracy: paper", "weights: paper", "weights table"} <= set(views)


def test_arrow_types_are_the_sdks() -> None:
    """The Arrow types the recording declares are the ones the SDK's public API produces."""
    assert VideoSampleBatch([np.zeros(3, np.uint8)]).as_arrow_array().type == VIDEO_SAMPLE_TYPE
    strips = LineStrip2DBatch([[[0.0, 1.0], [2.0, 3.0]]]).as_arrow_array()
    assert strips.type == LINE_STRIP2D_TYPE
    columns = rr.LineStrips2D.columns(strips=pa.ListArray.from_arrays(
        pa.array([0, 2], pa.int32()), pa.FixedSizeListArray.from_arrays(
            pa.array([0, 1, 2, 3], pa.float32()), type=POINT2D_TYPE), type=LINE_STRIP2D_TYPE))
    assert len(list(columns)) == 1


def read_rrd_store(reader: RrdReader, store: object) -> dict[str, list[dict]]:
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in reader.stream(store=store):
        rows[chunk.entity_path].extend(chunk.to_record_batch().to_pylist())
    return rows


def test_rrd_verify_passes(written: ReviewResult) -> None:
    rerun = viewer.rerun_binary()
    assert rerun is not None
    done = subprocess.run([rerun, "rrd", "verify", str(written.path)], env=CI_ENV,
                          capture_output=True, text=True, timeout=60)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert "verified without error" in output
    assert "error" not in output.replace("without error", "").lower()


def test_size_is_the_video_plus_a_little(written: ReviewResult, mcaps: dict[str, Path]) -> None:
    video = sum(len(m.data) for mcap in mcaps.values() for _, m in iter_video_messages(mcap))
    assert written.bytes == written.path.stat().st_size
    assert written.bytes <= 1.2 * (video + 1_000_000)


def test_missing_parts_are_reported_and_the_rest_written(inputs: ReviewInputs, tmp_path: Path) -> None:
    study = inputs.study
    canonical = inputs.recordings[study.canonical_task]
    partial = replace(inputs, predictions=None, recordings={
        study.canonical_task: replace(canonical, detections=None, actions=None),
    })
    result = write_review(partial, tmp_path / "review.rrd")
    text = "\n".join(result.warnings)
    for expected in ("canonical: no detections", "canonical: no actions", "actual: no recording",
                     "predictions: none"):
        assert expected in text
    rows = read_rrd(result.path)
    [missing] = [r["TextDocument:text"][0] for r in rows["/review/missing"] if r.get("TextDocument:text")]
    assert all(w in missing for w in result.warnings)
    assert result.video_samples == {study.canonical_task: FRAMES["canonical"]}
    assert "/canonical/video" in rows and "/weights/paper/same_part" in rows
    assert not any(p.startswith("/predictions") for p in rows)


def test_no_mcap_still_draws_tags(inputs: ReviewInputs, tmp_path: Path) -> None:
    task = inputs.study.actual_task
    recording = replace(inputs.recordings[task], mcap=None)
    result = write_review(replace(inputs, recordings={task: recording}), tmp_path / "review.rrd")
    assert any("actual: no video MCAP" in w for w in result.warnings)
    strips = temporal(read_rrd(result.path)["/actual/video/tags"], "LineStrips2D:strips")
    assert len(strips) == recording.detections.frame.nunique()


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_mcap_is_input_error_and_nothing_written(inputs: ReviewInputs, tmp_path: Path,
                                                          damage: str) -> None:
    task = inputs.study.actual_task
    good = inputs.recordings[task].mcap
    bad = tmp_path / "bad.mcap"
    garbage(bad) if damage == "garbage" else truncate(good, bad, 0.5)
    recordings = {**inputs.recordings, task: replace(inputs.recordings[task], mcap=bad)}
    out = tmp_path / "out" / "review.rrd"
    with pytest.raises(InputError) as err:
        write_review(replace(inputs, recordings=recordings), out)
    assert str(bad) in str(err.value)
    assert not out.exists() and list(out.parent.iterdir()) == []  # no partial or temporary file


def test_rewrite_replaces_atomically(inputs: ReviewInputs, written: ReviewResult,
                                     tmp_path: Path) -> None:
    out = tmp_path / "review.rrd"
    out.write_bytes(b"old")
    bad = garbage(tmp_path / "bad.mcap")
    task = inputs.study.canonical_task
    recordings = {**inputs.recordings, task: replace(inputs.recordings[task], mcap=bad)}
    with pytest.raises(InputError):
        write_review(replace(inputs, recordings=recordings), out)
    assert out.read_bytes() == b"old"


# --------------------------------------------------------------------------- study review


def test_study_review(tables: dict[str, pd.DataFrame], tmp_path: Path) -> None:
    path = write_study_review(tables["predictions"], tables["weights"], tmp_path / "study.rrd")
    rows = read_rrd(path)
    predictions = tables["predictions"]
    for (method, participant), expected in predictions.groupby(["method", "participant"]):
        series = temporal(rows[f"/accuracy/{method}/{participant}"], "Scalars:scalars", "step")
        assert [s for s, _ in series] == sorted(expected.step)
        assert np.allclose([v[0] for _, v in series], expected.sort_values("step").accuracy)
    for method, expected in predictions.groupby("method"):
        mean = temporal(rows[f"/accuracy/{method}/mean"], "Scalars:scalars", "step")
        assert np.allclose([v[0] for _, v in mean], expected.groupby("step").accuracy.mean())
    weights = tables["weights"]
    for method in ("paper", "maxent"):
        [row] = [r for r in rows[f"/weights/{method}/back_mental"] if r.get("BarChart:values")]
        expected = weights[weights.method == method].sort_values("participant").back_mental
        assert np.allclose(tensor(row["BarChart:values"]), expected)
    assert RrdReader(path).blueprints()


# --------------------------------------------------------------------------- viewer helpers


def test_open_viewer_without_display_says_how(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(viewer.sys, "platform", "linux")
    message = viewer.open_viewer(Path("out/P04/review.rrd"), serve_command="pipeline review S --serve")
    assert "rerun --bind 127.0.0.1 out/P04/review.rrd`" in message
    assert "`pipeline review S --serve`" in message


def test_open_viewer_spawns_with_display(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    class FakePopen:
        pid = 4242

        def __init__(self, command: list[str], **kwargs: object) -> None:
            calls.append((command, kwargs["env"]["CI"]))  # type: ignore[index]

    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setattr(viewer, "rerun_binary", lambda: "/usr/bin/rerun")
    monkeypatch.setattr(viewer.subprocess, "Popen", FakePopen)
    message = viewer.open_viewer(Path("out/P04/review.rrd"))
    # its gRPC server on loopback only, its usage data off
    assert calls == [(["/usr/bin/rerun", "--bind", "127.0.0.1", "out/P04/review.rrd"], "1")]
    assert "4242" in message


def test_loopback_page_drops_external_links_and_guards_fetch() -> None:
    html = ('<html><head>\n<link rel="preconnect" href="https://fonts.googleapis.com" />\n'
            '<link\n  href="https://fonts.googleapis.com/css2?family=Inter" rel="stylesheet" />\n'
            '<link rel="icon" href="favicon.ico" /></head><body><script src="re_viewer.js"></script>'
            '</body></html>')
    page = webpage.loopback_page(html)
    assert "googleapis" not in page and 'href="favicon.ico"' in page
    assert page.index("window.fetch = ") < page.index("re_viewer.js")  # the guard runs first
    loading = webpage.loopback_page(html, "review.rrd")
    assert loading.index("window.fetch = ") < loading.index('const name = "review.rrd";') < loading.index(
        "re_viewer.js")  # the loader is in place before the viewer sets window._handle
    odd = webpage.loopback_page(html, "a</script><script>alert(1)</script>.rrd")
    assert odd.count("</script>") == loading.count("</script>")  # a name cannot end the script


@needs_proc
def test_serve_binds_loopback_only_and_serves_the_viewer_app(written: ReviewResult) -> None:
    before = {pid for pid in descendants(os.getpid()) if alive(pid)}  # the suite's own, if any
    with viewer.serve(written.path, timeout=30) as served:
        assert served.url.startswith(f"http://127.0.0.1:{served.port}/")
        secret = served.url.split("/")[3]
        data = f"http://127.0.0.1:{served.port}/{secret}/{written.path.name}"
        with urllib.request.urlopen(served.url, timeout=10) as response:
            page = response.read().decode()
            assert response.status == 200 and response.headers["Content-Security-Policy"] == webpage.CSP
        assert webpage.FETCH_GUARD in page and "fonts.googleapis.com" not in page
        # the page loads the recording from beside itself (under the secret), after the guard
        assert page.index(webpage.FETCH_GUARD) < page.index(webpage.recording_loader(written.path.name))
        assert "re_viewer.js" in page
        base = f"http://127.0.0.1:{served.port}/{secret}/"
        script = urllib.request.urlopen(base + "re_viewer.js", timeout=10).read()
        assert b"wasm_bindgen" in script and len(script) > 1000
        with urllib.request.urlopen(base + "re_viewer_bg.wasm", timeout=30) as response:
            wasm = response.read()
            assert wasm.startswith(b"\0asm") and response.headers["rerun-final-length"] == str(len(wasm))
        assert urllib.request.urlopen(data, timeout=10).read() == written.path.read_bytes()
        # One port, ours, on loopback; no other process (Rerun's was stopped once the app was read).
        assert listening([os.getpid()]) == [f"127.0.0.1:{served.port}"]
        assert not [pid for pid in descendants(os.getpid()) if alive(pid) and pid not in before]
    with pytest.raises(OSError):
        urllib.request.urlopen(served.url, timeout=10)  # stopped: the port is closed


# --------------------------------------------------------------------------- pipeline review --serve


@pytest.fixture
def served_session(written: ReviewResult, tmp_path: Path) -> tuple[Path, Path]:
    """A session folder (its videos need not exist to serve) and an out/ with its review."""
    session = tmp_path / "sessions" / PARTICIPANT
    session.mkdir(parents=True)
    (session / "session.toml").write_text(
        f'participant = "{PARTICIPANT}"\n[recordings.canonical]\nvideo = "canonical.mp4"\n'
        '[recordings.actual]\nvideo = "actual.mp4"\n')
    out = tmp_path / "out"
    (out / PARTICIPANT).mkdir(parents=True)
    shutil.copy2(written.path, out / PARTICIPANT / "review.rrd")
    return session, out


def start_serving(session: Path, out: Path) -> tuple[subprocess.Popen[str], str, list[str]]:
    """`pipeline review SESSION --serve` in its own process group; returns it, its URL, its lines."""
    command = [sys.executable, "-m", "pipeline.cli", "review", str(session), "--out", str(out), "--serve"]
    process = subprocess.Popen(command, cwd=ROOT, env={**CI_ENV, "PYTHONPATH": str(ROOT)}, text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    lines: list[str] = []
    assert process.stdout is not None
    for line in process.stdout:
        lines.append(line)
        if "127.0.0.1 only: " in line:
            return process, line.split("only: ", 1)[1].split()[0], lines
    process.wait(timeout=10)
    raise AssertionError("no URL printed: " + "".join(lines))


@needs_proc
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_serve_only_serves_and_stops_everything(served_session: tuple[Path, Path], stop: int) -> None:
    session, out = served_session
    rrd = out / PARTICIPANT / "review.rrd"
    before = (rrd.read_bytes(), rrd.stat().st_mtime_ns)
    newer = out / PARTICIPANT / "predictions.parquet"
    newer.write_bytes(b"newer than the review")
    os.utime(newer, ns=(before[1] + 10**9, before[1] + 10**9))
    process, url, lines = start_serving(session, out)
    try:
        printed = "".join(lines)
        assert f"{rrd} is older than {newer}" in printed
        refresh = hints.command("pipeline", "review", session, "--out", out)  # as the CLI prints it
        assert f"`{refresh}`" in printed  # the command that refreshes it
        with urllib.request.urlopen(url, timeout=10) as response:
            assert response.status == 200
        assert descendants(process.pid) == []  # Rerun's process lived only while its app was read
        assert listening([process.pid]) == [f"127.0.0.1:{urlsplit(url).port}"]  # one port, ours
        process.send_signal(stop)
        assert process.wait(timeout=20) == 0
        assert "stopped" in process.stdout.read()  # type: ignore[union-attr]
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert (rrd.read_bytes(), rrd.stat().st_mtime_ns) == before  # served, never rewritten


@needs_proc
def test_ctrl_c_the_moment_the_url_is_out_stops_cleanly(served_session: tuple[Path, Path]) -> None:
    """The signal handlers are in place before the server starts: Ctrl-C sent as soon as the
    URL is printed (as a person or a script may) is a clean stop, not a traceback."""
    process, _url, _lines = start_serving(*served_session)
    try:
        os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C in the terminal sends: the whole group
        assert process.wait(timeout=30) == 0
        assert "stopped (SIGINT)" in process.stdout.read()  # type: ignore[union-attr]
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)


# Runs `serve_until_stopped` (the real server replaced: nothing is served) once per function
# call its stop loop makes, with Ctrl-C raised at that call (a profile hook runs the handler
# right there, as the interpreter would if the signal came then). One call is inside an
# Event's `wait()` with its lock held: a handler that took that lock waited there for ever.
_SIGNAL_AT_EVERY_CALL = """
import contextlib, signal, sys
from pathlib import Path
from pipeline.review import viewer
viewer.serve = lambda path: contextlib.nullcontext(viewer.ServedViewer("http://127.0.0.1:9/s/"))
viewer.STOP_POLL_S = 0.001
for at in range(1, CALLS + 1):
    calls = [0]
    def hook(frame, event, arg):
        if event in ("call", "c_call"):
            calls[0] += 1
            if calls[0] == at:
                sys.setprofile(None)
                signal.raise_signal(signal.SIGINT)
    stopped = viewer.serve_until_stopped(Path("review.rrd"), on_ready=lambda _s: sys.setprofile(hook))
    assert stopped == "stopped (SIGINT)", stopped
print("stopped every time")
"""


def test_a_stop_signal_at_any_point_of_the_serve_loop_stops_it() -> None:
    script = _SIGNAL_AT_EVERY_CALL.replace("CALLS", "40")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env={**CI_ENV, "PYTHONPATH": str(ROOT)},
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "stopped every time"


@needs_proc
def test_study_serve_only_serves(tables: dict[str, pd.DataFrame], tmp_path: Path) -> None:
    """`pipeline review --study OUT --serve` serves OUT/study/study.rrd as it is: older than
    its tables it says so and how to refresh it, and the file stays byte for byte."""
    folder = tmp_path / "out" / "study"
    folder.mkdir(parents=True)
    rrd = write_study_review(tables["predictions"], tables["weights"], folder / "study.rrd")
    before = (rrd.read_bytes(), rrd.stat().st_mtime_ns)
    for name in ("predictions", "weights"):
        tables[name].to_parquet(folder / f"{name}.parquet")
        os.utime(folder / f"{name}.parquet", ns=(before[1] + 10**9, before[1] + 10**9))
    command = [sys.executable, "-m", "pipeline.cli", "review", "--study", str(tmp_path / "out"), "--serve"]
    process = subprocess.Popen(command, cwd=ROOT, env={**CI_ENV, "PYTHONPATH": str(ROOT)}, text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        lines = []
        for line in process.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if "127.0.0.1 only: " in line:
                break
        printed = "".join(lines)
        assert f"{rrd} is older than {folder / 'predictions.parquet'} (and 1 more)" in printed, printed
        assert f"`{hints.command('pipeline', 'review', '--study', tmp_path / 'out')}`" in printed
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert (rrd.read_bytes(), rrd.stat().st_mtime_ns) == before


@needs_proc
def test_killed_cli_leaves_no_port_open(served_session: tuple[Path, Path]) -> None:
    """A `kill -9` of the command while it serves: nothing of its group is left, so no port.
    (Rerun's process, killed with the command while the app is read: tests/test_review_serving.py,
    test_the_rerun_process_serves_only_the_app_briefly_and_dies_with_the_command.)"""
    process, url, _lines = start_serving(*served_session)
    try:
        assert descendants(process.pid) == []
        process.kill()  # SIGKILL: no handler runs
        process.wait(timeout=10)
        with pytest.raises(ProcessLookupError):
            os.killpg(process.pid, 0)  # its session's group (start_new_session): empty
        with pytest.raises(OSError):
            urllib.request.urlopen(url, timeout=10)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)


def test_serve_without_a_review_says_what_to_run(served_session: tuple[Path, Path],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    session, out = served_session
    (out / PARTICIPANT / "review.rrd").unlink()
    assert main(["review", str(session), "--out", str(out), "--serve"]) == 2
    err = capsys.readouterr().err
    rrd = out / PARTICIPANT / "review.rrd"
    refresh = hints.command("pipeline", "review", session, "--out", out)
    assert err.startswith(f"error: {rrd}: missing: run `{refresh}` first")
    assert list((out / PARTICIPANT).iterdir()) == []  # nothing written


def test_open_without_display_says_how_and_exits_0(tables: dict[str, pd.DataFrame], tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    for name in ("predictions", "weights"):
        tables[name].to_parquet(tmp_path / f"{name}.parquet")
    assert main(["review", "--study", str(tmp_path), "--open"]) == 0
    printed = capsys.readouterr().out
    assert "no display" in printed and f"rerun --bind 127.0.0.1 {tmp_path / 'study.rrd'}`" in printed
    assert f"`{hints.command('pipeline', 'review', '--study', tmp_path, '--serve')}`" in printed
