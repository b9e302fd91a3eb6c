"""Execute a notebook with its parameters set, as papermill does, and keep its outputs.

    python notebooks/execute.py NOTEBOOK.ipynb EXECUTED.ipynb [NAME=VALUE ...]

A cell tagged `injected-parameters` with `NAME = "VALUE"` goes right after the cell tagged
`parameters` (papermill's convention: the notebook's defaults stay readable above it). The
kernel (ipykernel, sockets on 127.0.0.1) starts in the notebook's folder and is shut down
when the notebook ends, whether it succeeded or failed; a failing cell fails the command.
Used by `make notebooks` and the suite (tests/test_notebooks.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

TIMEOUT_S = 600


def with_parameters(nb: nbformat.NotebookNode, parameters: dict[str, str]) -> nbformat.NotebookNode:
    """`nb` with a cell setting `parameters` after its `parameters` cell (papermill's place)."""
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    if len(tagged) != 1:
        raise ValueError(f"expected one cell tagged 'parameters', found {len(tagged)}")
    nb.cells = [c for c in nb.cells if "injected-parameters" not in c.metadata.get("tags", [])]
    if parameters:
        source = "# Parameters\n" + "".join(f"{k} = {v!r}\n" for k, v in parameters.items())
        nb.cells.insert(tagged[0] + 1, nbformat.v4.new_code_cell(
            source, metadata={"tags": ["injected-parameters"]}))
    return nb


def execute(path: str | Path, parameters: dict[str, str], *, cwd: str | Path | None = None,
            timeout: int = TIMEOUT_S) -> nbformat.NotebookNode:
    """Run the notebook at `path` in a fresh kernel (started in `cwd`, default its folder)."""
    path = Path(path)
    nb = with_parameters(nbformat.read(path, as_version=4), parameters)
    manager = KernelManager(kernel_name="python3")
    client = NotebookClient(nb, km=manager, timeout=timeout, shutdown_kernel="immediate",
                            resources={"metadata": {"path": str(cwd or path.parent)}})
    try:
        client.execute()
    finally:
        if manager.has_kernel:  # nbclient shuts down what it started; this is for a failed start
            manager.shutdown_kernel(now=True)
    return nb


def main(argv: list[str]) -> int:
    if len(argv) < 2 or any("=" not in a for a in argv[2:]):
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    source, target = Path(argv[0]), Path(argv[1])
    parameters = dict(a.split("=", 1) for a in argv[2:] if a.split("=", 1)[1])
    nb = execute(source, parameters, cwd=source.parent)
    target.parent.mkdir(parents=True, exist_ok=True)
    nbformat.write(nb, target)
    print(f"{target}: executed" + "".join(f", {k} = {v}" for k, v in parameters.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
