"""Study-session data pipeline for human-robot assembly research."""

from __future__ import annotations


def __getattr__(name: str) -> str:
    # read on first use: importlib.metadata is a good part of `pipeline --help`'s start-up
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("assembly-pipeline")
        except PackageNotFoundError:  # running from a source tree without install
            value = "0.0.0+source"
        globals()["__version__"] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
