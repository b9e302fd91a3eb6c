"""The detect stage: AprilTags per video frame -> detections, table homography, quality.

`detect_recording` = `plan_chunks` + `detect_chunk` for every chunk (in `workers`
local processes, `pipeline.detect.pool`) + `merge_chunks`; it reads the MCAP and
writes nothing but, when given `spill_dir`, its chunk results there (removed by
`DetectResult.close()`). `write_detections` is the I/O edge (detections.parquet
plus the `/tags/detections` and `/tags/annotations` channels in the recording's
MCAP), streamed chunk by chunk, so a long recording is never whole in memory.

Speed: chunks are keyframe-aligned spans of `chunk_s` seconds of video, decoded and
searched independently; within a chunk, full-frame detector passes run every
`full_frame_every` frames (sooner and more often while a tag is missing) and the
frames in between search only crops around the tracked tags, packed into one mosaic
per frame; a resting tag whose crop has not changed keeps its last detection
(`pipeline.detect.search`). The tracking state restarts at each chunk and
rejections and the homography are computed afterwards on all rows together
(`pipeline.detect.merge`), so the result does not depend on the number of workers.
"""

from __future__ import annotations

import contextlib
import itertools
import json
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from pipeline.detect.chunks import ChunkResult, ChunkSpec, detect_chunk, known_tags, plan_chunks
from pipeline.detect.homography import segment_index
from pipeline.detect.merge import CODES, DetectResult, homography_params, merge_chunks
from pipeline.detect.pool import run_chunks
from pipeline.detect.search import CENTER, CORNERS, CX, CY, MARGIN
from pipeline.detect.spill import SpilledChunks
from pipeline.detect.vetting import REASONS, classify, mark_duplicates, teleports
from pipeline.io.atomic import atomic_path
from pipeline.io.layout import ANNOTATIONS_TOPIC, DETECTIONS_METADATA, DETECTIONS_TOPIC
from pipeline.io.mcap_rewrite import encode_json, encoded_json_channel, encoded_protobuf_channel, rewrite_mcap
from pipeline.io.mcap_video import read_calibration
from pipeline.io.processes import made_in_child, signals_held
from pipeline.io.tables import TableWriter
from pipeline.model.detector import DetectorConfig
from pipeline.model.study import Study

__all__ = ["ANNOTATIONS_TOPIC", "DETECTIONS_TOPIC", "REASONS", "ChunkResult", "ChunkSpec", "DetectResult",
           "DetectorConfig", "classify", "detect_chunk", "detect_recording", "homography_params",
           "mark_duplicates", "merge_chunks", "plan_chunks", "teleports", "write_detections"]

Progress = Callable[[int, int | None], None]
# runner(job, specs, *, workers, progress) -> the chunks' results in plan order (`run_chunks`)
ChunkRunner = Callable[..., Iterator[ChunkResult]]


def detect_recording(mcap_path: str | Path, study: Study, *, task: str, participant: str,
                     config: DetectorConfig | None = None, workers: int = 2,
                     progress: Progress | None = None, spill_dir: str | Path | None = None,
                     runner: ChunkRunner | None = None) -> DetectResult:
    """Detect, track and vet every tag of one recording.

    `config` defaults to the study's `[detector]` table. The chunks of
    `plan_chunks(mcap, chunk_s=config.chunk_s)` run in `workers` local processes
    (here, one after the other, when 1); the result is the same for any `workers`.
    The camera's intrinsics, when ingest recorded them, undistort the tag positions.
    With `spill_dir`, chunk results go to a private folder there instead of memory;
    call `result.close()` when done with the result. `runner` replaces the local processes
    (`run_chunks`'s signature; a study run's submits each chunk as a Dask task).
    """
    config = config or study.detector
    mcap_path = Path(mcap_path)
    known_tags(study, task)  # no rig, unknown task: fail before any work
    specs = plan_chunks(mcap_path, chunk_s=config.chunk_s)
    camera = read_calibration(mcap_path)  # the manifest's [camera], as ingest recorded it
    job = partial(detect_chunk, mcap_path, study=study, task=task, config=config)
    chunks: list[ChunkResult] | SpilledChunks = []
    try:
        if spill_dir is not None:
            # a Ctrl-C landing while the folder is made acts once `chunks` holds it (removed below)
            with signals_held():
                chunks = SpilledChunks(spill_dir, mcap_path.stem)
        results = (runner or run_chunks)(job, specs, workers=max(1, workers), progress=progress)
        with contextlib.closing(results):
            for chunk in results:
                chunks.append(chunk)
        return merge_chunks(mcap_path, chunks, study, task=task, participant=participant, config=config,
                            camera=camera)
    except BaseException:
        if isinstance(chunks, SpilledChunks):
            chunks.close()
        raise


# --------------------------------------------------------------------------- writing


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


_GREEN = Color(r=0.1, g=0.9, b=0.2, a=1.0)
_RED = Color(r=1.0, g=0.2, b=0.1, a=1.0)
_LABEL_BG = Color(r=0.0, g=0.0, b=0.0, a=0.6)
_WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)
_LOOP = PointsAnnotation.Type.LINE_LOOP


def frame_messages(result: DetectResult) -> Iterator[tuple[int, dict[str, Any], ImageAnnotations]]:
    """(t_ns, `/tags/detections` message, foxglove.ImageAnnotations) for every frame, chunk by
    chunk: each chunk's columns become Python values once (per-detection numpy calls cost more
    than the messages), no per-frame DataFrames.

    The JSON message follows schemas/mcap/tag_detections.schema.json; the annotations are tag
    outlines and id labels, rejected ones in red with their reason.
    """
    which = segment_index(result.homographies, np.arange(len(result.frame_times_ns))).tolist()
    for k in range(len(result.chunks)):
        chunk, code = result.chunks[k], result.codes[k]
        spec = chunk.spec
        xy = result.table_xy(k)   # from the undistorted points, when the camera is known
        table = [None if x != x else [x, y] for x, y in xy.tolist()]  # NaN: no homography
        corners = chunk.values[:, CORNERS].reshape(-1, 4, 2).round(3).tolist()
        ids, hamming = chunk.ids.tolist(), chunk.hamming.tolist()
        cx, cy = chunk.values[:, CX].tolist(), chunk.values[:, CY].tolist()
        centers = chunk.values[:, CENTER].round(3).tolist()
        margin = chunk.values[:, MARGIN].round(3).tolist()
        reasons = [None if c == 0 else CODES[c] for c in code.tolist()]
        bounds = np.searchsorted(chunk.frames, np.arange(spec.start_frame, spec.stop_frame + 1)).tolist()
        times = chunk.times_ns.tolist()
        for i, frame in enumerate(range(spec.start_frame, spec.stop_frame)):
            t_ns = times[i]
            rows = range(bounds[i], bounds[i + 1])
            detections = [{"id": ids[r], "corners": corners[r], "center": centers[r],
                           "decision_margin": margin[r], "hamming": hamming[r], "table_cm": table[r],
                           "accepted": reasons[r] is None, "reject_reason": reasons[r]} for r in rows]
            stamp = Timestamp()
            stamp.FromNanoseconds(t_ns)
            annotations = ImageAnnotations()
            points, texts = annotations.points, annotations.texts
            for r in rows:
                accepted = reasons[r] is None
                colour = _GREEN if accepted else _RED
                outline = points.add(timestamp=stamp, type=_LOOP, outline_color=colour, thickness=2.0)
                for x, y in corners[r]:
                    outline.points.add(x=x, y=y)
                texts.add(timestamp=stamp, position=Point2(x=cx[r], y=cy[r]),
                          text=str(ids[r]) if accepted else f"{ids[r]} {reasons[r]}", font_size=14.0,
                          text_color=colour if accepted else _WHITE, background_color=_LABEL_BG)
            yield t_ns, {"timestamp": _stamp(t_ns), "frame": frame, "homography_segment": which[frame],
                         "detections": detections}, annotations


def detection_messages(result: DetectResult) -> Iterator[tuple[int, dict[str, Any]]]:
    """One `/tags/detections` message per frame (schemas/mcap/tag_detections.schema.json)."""
    return ((t, message) for t, message, _ in frame_messages(result))


def annotation_messages(result: DetectResult) -> Iterator[tuple[int, ImageAnnotations]]:
    """One foxglove.ImageAnnotations per frame: tag outlines and id labels (rejected in red)."""
    return ((t, message) for t, _, message in frame_messages(result))


def write_detections(mcap_path: str | Path, result: DetectResult, parquet_path: str | Path,
                     *, provenance: dict[str, Any], workers: int = 1) -> None:
    """detections.parquet into its temporary file (checked against the schema batch by
    batch, in row groups), both channels and a summary record into the MCAP, then the
    Parquet file renamed into place: it is what the up-to-date check reads, so it is
    committed last, and a schema failure leaves the MCAP untouched. With `workers` > 1 the
    channels' messages are made in a child process while this one copies the recording
    (`made_in_child`): the same bytes, in 1.4 s instead of 2.0 for 113 s of 720p video.
    """
    with atomic_path(parquet_path) as tmp:
        with TableWriter("detections", tmp, provenance=provenance) as writer:
            for table in result.tables():
                writer.write(table)
        _write_channels(Path(mcap_path), result, workers=workers)


def encoded_frame_messages(result: DetectResult) -> Iterator[tuple[int, bytes, bytes]]:
    """`frame_messages` as the channels' payloads: (t_ns, JSON, serialized ImageAnnotations)."""
    for t_ns, message, drawn in frame_messages(result):
        yield t_ns, encode_json(message), drawn.SerializeToString()


def _write_channels(mcap_path: Path, result: DetectResult, *, workers: int = 1) -> None:
    summary = {"participant": result.participant, "task": result.task,
               "frames": str(result.quality["frames"]),
               "homographies": json.dumps([s.as_dict() for s in result.homographies]),
               "rejected": json.dumps(result.quality["rejected"])}
    # making and encoding the messages is about half the rewrite's work: in a child beside it
    frames = (made_in_child(partial(encoded_frame_messages, result)) if workers > 1
              else encoded_frame_messages(result))
    # one pass makes both channels' messages; the rewrite takes them in time order, so the
    # tee holds about one frame's
    detections, annotations = itertools.tee(frames, 2)
    rewrite_mcap(mcap_path,
                 add=[encoded_json_channel(DETECTIONS_TOPIC, "tag_detections",
                                           ((t, m) for t, m, _ in detections)),
                      encoded_protobuf_channel(ANNOTATIONS_TOPIC, ImageAnnotations,
                                               ((t, a) for t, _, a in annotations))],
                 metadata={DETECTIONS_METADATA: summary})
