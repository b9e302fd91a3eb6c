"""`pipeline study design`: each study file's canonical task against the simulated people of
`--population` (the fitted `published` one, or the two optimal-demonstrator ones)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.model.study import load_study

if TYPE_CHECKING:
    from pipeline.simulate import DesignReport


def run_design(study_files: Sequence[str | Path], *, participants: int = 200, seed: int = 0,
               method: str = "paper", population: str = "published") -> list[DesignReport]:
    """Every study file against `population`'s people (the CLI's `study design`)."""
    from pipeline.simulate import design_populations, design_report  # the renderer: not for other commands

    people = design_populations(population)
    reports = []
    for path in study_files:
        study = load_study(path)
        reports += [design_report(study, chosen, participants=participants, seed=seed, method=method)
                    for chosen in people]
    return reports
