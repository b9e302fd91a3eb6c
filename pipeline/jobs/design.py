"""`pipeline study design`: each study file's canonical task against both weight populations."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.model.study import load_study

if TYPE_CHECKING:
    from pipeline.simulate import DesignReport


def run_design(study_files: Sequence[str | Path], *, participants: int = 200, seed: int = 0,
               method: str = "paper") -> list[DesignReport]:
    """Every study file against both populations (the CLI's `study design`)."""
    from pipeline.simulate import design_report, populations  # the renderer: not for other commands

    reports = []
    for path in study_files:
        study = load_study(path)
        reports += [design_report(study, population, participants=participants, seed=seed, method=method)
                    for population in populations()]
    return reports
