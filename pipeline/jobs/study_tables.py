"""A study run's own outputs: OUT/study/ (the participants' tables joined, summary and tests over
them all, figures, study.rrd), and the session folders it runs over."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.io.atomic import staged_directory
from pipeline.io.provenance import provenance
from pipeline.jobs import catalog
from pipeline.jobs.catalog import (
    FIGURES_DIR,
    HYPERPARAMETERS,
    PARTICIPANT_TABLES,
    STUDY_DIR,
    STUDY_REVIEW_FILE,
    participant_table,
    study_dir,
)
from pipeline.join import JoinedStudy
from pipeline.model.session import MANIFEST
from pipeline.model.study import Study
from pipeline.transfer import TransferConfig, summarise_predictions, transfer_study


def session_folders(sessions_dir: Path) -> list[Path]:
    """Every folder below `sessions_dir` (one level) that holds a session manifest."""
    return sorted(p.parent for p in Path(sessions_dir).glob(f"*/{MANIFEST}"))


def collect_study_tables(out_dir: Path, participants: list[str],
                         methods: tuple[str, ...]) -> dict[str, pd.DataFrame]:
    """Concatenate the participants' tables and recompute summary and tests over them all."""
    tables: dict[str, Any] = {
        name: pd.concat([pd.read_parquet(participant_table(out_dir, p, name)) for p in participants],
                        ignore_index=True) for name in PARTICIPANT_TABLES if name != "participants"}
    # Arrow, not pandas: the answers' field metadata (Qualtrics ids, scales) is part of the table;
    # promote_options: each file's choices are those its participant used (re-encoded on write)
    tables["participants"] = pa.concat_tables(
        [pq.read_table(participant_table(out_dir, p, "participants")) for p in participants],
        promote_options="permissive")
    tables["summary"], tables["tests"] = summarise_predictions(tables["predictions"], methods)
    # `adaptive` with study.toml's hyperparameters: say so at the study level too
    chosen = [participant_table(out_dir, p, HYPERPARAMETERS) for p in participants]
    if any(path.is_file() for path in chosen):
        tables["hyperparameters"] = pd.concat([pd.read_parquet(path) for path in chosen if path.is_file()],
                                              ignore_index=True)
    return tables


def study_level_transfer(study: Study, tables: dict[str, pd.DataFrame], participants: list[str],
                         *, config: TransferConfig) -> dict[str, pd.DataFrame]:
    """The transfer again over all participants' joined tables: what `adaptive`'s
    leave-one-participant-out cross-validation needs (it replaces the sessions' rows)."""
    joined = JoinedStudy(tuple(participants), tables["ratings"], tables["explanations"],
                         tables["demonstrations"])
    result = transfer_study(study, joined, config)
    assert result.hyperparameters is not None
    return {**tables, "weights": result.weights, "predictions": result.predictions,
            "summary": result.summary, "tests": result.tests, "hyperparameters": result.hyperparameters}
STUDY_RUN = "study run"


def study_record(sessions: list[Path], config: TransferConfig) -> dict[str, Any]:
    """The study tables' provenance: the manifests of the sessions they join, the transfer's
    parameters (what the study stage declares: pipeline/jobs/study_stages.py)."""
    return provenance({f"session_{i}": path for i, path in enumerate(sessions)}, config.as_dict(), STUDY_RUN)


def write_study_outputs(out_dir: Path, participants: list[str], sessions: list[Path],
                        *, config: TransferConfig, study: Study | None = None,
                        figures: str = "report",
                        record: dict[str, Any] | None = None) -> tuple[Path, dict[str, pd.DataFrame]]:
    """OUT/study/: the participants' tables joined, summary and tests over them all, the
    figures (OUT/study/figures/) and study.rrd. The folder is replaced whole. With
    cross-validated `adaptive` in `config` (needs `study`), the transfer is recomputed over
    all participants. `figures`: their style; one whose tables are unchanged is copied.
    `record`: their provenance (default: `study_record`)."""
    # report and review (matplotlib, rerun) load here, where the study figures are drawn
    from pipeline.report import write_figures
    from pipeline.review import write_study_review

    tables = collect_study_tables(out_dir, participants, config.methods)
    if config.adaptive is not None and config.adaptive.fixed is None:
        if study is None:
            raise ValueError("cross-validated `adaptive` needs the study declaration")
        tables = study_level_transfer(study, tables, participants, config=config)
    record = record or study_record(sessions, config)
    folder = study_dir(out_dir)
    with staged_directory(folder, command=STUDY_RUN, inputs=sessions) as staging:
        # the study-level datasets of the catalog (study/<table>), staged to replace OUT/study/
        catalog.write_tables({f"{STUDY_DIR}/{name}": frame for name, frame in tables.items()}, staging,
                             record=record)
        write_figures(tables, staging / FIGURES_DIR, provenance=record, style=figures,
                      previous=folder / FIGURES_DIR if (folder / FIGURES_DIR).is_dir() else None,
                      questionnaire=study.questionnaire if study is not None else None)
        write_study_review(tables["predictions"], tables["weights"], staging / STUDY_REVIEW_FILE)
    return folder, tables
