"""Study-session data pipeline for human-robot assembly research."""

from __future__ import annotations


def __getattr__(name: str) -> str:
    # Looked up on first use: importlib.metadata costs ~0.1 s, which `pipeline query` need not pay.
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        found = version("assembly-pipeline")
    except PackageNotFoundError:  # running from a source tree without install
        found = "0.0.0+source"
    globals()["__version__"] = found
    return found
