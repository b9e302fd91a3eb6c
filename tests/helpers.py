"""Small builders for tests: toy studies written as TOML, and CLI runs."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

from pipeline.model.study import Study, parse_study

ROOT = Path(__file__).resolve().parents[1]


def base_document() -> dict[str, Any]:
    return tomllib.loads((ROOT / "sessions" / "study.toml").read_text())


TOY_TASK = {
    "title": "toy: A, B, then C after A",
    "actions": [
        {"id": 0, "name": "a", "part": "p1", "ratings": {"physical": "T_1", "mental": "U_1"}},
        {"id": 1, "name": "b", "part": "p2", "tool": "t",
         "ratings": {"physical": "T_2", "mental": "U_2"}},
        {"id": 2, "name": "c", "part": "p1", "tool": "t", "requires": [{"action": "a"}],
         "ratings": {"physical": "T_3", "mental": "U_3"}},
    ],
}


def study_with(extra_tasks: dict[str, Any] | None = None, **changes: Any) -> Study:
    """The real study document plus extra tasks / top-level changes, parsed."""
    document = copy.deepcopy(base_document())
    document.pop("rig", None)  # the rig section is tested on its own
    document["tasks"].update(copy.deepcopy(extra_tasks or {}))
    document.update(changes)
    return parse_study(document, "test-study.toml")


def toy_task_features() -> tuple[Any, Any]:
    """The toy task (orders abc, acb, bac: actions a=0, b=1, c=2) with hand-made features:
    after b: feature 0 = 2; after a, b: feature 2 = 1; after a, c: feature 1 = 1; else 0.
    So the three orders have feature counts e2 (abc), e1 (acb) and 2 e0 (bac)."""
    import numpy as np

    from pipeline.model.tasks import build_task_graph

    a, b, c = 0, 1, 2
    graph = build_task_graph(study_with({"toy": TOY_TASK}).tasks["toy"])
    after_a, after_b = int(graph.successor[0, a]), int(graph.successor[0, b])
    phi = np.zeros((graph.n_states, 6))
    phi[after_b, 0] = 2.0
    phi[int(graph.successor[after_a, b]), 2] = 1.0
    phi[int(graph.successor[after_a, c]), 1] = 1.0
    return graph, phi


def run_cli(*args: object) -> str:
    """`pipeline ARGS` in this process; returns what it printed; fails the test unless exit 0."""
    import contextlib
    import io

    from pipeline.cli import main

    printed, errors = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(errors):
        code = main([str(a) for a in args])
    command = " ".join(map(str, args))
    assert code == 0, f"pipeline {command} -> {code}: {errors.getvalue()}{printed.getvalue()}"
    return printed.getvalue()
