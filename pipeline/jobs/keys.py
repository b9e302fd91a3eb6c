"""Up-to-date keys: everything a stage's output depends on.

An output is current when the provenance it carries names the same inputs (by SHA-256)
and the same parameters as the stage would use now. The parameters of every stage hold,
besides its options, a digest of the study/rig configuration it reads (only the parts it
reads, so tuning the segmentation thresholds does not redo the detections) and the stage's
`ALGORITHM_VERSION` (declared in the stage package, bumped when its results change; the
package version is not part of the key, so a release does not redo every detection).

| stage    | inputs                                   | parameters                                        |
|----------|------------------------------------------|---------------------------------------------------|
| ingest   | the video (file or image folder)         | participant, task, start time, clip, image fps,   |
|          |                                          | camera intrinsics, version                        |
| detect   | the ingest key of the recording's MCAP   | [detector], rig corners and the task's tag ids,   |
|          |                                          | version                                           |
| segment  | detections.parquet, detect.json, the     | corrections.toml, rig zones, thresholds and the   |
|          | ingest key                               | task's objects and signatures, the task, version  |
| transfer | questionnaire, session manifest, both    | trials, seed, methods, ..., both tasks and the    |
|          | demonstrations (actions or CSV)          | questionnaire mapping, join and transfer versions |

The ingest key of an MCAP (the digest of its ingest provenance) stands for its video: the
MCAP file itself changes as later stages add their channels.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

from pipeline.io.layout import PROVENANCE_METADATA
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.model.session import Recording, Session
from pipeline.model.study import Study


def digest(value: Any) -> str:
    """SHA-256 of a JSON rendering of `value` (dataclasses as dicts, keys sorted)."""
    def plain(item: Any) -> Any:
        if dataclasses.is_dataclass(item) and not isinstance(item, type):
            return {f.name: plain(getattr(item, f.name)) for f in dataclasses.fields(item)}
        if isinstance(item, dict):
            return {str(k): plain(v) for k, v in item.items()}
        if isinstance(item, list | tuple):
            return [plain(v) for v in item]
        return item

    text = json.dumps(plain(value), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def normalised(parameters: dict[str, Any]) -> dict[str, Any]:
    """Parameters as they read back from JSON (tuples become lists), for comparison."""
    return json.loads(json.dumps(parameters))


def matches(record: dict[str, Any], inputs: dict[str, str], parameters: dict[str, Any]) -> bool:
    """A provenance record made from `inputs` (name -> sha256) with `parameters`."""
    digests = {name: entry.get("sha256") for name, entry in record.get("inputs", {}).items()}
    return digests == inputs and record.get("parameters") == normalised(parameters)


# ---------------------------------------------------------------- ingest


def ingest_parameters(session: Session, task: str, recording: Recording) -> dict[str, Any]:
    from pipeline.ingest import ALGORITHM_VERSION

    camera = session.camera
    return {
        "participant": session.participant, "task": task,
        "start_time_ns": recording.start_time_ns,
        "clip_s": list(recording.clip) if recording.clip else None,
        "image_fps": (recording.fps or 30.0) if recording.video and recording.video.is_dir() else None,
        "camera": dataclasses.asdict(camera) if camera else None,
        "algorithm_version": ALGORITHM_VERSION,
    }


def mcap_provenance(mcap: Path) -> dict[str, Any]:
    """The ingest provenance an MCAP carries ({} if it has none: made by an older version)."""
    record = read_recording_metadata(mcap, PROVENANCE_METADATA)
    return json.loads(record["json"]) if "json" in record else {}


def ingest_key(mcap: Path) -> str:
    """What the MCAP's video was made from: the digest of its ingest inputs and parameters."""
    record = mcap_provenance(mcap)
    inputs = {name: entry.get("sha256") for name, entry in record.get("inputs", {}).items()}
    return digest({"inputs": inputs, "parameters": record.get("parameters")})


# ---------------------------------------------------------------- detect, segment, transfer


def detect_parameters(study: Study, task: str) -> dict[str, Any]:
    from pipeline.detect import ALGORITHM_VERSION

    rig = study.require_rig()
    used = {"tag_family": rig.tag_family, "corners": rig.corners, "tags": rig.for_task(task).tag_ids}
    return {"detector": study.detector.as_dict(), "rig_sha256": digest(used),
            "algorithm_version": ALGORITHM_VERSION}


def segment_parameters(study: Study, task: str, corrections_sha256: str | None) -> dict[str, Any]:
    from pipeline.segment import ALGORITHM_VERSION

    rig = study.require_rig()
    used = {"storage": rig.storage, "workbench": rig.workbench, "thresholds": rig.thresholds,
            "task": rig.for_task(task), "actions": study.tasks[task]}
    return {"corrections_sha256": corrections_sha256, "rig_sha256": digest(used),
            "algorithm_version": ALGORITHM_VERSION}


def transfer_parameters(study: Study, options: dict[str, Any]) -> dict[str, Any]:
    from pipeline.join import ALGORITHM_VERSION as JOIN_VERSION
    from pipeline.transfer import ALGORITHM_VERSION as TRANSFER_VERSION

    used = {"canonical": study.canonical, "actual": study.actual, "questionnaire": study.questionnaire}
    return {**options, "study_sha256": digest(used),
            "algorithm_version": {"join": JOIN_VERSION, "transfer": TRANSFER_VERSION}}
