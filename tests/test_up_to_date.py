"""Resumability keyed on everything an output depends on: change any input,
parameter, study/rig configuration or stage algorithm version and that stage (and what reads
it) reruns; change nothing and every stage is skipped."""

from __future__ import annotations

import copy
import csv
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import av
import pandas as pd
import pytest

import pipeline.detect
import pipeline.ingest
import pipeline.join
import pipeline.segment
import pipeline.transfer
from pipeline.io.mcap_video import read_recording_metadata
from pipeline.jobs import Context, Key, Options, detect_session, ingest_session, make, segment_session
from pipeline.model.session import load_session
from pipeline.model.study import Study, parse_study
from pipeline.simulate.study import simulate_study
from pipeline.transfer import TransferConfig
from tests.builders import demonstration_csv
from tests.helpers import ROOT

STAGES = ("ingest", "detect", "segment", "transfer")
ALL = dict.fromkeys(STAGES, "written")
NONE = dict.fromkeys(STAGES, "up to date")
MANIFEST = ('participant = "P01"\nquestionnaire = "survey.csv"\n'
            '[recordings.canonical]\nvideo = "canonical.mp4"\n{canonical}'
            '[recordings.actual]\ndemonstration = "actual.csv"\n{camera}')


def study_document() -> dict:
    import tomllib

    return tomllib.loads((ROOT / "sessions" / "study.toml").read_text())


@dataclass
class Case:
    study: Study
    folder: Path
    out: Path
    trials: int = 3


def run_stages(case: Case, *, force: bool = False) -> dict[str, str]:
    """ingest -> detect -> segment -> transfer of the session; the status of each."""
    session = load_session(case.folder, case.study)
    outcomes = [*ingest_session(session, case.out, force=force),
                *detect_session(case.study, session, case.out, force=force, workers=1),
                *segment_session(case.study, session, case.out, force=force)]
    transferred = make("transfer", Key(session), Context(case.study, Options(
        out=case.out, force=force, transfer=TransferConfig(trials=case.trials))))
    found = {o.stage: o.status for o in [*outcomes, transferred]
             if o.task in ("canonical", "canonical+actual")}
    assert set(found) == set(STAGES), found
    return found


@pytest.fixture(scope="module")
def baseline(study, tagged_clip, tmp_path_factory) -> Case:
    """A session (canonical on video, actual annotated, questionnaire) run once."""
    root = tmp_path_factory.mktemp("uptodate")
    folder = root / "P01"
    folder.mkdir()
    shutil.copy(tagged_clip, folder / "canonical.mp4")
    [person] = simulate_study(study, root / "data", 1, seed=3)
    shutil.copy(root / "data" / "survey_data.csv", folder / "survey.csv")
    (folder / "actual.csv").write_text(demonstration_csv(study, "actual", person.sequences["actual"]))
    (folder / "session.toml").write_text(MANIFEST.format(canonical="", camera=""))
    case = Case(study, folder, root / "out")
    assert run_stages(case) == ALL
    return case


@pytest.fixture
def case(baseline, tmp_path) -> Case:
    """A copy of the up-to-date baseline to change."""
    shutil.copytree(baseline.folder, tmp_path / "P01")
    shutil.copytree(baseline.out, tmp_path / "out")
    return Case(baseline.study, tmp_path / "P01", tmp_path / "out")


def remux_with_title(path: Path) -> None:
    """The same frames in new bytes (a container title)."""
    copy_path = path.with_name("copy.mp4")
    with av.open(str(path)) as source, av.open(str(copy_path), "w", format="mp4") as target:
        target.metadata["title"] = "re-exported"
        stream = target.add_stream_from_template(source.streams.video[0])
        for packet in source.demux(source.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                target.mux(packet)
    copy_path.replace(path)


def changed_study(change: Callable[[dict], None]) -> Study:
    document = copy.deepcopy(study_document())
    change(document)
    return parse_study(document, "changed-study.toml")


def set_manifest(case: Case, **parts: str) -> None:
    (case.folder / "session.toml").write_text(MANIFEST.format(**{"canonical": "", "camera": "", **parts}))


def test_nothing_changed_nothing_redone(case):
    before = {p.name: p.read_bytes() for p in (case.out / "P01").iterdir()}
    assert run_stages(case) == NONE
    assert {p.name: p.read_bytes() for p in (case.out / "P01").iterdir()} == before


def test_force_redoes_everything(case):
    assert run_stages(case, force=True) == ALL


# ---------------------------------------------------------------- ingest and everything after it


def test_new_video_bytes(case):
    remux_with_title(case.folder / "canonical.mp4")
    assert run_stages(case) == ALL


def test_start_time_moves_the_detections(case):
    """The defect: detect keyed on the video's SHA only kept the old t_ns."""
    before = pd.read_parquet(case.out / "P01" / "canonical.detections.parquet")
    # no start_time: the video's own time (here its modification time)
    start = read_recording_metadata(case.out / "P01" / "canonical.mcap", "start_time")
    assert start["start_time_source"] == "file modification time"
    set_manifest(case, canonical='start_time = "2026-01-31T14:05:00Z"\n')
    assert run_stages(case) == ALL
    after = pd.read_parquet(case.out / "P01" / "canonical.detections.parquet")
    offset = 1_769_868_300 * 1_000_000_000 - int(start["start_time_ns"])
    assert (after.t_ns - before.t_ns == offset).all()
    actions = pd.read_parquet(case.out / "P01" / "canonical.actions.parquet")
    assert actions.t_start.min() < 60  # still seconds from the first frame


def test_camera_intrinsics(case):
    set_manifest(case, camera="[camera]\nfx = 900.0\nfy = 900.0\ncx = 480.0\ncy = 320.0\n")
    assert run_stages(case) == ALL


def test_ingest_version(case, monkeypatch):
    monkeypatch.setattr(pipeline.ingest, "ALGORITHM_VERSION", pipeline.ingest.ALGORITHM_VERSION + 1)
    assert run_stages(case) == ALL


def test_ingest_forced_alone_makes_detect_and_segment_redo_their_channels(case):
    """`pipeline ingest --force` writes a new MCAP without the later stages' channels."""
    session = load_session(case.folder, case.study)
    assert [o.status for o in ingest_session(session, case.out, force=True)] == ["written", "no video"]
    assert run_stages(case) == {"ingest": "up to date", "detect": "written", "segment": "written",
                                "transfer": "written"}


# ---------------------------------------------------------------- detect


def test_detector_parameter(case):
    case.study = changed_study(lambda d: d.setdefault("detector", {}).update(min_decision_margin=30.0))
    assert run_stages(case) == {**ALL, "ingest": "up to date"}


def test_rig_corner_position(case):
    case.study = changed_study(lambda d: d["rig"]["corners"][0].update(center=[4.5, 4.0]))
    assert run_stages(case) == {**ALL, "ingest": "up to date"}


def test_detect_version(case, monkeypatch):
    monkeypatch.setattr(pipeline.detect, "ALGORITHM_VERSION", pipeline.detect.ALGORITHM_VERSION + 1)
    assert run_stages(case) == {**ALL, "ingest": "up to date"}


# ---------------------------------------------------------------- segment


def test_rig_threshold(case):
    case.study = changed_study(lambda d: d["rig"]["thresholds"].update(place_radius_cm=21.0))
    assert run_stages(case) == {**NONE, "segment": "written", "transfer": "written"}


def test_corrections_file(case):
    (case.folder / "corrections.toml").write_text('[[canonical]]\nstep = 0\nt_start = 0.2\n')
    assert run_stages(case) == {**NONE, "segment": "written", "transfer": "written"}


def test_segment_version(case, monkeypatch):
    monkeypatch.setattr(pipeline.segment, "ALGORITHM_VERSION", pipeline.segment.ALGORITHM_VERSION + 1)
    assert run_stages(case) == {**NONE, "segment": "written", "transfer": "written"}


def rename_action(document: dict, task: str, old: str, new: str) -> None:
    for action in document["tasks"][task]["actions"]:
        action["name"] = new if action["name"] == old else action["name"]
        for requirement in action.get("requires", []):
            requirement["action"] = new if requirement["action"] == old else requirement["action"]


def test_task_declaration(case):
    first = case.study.canonical.actions[0].name
    case.study = changed_study(lambda d: rename_action(d, "canonical", first, f"{first}, renamed"))
    assert run_stages(case) == {**NONE, "segment": "written", "transfer": "written"}


# ---------------------------------------------------------------- transfer


def test_questionnaire(case):
    survey = case.folder / "survey.csv"
    with survey.open(newline="") as handle:
        rows = list(csv.reader(handle))
    column = rows[0].index("Q7_1")
    rows[-1][column] = "1" if rows[-1][column] != "1" else "2"  # one rating of the participant
    with survey.open("w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    assert run_stages(case) == {**NONE, "transfer": "written"}


def test_annotated_demonstration(case):
    from pipeline.join import read_session_demonstration
    from pipeline.model.tasks import is_feasible

    demo = case.folder / "actual.csv"
    sequence = read_session_demonstration(demo, case.study.actual, "P01").action_id.tolist()
    other = next(swapped for k in range(len(sequence) - 1)
                 if sequence[k] != sequence[k + 1]
                 and is_feasible(case.study.actual, swapped := [*sequence[:k], sequence[k + 1], sequence[k],
                                                                *sequence[k + 2:]]))
    demo.write_text(demonstration_csv(case.study, "actual", other))
    assert run_stages(case) == {**NONE, "transfer": "written"}


def test_transfer_parameter(case):
    case.trials = 4
    assert run_stages(case) == {**NONE, "transfer": "written"}


@pytest.mark.parametrize("package", [pipeline.join, pipeline.transfer])
def test_join_and_transfer_versions(case, monkeypatch, package):
    monkeypatch.setattr(package, "ALGORITHM_VERSION", package.ALGORITHM_VERSION + 1)
    assert run_stages(case) == {**NONE, "transfer": "written"}


def test_questionnaire_mapping(case):
    case.study = changed_study(
        lambda d: d["questionnaire"].setdefault("identifying_columns", []).append("Q99"))
    assert run_stages(case) == {**NONE, "transfer": "written"}
