"""Provenance: what an output was made from, with what, by which version."""

from __future__ import annotations

import datetime as dt
import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.model.inputs import open_regular

# The Parquet key-value metadata entry holding a table's provenance (pipeline/io/tables.py).
PROVENANCE_KEY = b"pipeline.provenance"


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """A FIFO or device is an InputError at once (it would block or never end)."""
    digest = hashlib.sha256()
    with open_regular(path) as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def created_at() -> str:
    """UTC now, or SOURCE_DATE_EPOCH when set (for byte-identical reruns)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    moment = (dt.datetime.fromtimestamp(int(epoch), dt.UTC) if epoch
              else dt.datetime.now(dt.UTC).replace(microsecond=0))
    return moment.isoformat()


def provenance(inputs: Mapping[str, str | Path | tuple[str | Path, str]],
               parameters: Mapping[str, Any], stage: str) -> dict[str, Any]:
    """A provenance record: each input's name, SHA-256, the parameters, version, time.

    An input given as (path, sha256) uses that digest, e.g. an MCAP's source video
    digest from its metadata (the MCAP itself changes as stages add channels).
    """
    def entry(value: str | Path | tuple[str | Path, str]) -> dict[str, str]:
        path, digest = value if isinstance(value, tuple) else (value, sha256_file(value))
        return {"path": str(path), "sha256": digest}

    return {
        "stage": stage,
        "package": "assembly-pipeline",
        "version": __version__,
        "created": created_at(),
        "inputs": {name: entry(value) for name, value in inputs.items()},
        "parameters": dict(parameters),
    }
