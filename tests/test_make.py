"""The catalog (pipeline/jobs/catalog.py) and `make` (pipeline/jobs/make.py): where every
dataset lives, that every stage reads and writes only catalog datasets, the upstream rule, and
that a stage over a session checks every recording's inputs before any work."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.io.tables import SchemaViolation
from pipeline.jobs import catalog, make_all
from pipeline.jobs.make import STAGES, Context, Key, stage_of
from pipeline.jobs.outcome import (
    DONE,
    FAILED,
    NO_VIDEO,
    NOT_RUN,
    UP_TO_DATE,
    Options,
    Outcome,
    blocker,
    not_run,
)
from pipeline.jobs.session import recording_keys
from pipeline.model.errors import InputError
from pipeline.model.session import load_session

MANIFEST = ('participant = "P01"\n[recordings.canonical]\nvideo = "canonical.mp4"\n'
            '[recordings.actual]\nvideo = "actual.mp4"\n')


@pytest.fixture()
def session(study, tmp_path):
    folder = tmp_path / "P01-folder"
    folder.mkdir()
    (folder / "session.toml").write_text(MANIFEST)
    return load_session(folder, study, check_files=False)


def test_the_catalog_knows_where_each_dataset_lives(session, tmp_path):
    out = tmp_path / "out"
    assert catalog.path("actions", out, session, "actual") == out / "P01" / "actual.actions.parquet"
    assert catalog.path("mcap", out, session, "canonical") == out / "P01" / "canonical.mcap"
    assert catalog.path("weights", out, session) == out / "P01" / "weights.parquet"
    assert catalog.path("review", out, session) == out / "P01" / "review.rrd"
    assert catalog.path("study/status", out) == out / "study" / "status.parquet"
    assert catalog.participant_table(out, "P02", "features") == out / "P02" / "features.parquet"
    # a table's contract is its name in schemas/arrow/
    schemas = Path(__file__).resolve().parents[1] / "schemas" / "arrow"
    for dataset in catalog.CATALOG.values():
        if dataset.schema is not None:
            assert (schemas / f"{dataset.schema}.json").is_file(), dataset


def test_every_stage_reads_and_writes_only_catalog_datasets():
    stage_of("ingest")  # the declarations load on first use
    assert set(STAGES) == {"render", "ingest", "detect", "segment", "transfer", "review", "study"}
    for stage in STAGES.values():
        assert set(stage.inputs) | set(stage.outputs) <= set(catalog.CATALOG), stage.name
        # each output is the stage's own (the study's: `study run`'s), but the MCAP, to which
        # detect and segment add channels
        assert all(catalog.CATALOG[name].stage in (stage.name, stage.recorded_as) or name == "mcap"
                   for name in stage.outputs)
        # an input is an earlier stage's output: the command a missing one names makes it
        assert all(catalog.CATALOG[name].stage != stage.name for name in stage.inputs)


def test_a_missing_input_names_the_command_that_makes_it(study, session, tmp_path):
    """A stage over a session checks every recording's inputs before any work: nothing written."""
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    (out / "P01" / "canonical.detections.parquet").write_bytes(b"")  # there; actual's is not
    with pytest.raises(InputError) as err:
        make_all("segment", session, recording_keys(session), Context(study, Options(out=out)))
    assert err.value.file == str(out / "P01" / "actual.detections.parquet")
    assert "pipeline detect " in err.value.message and f"--out {out}` first" in err.value.message
    assert sorted(p.name for p in (out / "P01").iterdir()) == ["canonical.detections.parquet"]


def test_a_damaged_input_is_bad_input_naming_the_stage_to_redo(session, tmp_path):
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    (out / "P01" / "actual.actions.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError, match=r"not a readable Parquet file .*pipeline segment .*--force`"):
        catalog.read_table("actions", out, session, "actual")


def test_the_upstream_rule():
    """The first outcome a stage depends on that did not succeed stops it; a failure is named
    (by its stage alone, as `pipeline run` prints it), a stage not run passes its reason on."""
    def outcome(stage: str, state: str, error: str | None = None) -> Outcome:
        return Outcome("f", "P01", "actual", stage, state, error)

    done, same, failed = outcome("ingest", DONE), outcome("ingest", UP_TO_DATE), outcome("ingest", FAILED)
    assert blocker([done, same, outcome("ingest", NO_VIDEO)]) is None
    assert blocker([done, failed]) is failed
    detect = not_run(outcome("detect", DONE), failed)
    assert (detect.state, detect.error, detect.message) == (NOT_RUN, "ingest P01 actual failed",
                                                            "ingest P01 actual failed")
    assert not_run(outcome("detect", DONE), failed, short=True).error == "ingest failed"
    assert not_run(outcome("segment", DONE), detect).error == "ingest P01 actual failed"
    assert (detect.status, outcome("x", DONE).status) == ("not run", "written")  # what `pipeline run` prints


def test_a_recording_the_stage_cannot_use_is_a_failed_outcome(study, session, tmp_path):
    """An MCAP that is not one fails that recording's detection (an outcome with the one-line
    error, not an exception): each recording in turn, in the order asked."""
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    for task in ("canonical", "actual"):
        (out / "P01" / f"{task}.mcap").write_bytes(b"not an mcap")
    context = Context(study, Options(out=out), workers=1)
    outcomes = make_all("detect", session, [Key(session, "actual"), Key(session, "canonical")], context)
    assert [(o.recording, o.state) for o in outcomes] == [("actual", FAILED), ("canonical", FAILED)]
    assert all(o.error.startswith("error: ") and o.problem is not None for o in outcomes)


def test_the_catalog_reads_and_writes_its_datasets(session, tmp_path):
    """Each dataset has its writer: the catalog's (tables as a set, JSON reports) or, named, its
    stage package's; what the catalog writes its reader reads back."""
    import pandas as pd

    for dataset in catalog.CATALOG.values():
        table = dataset.schema is not None and dataset.writer is None  # catalog.write_tables
        assert (dataset.write is not None) + (dataset.writer is not None) + table == 1, dataset
        if dataset.writer is not None:
            module, function = dataset.writer.rsplit(".", 1)
            assert callable(getattr(__import__(module, fromlist=[function]), function)), dataset.writer
    out = tmp_path / "out"
    (out / "P01").mkdir(parents=True)
    written = catalog.write("detect_quality", {"accepted": 3}, out, session, "actual")
    assert written == out / "P01" / "actual.detect.json"
    assert catalog.read_or_none("detect_quality", out, session, "actual") == {"accepted": 3}
    assert catalog.read_or_none("detect_quality", out, session, "canonical") is None
    tests = pd.DataFrame({"comparison": pd.Series([], dtype=str)})
    with pytest.raises(SchemaViolation):  # checked against its contract: nothing written
        catalog.write_tables({"study/tests": tests}, tmp_path / "staged", record=None)
    assert not (tmp_path / "staged" / "tests.parquet").exists()
