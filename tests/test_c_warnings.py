"""The detector's C library prints "WRN: Matrix is singular." for a candidate quad without a
homography; `make run` showed four of them on the terminal. They are dropped; the library's
other lines, and Python's own stderr, still print (pipeline/io/c_warnings.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

# Runs in a process of its own: what the test reads is that process's file descriptor 2, as a
# terminal would show it. `homography_compute2` is where apriltag prints the warning
# (common/homography.c): all-zero correspondences make its elimination singular.
SCRIPT = textwrap.dedent("""
    import ctypes, os, sys, threading
    import pupil_apriltags
    from pipeline.io.c_warnings import c_warnings_dropped
    from pipeline.detect.search import make_detector

    apriltag = ctypes.CDLL(os.path.join(os.path.dirname(pupil_apriltags.__file__), "lib64",
                                        "libapriltag.so.3"))
    apriltag.homography_compute2.restype = ctypes.c_void_p
    apriltag.homography_compute2.argtypes = [ctypes.c_void_p]
    libc = ctypes.CDLL(None)
    libc.fputs.argtypes = [ctypes.c_char_p, ctypes.c_void_p]
    c_stderr = lambda: ctypes.c_void_p.in_dll(libc, "stderr").value
    zeros = (ctypes.c_double * 16)()

    def singular():
        apriltag.homography_compute2(zeros)

    def say(text):
        print(text, file=sys.stderr, flush=True)

    say("before")
    singular()                       # outside: the library's lines as they are
    with c_warnings_dropped():
        singular()
        libc.fputs(b"another C line\\n", c_stderr())
        say("python inside")         # Python's stderr is not captured: printed at once
    say("after one")

    # two threads inside at once: the capture ends when the last one leaves
    first_in, second_in, first_out = threading.Event(), threading.Event(), threading.Event()
    def first():
        with c_warnings_dropped():
            first_in.set(); second_in.wait(); singular()
        first_out.set()
    def second():
        first_in.wait()
        with c_warnings_dropped():
            second_in.set(); first_out.wait(); singular()
            libc.fputs(b"from the second thread\\n", c_stderr())
    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads: t.start()
    for t in threads: t.join()
    say("after two")

    # the detector the pipeline makes drops them by itself
    def detect_singular(self, img, *args, **kwargs):
        singular()
        return []
    pupil_apriltags.Detector.detect = detect_singular
    detector = make_detector(1.0, 0.0, True, sharpening=0.25, threads=1)
    assert detector.detect(None) == []
    say("after the detector")
    singular()                       # C's stderr is the terminal again
    say("end")
""")


def test_the_singular_matrix_warning_is_dropped_and_nothing_else() -> None:
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120,
                         check=False)
    assert run.returncode == 0, run.stderr
    lines = run.stderr.splitlines()
    warning = "WRN: Matrix is singular."
    once = lines.index("after one") - lines.index("before") - 3   # what one call printed
    assert once >= 1 and lines[1:1 + once] == [warning] * once, lines
    assert lines[1 + once:] == [
        "python inside", "another C line", "after one",
        "from the second thread", "after two",
        "after the detector", *[warning] * once, "end"], lines
