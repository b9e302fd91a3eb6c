"""`pipeline study reproduce`: published-layout data in, the study's tables out.

Reading and writing live here; the computation is `join` and `transfer_study`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from pipeline.io.atomic import staged_directory
from pipeline.io.layout import DEMO_FILES, QUESTIONNAIRE_FILE, STUDY_TABLES, table_file
from pipeline.io.provenance import provenance
from pipeline.io.tables import write_table
from pipeline.join import JoinedStudy, join, read_published_demonstrations, read_questionnaire
from pipeline.model.errors import InputError
from pipeline.model.study import Study
from pipeline.transfer import TransferConfig, TransferTables, transfer_study


@dataclass(frozen=True)
class StudyInputs:
    questionnaire: Path
    canonical_demos: Path
    actual_demos: Path


@dataclass(frozen=True)
class ReproduceResult:
    joined: JoinedStudy
    tables: TransferTables
    out: Path
    files: dict[str, Path]


def locate_inputs(data_dir: str | Path) -> StudyInputs:
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise InputError(data_dir, None, "study data directory not found")
    inputs = StudyInputs(data_dir / QUESTIONNAIRE_FILE, data_dir / DEMO_FILES["canonical"],
                         data_dir / DEMO_FILES["actual"])
    for path in (inputs.questionnaire, inputs.canonical_demos, inputs.actual_demos):
        if not path.is_file():
            raise InputError(path, None, "missing: expected the published layout "
                             f"({QUESTIONNAIRE_FILE}, {', '.join(DEMO_FILES.values())})")
    return inputs


def load_published_study(study: Study, inputs: StudyInputs) -> JoinedStudy:
    questionnaire = read_questionnaire(inputs.questionnaire, study)
    demos = [
        read_published_demonstrations(inputs.canonical_demos, study.canonical,
                                      questionnaire.participants),
        read_published_demonstrations(inputs.actual_demos, study.actual,
                                      questionnaire.participants),
    ]
    return join(study, questionnaire, demos)


def write_tables(out_dir: Path, frames: dict[str, pd.DataFrame],
                 record: dict[str, object]) -> dict[str, Path]:
    """Write each table as `out_dir/<name>.parquet`, checked against its contract."""
    return {name: write_table(frame, name, out_dir / f"{name}.parquet", provenance=record)
            for name, frame in frames.items()}


def write_study_tables(out_dir: Path, joined: JoinedStudy, tables: TransferTables,
                       *, record: dict[str, object]) -> dict[str, Path]:
    """The seven study tables of a join and its transfer, in STUDY_TABLES order (a session's
    up-to-date check reads the last one)."""
    frames = {
        "ratings": joined.ratings, "explanations": joined.explanations,
        "demonstrations": joined.demonstrations, "weights": tables.weights,
        "predictions": tables.predictions, "summary": tables.summary, "tests": tables.tests,
    }
    return write_tables(out_dir, {name: frames[name] for name in STUDY_TABLES}, record)


def reproduce(study: Study, data_dir: str | Path, out_dir: str | Path,
              *, config: TransferConfig) -> ReproduceResult:
    """Compute everything first, then swap the whole output directory in at once."""
    inputs = locate_inputs(data_dir)
    joined = load_published_study(study, inputs)
    if not joined.participants:
        raise InputError(inputs.questionnaire, None, "no participant has ratings and both demonstrations")
    tables = transfer_study(study, joined, config)
    sources = {"questionnaire": inputs.questionnaire, "canonical_demos": inputs.canonical_demos,
               "actual_demos": inputs.actual_demos}
    if study.source is not None:
        sources["study"] = study.source
    record = provenance(sources, config.as_dict(), stage="study reproduce")
    out = Path(out_dir)
    with staged_directory(out) as staging:
        write_study_tables(staging, joined, tables, record=record)
    files = {name: table_file(out, name) for name in STUDY_TABLES}
    return ReproduceResult(joined, tables, out, files)
