"""How the pipeline's video encoders thread: fixed, never taken from the machine.

x264 writes different bytes with a different number of threads (slice threads cut each frame
into as many slices; a frame thread's motion search reaches only as far into the frame before
as that frame's thread has encoded). Left alone it takes one slice thread per core this process
may run on, so the same seed rendered a different simulated video on one core than on two
(`taskset -c 0`), and a transcode's frame threads were counted from the cores too. Every x264
encoder of the pipeline takes its threads from here, and x265 (a clip's head in an H.265
recording) gets `X265_PARAMS`: the same inputs and seed give the same bytes on any machine.

The values are what each encoder had on the 2 cores the project is measured on, so the bytes
there are those of every render and transcode before:
- the simulator's renders, the calibration board and a clip's head: 2 slice threads (PyAV's
  default thread type, x264's count on 2 cores);
- the transcode: frame threads, 3 up to 1080p (with 2, x264 waited on itself: on the 720p
  bench session 3 took 14 % less wall and CPU) and 2 above, where each thread holds 4K frames
  of its own (3 took a 4K transcode over 500 MB; docs/ingest.md#transcoding).
A machine with more cores does not encode one video faster; a study uses them by running
recordings side by side.
"""

from __future__ import annotations

SLICE_THREADS = ("SLICE", 2)  # (thread type, count) for a PyAV stream or codec context
SMALL_FRAME_PIXELS = 1920 * 1088  # 1080p, as x264 pads it to whole macroblocks
# What x265 picked by itself on 1 and on 2 cores here (it takes more frame threads with more
# cores); its thread pool only runs a frame's rows in parallel (wavefront): the same bytes.
X265_PARAMS = "frame-threads=1"


def transcode_threads(width: int, height: int) -> tuple[str, int]:
    """x264's (thread type, count) for transcoding `width` x `height` frames: 3 frame threads up
    to 1080p, 2 above."""
    return "FRAME", 3 if width * height <= SMALL_FRAME_PIXELS else 2
