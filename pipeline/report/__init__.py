"""For analysts: the study's figures drawn from its tables, `pipeline query` (DuckDB views over
an output folder). Reads outputs; never writes a table.
"""

from __future__ import annotations

import importlib
from typing import Any

# Loaded on first use: `pipeline query` (pipeline.report.query) must not pay for matplotlib.
_LAZY = {"study_figures": "figures", "write_figures": "figures", "method_label": "labels",
         "method_role": "labels", "methods_in_role": "labels", "ordered_methods": "labels"}

__all__ = ["method_label", "method_role", "methods_in_role", "ordered_methods", "study_figures",
           "write_figures"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
