"""The walk: following `out` from `pipeline run` through the code.

    PYTHONPATH=<a checkout> .venv/bin/python bench/walk.py SESSION --out OUT

Runs `pipeline run SESSION --out OUT` in this process with a profile hook and records every
function of the package that receives the output folder (an argument equal to OUT, or holding
it as `.out`), in the order first called. Prints the modules in that order and:

- hops: the functions `out` passes through (each counted once);
- modules: how many modules they live in;
- returns: hops into a module the walk had already left (A -> B -> A counts one);
- climbs: hops from `pipeline.io` back up into `pipeline.jobs`.

Run it on an OUT the session has already been run into (every stage up to date: the walk is
the orchestration's, and it takes seconds).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("session", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    os.environ.setdefault("CI", "1")
    import pipeline
    from pipeline.cli import main as cli_main

    root = str(Path(pipeline.__file__).parent)
    out = args.out
    seen: dict[tuple[str, str], None] = {}

    def holds_out(value: object) -> bool:
        try:
            if isinstance(value, Path):
                return value == out
            return isinstance(getattr(value, "out", None), Path) and value.out == out  # type: ignore[attr-defined]
        except Exception:  # a property that fails on a half-made object
            return False

    def hook(frame, event, arg):  # noqa: ANN001
        if event != "call" or not frame.f_code.co_filename.startswith(root):
            return
        code = frame.f_code
        names = code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]
        if any(holds_out(frame.f_locals.get(name)) for name in names):
            seen.setdefault((frame.f_globals.get("__name__", "?"), code.co_qualname), None)

    sys.setprofile(hook)
    try:
        code = cli_main(["run", str(args.session), "--out", str(out)])
    finally:
        sys.setprofile(None)
    hops = list(seen)
    modules, left, returns, climbs = [], set(), 0, 0
    previous = None
    for module, function in hops:
        if module != previous:
            if module in left:
                returns += 1
            if previous is not None:
                left.add(previous)
                climbs += previous.startswith("pipeline.io") and module.startswith("pipeline.jobs")
            if module not in modules:
                modules.append(module)
        print(f"  {module}.{function}")
        previous = module
    print(f"exit {code}: {len(hops)} hops over {len(modules)} modules, {returns} returns into a module "
          f"already left, {climbs} climbs from pipeline.io into pipeline.jobs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
