"""How methods are named, ordered and grouped wherever a person reads them.

Only the order, the labels and the roles are fixed here: the methods shown are always
the ones present in the tables, and a method not listed keeps its table name.

Roles: a `baseline` (pipeline.transfer.BASELINES) is what the transfer must beat; a
`reference` (pipeline.transfer.REFERENCES: `oracle`, `hindsight`) is fitted on the very
actual-task demonstration it is scored on, a ceiling to read the transfer against, not a
prediction; every other method (`paper`, `maxent`, `adaptive`, one the tables bring) is
`transferred`: it learns from the canonical demonstration, and at most from the steps of
the actual task before the one it predicts.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal

from pipeline.transfer import BASELINES, REFERENCES

Role = Literal["transferred", "reference", "baseline"]

METHOD_LABELS: dict[str, str] = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "adaptive": "adaptive (online Bayesian update)",
    "oracle": "oracle (paper IRL on the actual demo)",
    "hindsight": "hindsight (best particle for the demo)",
    "random_actions": "random actions",
    "random_weights": "random weights",
}


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def method_role(method: str) -> Role:
    if method in BASELINES:
        return "baseline"
    return "reference" if method in REFERENCES else "transferred"


ROLE_ORDER: tuple[Role, ...] = ("transferred", "reference", "baseline")


def ordered_methods(methods: Iterable[str]) -> list[str]:
    """Distinct methods, transferred first, then references, then baselines; within a role the
    known ones in METHOD_LABELS order, then others as they come."""
    seen = list(dict.fromkeys(methods))
    by_label = [m for m in METHOD_LABELS if m in seen] + [m for m in seen if m not in METHOD_LABELS]
    return [m for role in ROLE_ORDER for m in by_label if method_role(m) == role]


def methods_in_role(methods: Iterable[str], role: Role) -> list[str]:
    """The distinct `methods` of one role, in display order."""
    return [m for m in ordered_methods(methods) if method_role(m) == role]
