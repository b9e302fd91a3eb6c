"""How methods are named and ordered wherever a person reads them.

Only the order and the labels are fixed here: the methods shown are always the
ones present in the tables, and a method not listed keeps its table name.
"""

from __future__ import annotations

from collections.abc import Iterable

METHOD_LABELS: dict[str, str] = {
    "paper": "transferred (paper IRL)",
    "maxent": "transferred (max-ent IRL)",
    "adaptive": "adaptive",
    "oracle": "oracle (fit on the actual task)",
    "random_actions": "random actions",
    "random_weights": "random weights",
}


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def ordered_methods(methods: Iterable[str]) -> list[str]:
    """Distinct methods: the known ones in METHOD_LABELS order, then others as they come."""
    seen = list(dict.fromkeys(methods))
    known = [m for m in METHOD_LABELS if m in seen]
    return known + [m for m in seen if m not in METHOD_LABELS]
