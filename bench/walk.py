"""The walk: following `out` from `pipeline run` through the code.

    PYTHONPATH=<a checkout> .venv/bin/python bench/walk.py SESSION --out OUT

Runs `pipeline run SESSION --out OUT` in this process with a profile hook and records every
function of the package that receives the output folder (an argument equal to OUT, or holding
it as `.out`), and which such function called it. Prints the calls (caller -> callee, each
counted once) and:

- functions: the functions `out` passes through, and the modules they live in;
- hops: the calls between them (each a step down and, on return, a step back up);
- returns into a module already left: the calls that cross modules (their return goes back);
- climbs from io into jobs: the calls from `pipeline.jobs` into `pipeline.io` (their return
  climbs back up).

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
    edges: dict[tuple[tuple[str, str], tuple[str, str]], None] = {}
    live: dict[int, tuple[str, str]] = {}  # id(frame) -> function, for frames that hold `out`

    def holds_out(value: object) -> bool:
        try:
            if isinstance(value, Path):
                return value == out
            return isinstance(getattr(value, "out", None), Path) and value.out == out  # type: ignore[attr-defined]
        except Exception:  # a property that fails on a half-made object
            return False

    def hook(frame, event, arg):  # noqa: ANN001
        if event == "return":
            live.pop(id(frame), None)
            return
        if event != "call" or not frame.f_code.co_filename.startswith(root):
            return
        code = frame.f_code
        names = code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]
        if any(holds_out(frame.f_locals.get(name)) for name in names):
            function = (frame.f_globals.get("__name__", "?"), code.co_qualname)
            seen.setdefault(function, None)
            live[id(frame)] = function
            parent = frame.f_back
            while parent is not None and id(parent) not in live:
                parent = parent.f_back
            if parent is not None:
                edges.setdefault((live[id(parent)], function), None)

    sys.setprofile(hook)
    try:
        code = cli_main(["run", str(args.session), "--out", str(out)])
    finally:
        sys.setprofile(None)
    modules = list(dict.fromkeys(module for module, _ in seen))
    crossing = [(a, b) for a, b in edges if a[0] != b[0]]
    climbs = [(a, b) for a, b in crossing
              if a[0].startswith("pipeline.jobs") and b[0].startswith("pipeline.io")]
    for (a, b) in edges:
        print(f"  {a[0]}.{a[1]} -> {b[0]}.{b[1]}")
    print(f"exit {code}: {len(seen)} functions over {len(modules)} modules ({', '.join(modules)}); "
          f"{len(edges)} hops, {len(crossing)} returns into a module already left, {len(climbs)} climbs "
          "from pipeline.io into pipeline.jobs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
