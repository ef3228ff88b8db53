"""A second process that keeps the CPU busy, so benchmarks can time under load side by side."""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from typing import Iterator

# A busy neighbour: matrix products on `threads` torch threads, forever.
_HOG = ("import torch, sys; torch.set_num_threads(int(sys.argv[1])); x = torch.randn(512, 512)\n"
        "while True: x = torch.tanh(x @ x)")


@contextlib.contextmanager
def busy(threads: int) -> Iterator[None]:
    """Run the block while a second Python process burns `threads` cores (0: no load)."""
    if threads <= 0:
        yield
        return
    hog = subprocess.Popen([sys.executable, "-c", _HOG, str(threads)],
                           env={**os.environ, "OMP_NUM_THREADS": str(threads)})
    time.sleep(1.0)  # let it start computing
    try:
        yield
    finally:
        hog.kill()
        hog.wait()


def load_label(threads: int) -> str:
    """How a table row names the load."""
    return "idle" if threads <= 0 else f"+1 process x {threads} threads"
