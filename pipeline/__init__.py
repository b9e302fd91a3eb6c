"""Study-session data pipeline for human-robot assembly research."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("assembly-pipeline")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+source"
