"""`pipeline study reproduce`: published-layout data in, the study's tables out.

Reading and writing live here; the computation is `join` and `transfer_study`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import import_module
from pathlib import Path

import pandas as pd
import pyarrow as pa

from pipeline.io import tables as table_io
from pipeline.io.atomic import staged_directory
from pipeline.io.layout import DEMO_FILES, QUESTIONNAIRE_FILE
from pipeline.io.outputs import check_replaceable
from pipeline.io.processes import machine_workers
from pipeline.io.provenance import provenance
from pipeline.jobs import catalog
from pipeline.jobs.catalog import FIGURES_DIR, HYPERPARAMETERS, STUDY_DIR, STUDY_TABLES
from pipeline.join import JoinedStudy, join, read_published_demonstrations, read_questionnaire
from pipeline.model.errors import InputError
from pipeline.model.inputs import require_regular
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
    figures: list[Path] = field(default_factory=list)


def locate_inputs(data_dir: str | Path) -> StudyInputs:
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise InputError(data_dir, None, "study data directory not found")
    inputs = StudyInputs(data_dir / QUESTIONNAIRE_FILE, data_dir / DEMO_FILES["canonical"],
                         data_dir / DEMO_FILES["actual"])
    for path in (inputs.questionnaire, inputs.canonical_demos, inputs.actual_demos):
        require_regular(path)  # a FIFO or device is refused as such, not called missing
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


def write_tables(out_dir: Path, frames: dict[str, pd.DataFrame | pa.Table],
                 record: dict[str, object]) -> dict[str, Path]:
    """Write each table as `out_dir/<name>.parquet`, checked against its contract; as a set:
    a failure leaves the old set (io.tables.write_tables)."""
    return table_io.write_tables(out_dir, frames, provenance=record)


def study_frames(joined: JoinedStudy, tables: TransferTables) -> dict[str, pd.DataFrame | pa.Table]:
    """The eight study tables of a join and its transfer (nine with `adaptive`: hyperparameters),
    in the order written: STUDY_TABLES, hyperparameters before the last (a session's up-to-date
    check reads the last one, so it is renamed last)."""
    assert joined.answers is not None, "a join read from the questionnaire has its answers"
    frames: dict[str, pd.DataFrame | pa.Table] = {
        "participants": joined.answers, "ratings": joined.ratings, "explanations": joined.explanations,
        "demonstrations": joined.demonstrations, "weights": tables.weights,
        "predictions": tables.predictions, "summary": tables.summary, "tests": tables.tests,
    }
    if tables.hyperparameters is not None:
        frames[HYPERPARAMETERS] = tables.hyperparameters
    order = [*STUDY_TABLES[:-1], *([HYPERPARAMETERS] if HYPERPARAMETERS in frames else []), STUDY_TABLES[-1]]
    return {name: frames[name] for name in order}


def write_study_tables(out_dir: Path, joined: JoinedStudy, tables: TransferTables,
                       *, record: dict[str, object]) -> dict[str, Path]:
    """The study tables (`study_frames`) into `out_dir`, as the study-level datasets of the
    catalog (study/<table>: OUT/study/'s, here `study reproduce`'s own --out), as a set."""
    written = catalog.write_tables({f"{STUDY_DIR}/{name}": frame for name, frame in
                                    study_frames(joined, tables).items()}, out_dir, record=record)
    return {name.removeprefix(f"{STUDY_DIR}/"): path for name, path in written.items()}


COMMAND = "study reproduce"


def reproduce(study: Study, data_dir: str | Path, out_dir: str | Path,
              *, config: TransferConfig, protect: tuple[Path, ...] = (),
              workers: int | None = 1, figures: str = "report",
              truth: pd.DataFrame | None = None) -> ReproduceResult:
    """Compute everything first (participants and figures over `workers` processes; None: one
    per core), then swap the whole output directory in at once.

    `figures` is the figures' style (report.figures.STYLES); `truth`, true weights to draw in
    the weights figure. A figure whose tables are those of the figure being replaced is
    copied, not redrawn.

    `out_dir` may be replaced only when it is new, empty or the pipeline's (io/outputs.py);
    it may not hold the data, the study declaration or anything in `protect` (e.g. --truth)."""
    inputs = locate_inputs(data_dir)
    guarded = (Path(data_dir), study.source, *protect)
    check_replaceable(out_dir, command=COMMAND, inputs=guarded)
    joined = load_published_study(study, inputs)
    if not joined.participants:
        raise InputError(inputs.questionnaire, None, "no participant has ratings and both demonstrations")
    workers = machine_workers() if workers is None else workers
    # matplotlib's import is paid while the workers compute, not after them.
    tables = transfer_study(study, joined, config, workers=workers,
                            meanwhile=lambda: import_module("pipeline.report.figures"))
    sources = {"questionnaire": inputs.questionnaire, "canonical_demos": inputs.canonical_demos,
               "actual_demos": inputs.actual_demos}
    if study.source is not None:
        sources["study"] = study.source
    record = provenance(sources, config.as_dict(), stage=COMMAND)
    from pipeline.report import write_figures

    out = Path(out_dir)
    with staged_directory(out, command=COMMAND, inputs=guarded) as staging:
        written = write_study_tables(staging, joined, tables, record=record)
        drawn = write_figures(
            {"predictions": tables.predictions, "weights": tables.weights,
             "summary": tables.summary, "tests": tables.tests, "truth": truth,
             "participants": joined.answers},
            staging / FIGURES_DIR, provenance=record, workers=workers, style=figures,
            previous=out / FIGURES_DIR if (out / FIGURES_DIR).is_dir() else None,
            questionnaire=study.questionnaire)
    files = {name: out / path.name for name, path in written.items()}
    return ReproduceResult(joined, tables, out, files,
                           [out / FIGURES_DIR / path.name for path in drawn])
