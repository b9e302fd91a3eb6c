"""The overhead-camera rig contract (`[rig]` of `sessions/study.toml`), typed.

Everything is in table-plane centimetres: x to the right, y down, as seen from
the camera. The schema checks shapes; this module checks cross references
(unknown or duplicate tags, signatures that do not match the task's actions).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pipeline.model.errors import InputError
from pipeline.model.schemas import validate

if TYPE_CHECKING:
    from pipeline.model.study import TaskSpec

Point = tuple[float, float]


@dataclass(frozen=True)
class Zone:
    """An axis-aligned rectangle [x0, x1) x [y0, y1)."""

    name: str
    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x < self.x1 and self.y0 <= y < self.y1

    def overlaps(self, other: Zone) -> bool:
        return (self.x0 < other.x1 and other.x0 < self.x1
                and self.y0 < other.y1 and other.y0 < self.y1)


@dataclass(frozen=True)
class CornerTag:
    id: int
    center: Point


@dataclass(frozen=True)
class Thresholds:
    """Defaults of the action signatures."""

    place_radius_cm: float
    tool_radius_cm: float
    still_speed_cm_s: float
    still_min_s: float
    tool_dwell_s: float
    max_gap_s: float


@dataclass(frozen=True)
class FixedObject:
    """An object fixed on the workbench for the whole session."""

    id: int
    name: str
    position: Point


@dataclass(frozen=True)
class StorageObject:
    """An object that starts in storage; parts get placed, tools get used."""

    id: int
    name: str
    kind: Literal["part", "tool"]


@dataclass(frozen=True)
class PlaceSignature:
    """One of `objects` leaves storage and comes to rest near `anchor`."""

    action: int
    objects: tuple[int, ...]
    anchor: int
    kind: Literal["place"] = "place"


@dataclass(frozen=True)
class ToolSignature:
    """`tool` dwells on one of `targets` (each target worked on once)."""

    action: int
    tool: int
    targets: tuple[int, ...]
    kind: Literal["tool"] = "tool"


Signature = PlaceSignature | ToolSignature


@dataclass(frozen=True)
class RigTask:
    key: str
    fixed: tuple[FixedObject, ...]
    storage: tuple[StorageObject, ...]
    signatures: tuple[Signature, ...]  # indexed by action id

    @property
    def tag_ids(self) -> tuple[int, ...]:
        """Every object tag of the task (corner tags excluded)."""
        return tuple(o.id for o in self.fixed) + tuple(o.id for o in self.storage)

    def signature(self, action: int) -> Signature:
        return self.signatures[action]

    def name_of(self, tag: int) -> str:
        for obj in (*self.fixed, *self.storage):
            if obj.id == tag:
                return obj.name
        raise KeyError(tag)


@dataclass(frozen=True)
class Rig:
    table_size_cm: Point
    tag_family: str
    corner_tag_size_cm: float
    object_tag_size_cm: float
    quiet_zone_cm: float
    corners: tuple[CornerTag, ...]
    storage: Zone
    workbench: Zone
    thresholds: Thresholds
    tasks: dict[str, RigTask]
    source: Path | None = None

    @property
    def corner_ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.corners)

    def for_task(self, key: str) -> RigTask:
        """The rig of one task; InputError when the study declares none for it."""
        if key not in self.tasks:
            raise InputError(self.source or "study.toml", f"rig.tasks.{key}", f"no rig for task '{key}'")
        return self.tasks[key]

    def zone_of(self, x: float, y: float) -> str | None:
        """'storage', 'workbench' or None (off both zones)."""
        for zone in (self.storage, self.workbench):
            if zone.contains(x, y):
                return zone.name
        return None


def parse_rig(document: dict[str, Any], tasks: dict[str, TaskSpec],
              path: str | Path = "study.toml") -> Rig:
    """Validate the `rig` table of a parsed study document against its tasks."""
    if "rig" not in document:
        raise InputError(path, "rig", "missing [rig] table")
    validate(document, "study.schema.json", path)
    raw = document["rig"]
    width, height = (float(v) for v in raw["table_size_cm"])
    table = Zone("table", 0.0, 0.0, width, height)
    corners = _parse_corners(raw["corners"], table, path)
    storage, workbench = _parse_zones(raw["zones"], table, path)
    unknown = sorted(set(raw["tasks"]) - set(tasks))
    if unknown:
        raise InputError(path, f"rig.tasks.{unknown[0]}",
                         f"unknown task '{unknown[0]}' (tasks: {sorted(tasks)})")
    # A task without a rig table is fine until a video of it is detected or segmented
    # (hand-annotated demonstrations need none); those stages name the missing table.
    reserved = {c.id for c in corners}
    rig_tasks = {key: _parse_task(key, raw["tasks"][key], tasks[key], reserved, workbench, path)
                 for key in tasks if key in raw["tasks"]}
    return Rig(
        table_size_cm=(width, height),
        tag_family=raw["tag_family"],
        corner_tag_size_cm=float(raw["corner_tag_size_cm"]),
        object_tag_size_cm=float(raw["object_tag_size_cm"]),
        quiet_zone_cm=float(raw.get("quiet_zone_cm", 1.0)),
        corners=corners,
        storage=storage,
        workbench=workbench,
        thresholds=Thresholds(**{k: float(v) for k, v in raw["thresholds"].items()}),
        tasks=rig_tasks,
        source=Path(path),
    )


def _point(value: list[float]) -> Point:
    return float(value[0]), float(value[1])


def _parse_corners(raw: list[dict[str, Any]], table: Zone,
                   path: str | Path) -> tuple[CornerTag, ...]:
    seen: set[int] = set()
    corners = []
    for i, item in enumerate(raw):
        if item["id"] in seen:
            raise InputError(path, f"rig.corners[{i}].id", f"duplicate tag id {item['id']}")
        seen.add(item["id"])
        center = _point(item["center"])
        if not table.contains(*center):
            raise InputError(path, f"rig.corners[{i}].center", f"{list(center)} is off the table")
        corners.append(CornerTag(item["id"], center))
    return tuple(corners)


def _parse_zones(raw: dict[str, list[float]], table: Zone, path: str | Path) -> tuple[Zone, Zone]:
    zones = []
    for name in ("storage", "workbench"):
        x0, y0, x1, y1 = (float(v) for v in raw[name])
        if not (x0 < x1 and y0 < y1):
            raise InputError(path, f"rig.zones.{name}",
                             "expected [x0, y0, x1, y1] with x0 < x1, y0 < y1")
        if x0 < table.x0 or y0 < table.y0 or x1 > table.x1 or y1 > table.y1:
            raise InputError(path, f"rig.zones.{name}", "zone reaches off the table")
        zones.append(Zone(name, x0, y0, x1, y1))
    if zones[0].overlaps(zones[1]):
        raise InputError(path, "rig.zones", "storage and workbench overlap")
    return zones[0], zones[1]


def _parse_task(key: str, raw: dict[str, Any], spec: TaskSpec, reserved: set[int],
                workbench: Zone, path: str | Path) -> RigTask:
    where = f"rig.tasks.{key}"
    seen = set(reserved)
    fixed = []
    for i, item in enumerate(raw["fixed"]):
        _claim(seen, item["id"], f"{where}.fixed[{i}].id", path)
        position = _point(item["position"])
        if not workbench.contains(*position):
            raise InputError(path, f"{where}.fixed[{i}].position",
                             f"{list(position)} is not on the workbench")
        fixed.append(FixedObject(item["id"], item["name"], position))
    storage = []
    for i, item in enumerate(raw["storage"]):
        _claim(seen, item["id"], f"{where}.storage[{i}].id", path)
        storage.append(StorageObject(item["id"], item["name"], item["kind"]))
    kinds = {o.id: "fixed" for o in fixed} | {o.id: o.kind for o in storage}
    by_action: dict[int, Signature] = {}
    for i, item in enumerate(raw["signatures"]):
        at = f"{where}.signatures[{i}]"
        action = item["action"]
        if action >= spec.n_actions:
            raise InputError(path, f"{at}.action",
                             f"task '{key}' has no action {action} (ids 0..{spec.n_actions - 1})")
        if action in by_action:
            raise InputError(path, f"{at}.action", f"duplicate signature for action {action}")
        repetitions = spec.actions[action].repetitions
        by_action[action] = _parse_signature(item, at, kinds, repetitions, path)
    for action in spec.actions:
        if action.id not in by_action:
            raise InputError(path, f"{where}.signatures",
                             f"no signature for action {action.id} '{action.name}'")
    signatures = tuple(by_action[a.id] for a in spec.actions)
    return RigTask(key, tuple(fixed), tuple(storage), signatures)


def _claim(seen: set[int], tag: int, where: str, path: str | Path) -> None:
    if tag in seen:
        raise InputError(path, where, f"duplicate tag id {tag}")
    seen.add(tag)


def _parse_signature(item: dict[str, Any], at: str, kinds: dict[int, str], repetitions: int,
                     path: str | Path) -> Signature:
    if item["kind"] == "place":
        objects = tuple(item["objects"])
        for j, tag in enumerate(objects):
            _expect_kind(kinds, tag, {"part"}, f"{at}.objects[{j}]", path)
        _expect_kind(kinds, item["anchor"], {"part", "fixed"}, f"{at}.anchor", path)
        if item["anchor"] in objects:
            raise InputError(path, f"{at}.anchor", "an object cannot be its own anchor")
        _expect_enough(len(objects), repetitions, f"{at}.objects", path)
        return PlaceSignature(item["action"], objects, item["anchor"])
    _expect_kind(kinds, item["tool"], {"tool"}, f"{at}.tool", path)
    targets = tuple(item["targets"])
    for j, tag in enumerate(targets):
        _expect_kind(kinds, tag, {"part", "fixed"}, f"{at}.targets[{j}]", path)
    _expect_enough(len(targets), repetitions, f"{at}.targets", path)
    return ToolSignature(item["action"], item["tool"], targets)


def _expect_kind(kinds: dict[int, str], tag: int, allowed: set[str], where: str,
                 path: str | Path) -> None:
    kind = kinds.get(tag)
    if kind is None:
        raise InputError(path, where, f"unknown tag {tag}")
    if kind not in allowed:
        raise InputError(path, where, f"tag {tag} is a {kind} object, expected {sorted(allowed)}")


def _expect_enough(count: int, repetitions: int, where: str, path: str | Path) -> None:
    # each listed object is used once, so every repetition needs its own
    if count < repetitions:
        raise InputError(path, where,
                         f"the action repeats {repetitions} times but lists only {count} tags")
