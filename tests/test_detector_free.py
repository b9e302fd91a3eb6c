"""Dropping AprilTag detectors leaves the heap intact (pupil-labs/apriltags#65).

pupil-apriltags' own `Detector.__del__` frees the tag family before the detector, whose
destructor then reads and zeroes the family's last word: in a freed chunk, the word where
glibc keeps the chunk's size. In the full suite that aborted pytest at session end
("malloc(): mismatching next->prev_size (unsorted)") about 2 runs in 3. Here glibc's
per-thread cache and fast bins are turned off, so every free writes that word at once and
the library's order crashed on the first dropped detector here; on other machines it may not,
so the library's order itself is checked with a stand-in for the C library.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from tests.helpers import ROOT

# every free goes straight to glibc's bins: a freed chunk gets its size written into its last word
TUNABLES = "glibc.malloc.tcache_count=0:glibc.malloc.mxfast=0"

DROP = """
import sys

import numpy as np
import pupil_apriltags

if sys.argv[1] == "pipeline":
    from pipeline.detect.search import make_detector
image = np.random.default_rng(0).integers(0, 256, (120, 160), dtype=np.uint8)
for _ in range(2):
    detector = pupil_apriltags.Detector(families="tag36h11")
    detector.detect(image)
    del detector
    if sys.argv[1] == "pipeline":
        detector = make_detector(2.0, 0.0, True, sharpening=0.25, threads=1)
        detector.detect(image)
        del detector
print("freed")
"""

pytestmark = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                                reason="the heap check relies on glibc malloc tunables")


def _drop(mode: str) -> subprocess.CompletedProcess[str]:
    env = os.environ | {"GLIBC_TUNABLES": TUNABLES, "PYTHONPATH": str(ROOT), "PYTHONFAULTHANDLER": "1"}
    return subprocess.run([sys.executable, "-c", DROP, mode], env=env, capture_output=True, text=True,
                          timeout=120, check=False)


# Which C functions a Detector's destructor calls, in order: a stand-in for the ctypes library.
RECORD_FREES = """
import sys

import pupil_apriltags

if sys.argv[1] == "pipeline":
    import pipeline.detect.search  # noqa: F401  (installs the pipeline's destructor)
calls = []


class Recorder:
    def __getattr__(self, name):
        return _Function(name)


class _Function:
    def __init__(self, name):
        self.name = name

    def __call__(self, *args):
        calls.append(self.name)


detector = object.__new__(pupil_apriltags.Detector)
detector.libc = Recorder()
detector.tag_detector_ptr = 1
detector.tag_families = {"tag36h11": 2}
pupil_apriltags.Detector.__del__(detector)
print(" ".join(calls))
"""


def _frees(mode: str) -> list[str]:
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", RECORD_FREES, mode], env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    return run.stdout.split()


def test_library_destructor_frees_the_family_first() -> None:
    """The bug is still there: pupil-apriltags' own destructor frees the tag family before the
    detector whose destructor reads it. (Whether that crashes depends on the allocator's state, so
    the order is what is checked; once upstream fixes it, the workaround in search.py can go.)"""
    assert _frees("library") == ["tag36h11_destroy", "apriltag_detector_destroy"], (
        "pupil-apriltags' Detector.__del__ changed: it may be fixed upstream; "
        "then the workaround in pipeline/detect/search.py can go")


def test_pipeline_destructor_frees_the_detector_first() -> None:
    assert _frees("pipeline") == ["apriltag_detector_destroy", "tag36h11_destroy"]


def test_pipeline_frees_detectors_in_order() -> None:
    """Once pipeline.detect.search is imported, every Detector (also one made with
    pupil_apriltags.Detector directly, and make_detector's) frees cleanly."""
    run = _drop("pipeline")
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "freed"
