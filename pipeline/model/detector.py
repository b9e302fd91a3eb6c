"""The detector's parameters: `[detector]` of study.toml, every key optional."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from pipeline.model.errors import InputError


@dataclass(frozen=True)
class DetectorConfig:
    """`[detector]` of study.toml; every key optional."""

    quad_decimate: float = 2.0        # 4 cm tags are ~45 px at 1080p: decimation 2 still decodes
    scale_with_resolution: bool = True  # 2160 lines and more: decimate (and align crops) 2x more
    quad_sigma: float = 0.0
    refine_edges: bool = True
    decode_sharpening: float = 0.25
    threads: int = 1                  # only 1: the library's thread pool races (schemas/study.schema.json)
    full_frame_every: int = 30        # frames between full-frame passes
    min_full_gap: int = 5             # a tag going missing forces a full pass this soon
    lost_full_every: int = 10         # while any tag is missing, full passes this often
    roi_scale: float = 1.6            # crop side in tag sides (tag + quiet zone + slack)
    roi_margin_px: float = 16.0       # plus this on every side
    max_motion_px: float = 120.0      # cap on the predicted motion added to a crop
    mosaic_width: int = 1024
    reuse_max_diff: float = 6.0       # grey levels: a resting tag's unchanged crop keeps its detection
    min_decision_margin: float = 25.0
    max_hamming: int = 1
    max_speed_cm_s: float = 300.0     # a hand does not move a tag faster than this
    max_teleport_frames: int = 3      # a jump away and back within this many sightings
    inlier_px: float = 4.0
    bump_px: float = 6.0
    bump_min_frames: int = 10
    bump_min_tags: int = 2
    chunk_s: float = 10.0             # video seconds per detection chunk (tracking restarts at each)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def parse_detector(document: dict[str, Any], path: str | Path) -> DetectorConfig:
    """The `[detector]` table (the schema has checked the types); defaults if absent."""
    raw = document.get("detector", {})
    known = {f.name for f in fields(DetectorConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise InputError(path, f"detector.{unknown[0]}", "unknown key")
    return DetectorConfig(**{key: type(getattr(DetectorConfig, key))(value) for key, value in raw.items()})
