"""The rig contract in sessions/study.toml: typed load and key-path errors."""

from __future__ import annotations

from typing import Any

import pytest

from pipeline.model.errors import InputError
from pipeline.model.rig import PlaceSignature, Rig, ToolSignature, parse_rig
from pipeline.model.study import Study
from tests.helpers import base_document


def test_rig_loads_all_tags_and_signatures(rig: Rig) -> None:
    assert rig.tag_family == "tag36h11"
    assert (rig.corner_tag_size_cm, rig.object_tag_size_cm) == (6.0, 4.0)
    assert {c.id: c.center for c in rig.corners} == {
        0: (4.0, 4.0), 1: (116.0, 4.0), 2: (116.0, 76.0), 3: (4.0, 76.0)}
    assert rig.zone_of(39.9, 10) == "storage" and rig.zone_of(40.0, 10) == "workbench"
    t = rig.thresholds
    assert (t.place_radius_cm, t.tool_radius_cm, t.still_speed_cm_s) == (20.0, 5.0, 2.0)
    assert (t.still_min_s, t.tool_dwell_s, t.max_gap_s) == (1.0, 2.0, 0.5)
    canonical, actual = rig.tasks["canonical"], rig.tasks["actual"]
    assert sorted(canonical.tag_ids) == list(range(10, 17))
    assert sorted(actual.tag_ids) == list(range(20, 35))
    assert [o.id for o in canonical.fixed] == [10, 11]
    assert [o.id for o in actual.fixed] == [20, 32]
    assert canonical.signatures[3] == ToolSignature(3, 16, (12,))
    assert canonical.signatures[5] == PlaceSignature(5, (15,), 10)
    assert actual.signatures[2] == PlaceSignature(2, (23, 24, 25, 26), 21)
    assert actual.signatures[4] == ToolSignature(4, 33, (23, 24, 25, 26))
    assert actual.signatures[7] == ToolSignature(7, 34, (32,))
    assert [s.action for s in actual.signatures] == list(range(8))


def _broken(study: Study, edit: Any) -> InputError:
    document = base_document()
    edit(document["rig"])
    with pytest.raises(InputError) as caught:
        parse_rig(document, study.tasks, "study.toml")
    return caught.value


def _set(path: list[Any], value: Any) -> Any:
    def edit(rig: dict[str, Any]) -> None:
        node = rig
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return edit


@pytest.mark.parametrize(("path", "value", "where", "message"), [
    (["tasks", "actual", "signatures", 3, "anchor"], 99,
     "rig.tasks.actual.signatures[3].anchor", "unknown tag 99"),
    (["tasks", "actual", "storage", 1, "id"], 21,
     "rig.tasks.actual.storage[1].id", "duplicate tag id 21"),
    (["tasks", "canonical", "fixed", 0, "id"], 2,
     "rig.tasks.canonical.fixed[0].id", "duplicate tag id 2"),
    (["tasks", "actual", "signatures", 0, "action"], 42,
     "rig.tasks.actual.signatures[0].action", "no action 42"),
    (["tasks", "actual", "signatures", 1, "action"], 0,
     "rig.tasks.actual.signatures[1].action", "duplicate signature"),
    (["tasks", "actual", "signatures", 4, "tool"], 21,
     "rig.tasks.actual.signatures[4].tool", "expected ['tool']"),
    (["tasks", "actual", "signatures", 2, "objects"], [23, 24],
     "rig.tasks.actual.signatures[2].objects", "repeats 4 times"),
    (["tasks", "canonical", "fixed", 0, "position"], [10.0, 30.0],
     "rig.tasks.canonical.fixed[0].position", "not on the workbench"),
    (["thresholds", "tool_radius_cm"], "five", "rig.thresholds.tool_radius_cm", "not of type"),
    (["corners", 1, "id"], 0, "rig.corners[1].id", "duplicate tag id 0"),
    (["zones", "storage"], [0.0, 0.0, 50.0, 80.0], "rig.zones", "overlap"),
])
def test_bad_rig_entries_name_the_key(study: Study, path: list[Any], value: Any, where: str,
                                      message: str) -> None:
    error = _broken(study, _set(path, value))
    assert error.where == where
    assert message in error.message


def test_missing_signature_and_unknown_task(study: Study) -> None:
    error = _broken(study, lambda rig: rig["tasks"]["actual"]["signatures"].pop())
    assert error.where == "rig.tasks.actual.signatures"
    assert "no signature for action 7" in error.message
    error = _broken(study, lambda rig: rig["tasks"].update(bogus=rig["tasks"]["canonical"]))
    assert error.where == "rig.tasks.bogus"


def test_schema_rejects_malformed_signatures(study: Study) -> None:
    error = _broken(study, lambda rig: rig["tasks"]["canonical"]["signatures"][0].pop("anchor"))
    assert error.where == "rig.tasks.canonical.signatures[0]"
    assert "anchor" in error.message
    error = _broken(study, _set(["tasks", "canonical", "signatures", 3, "anchor"], 10))
    # a tool signature with a place key: reported at the signature
    assert error.where == "rig.tasks.canonical.signatures[3]"
    assert "does not allow 10" in error.message


def test_missing_rig_table(study: Study) -> None:
    document = {k: v for k, v in base_document().items() if k != "rig"}
    with pytest.raises(InputError) as caught:
        parse_rig(document, study.tasks)
    assert caught.value.where == "rig"
