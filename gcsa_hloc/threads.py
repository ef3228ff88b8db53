"""Torch CPU threads for kernels made of many small element-wise ops."""
from __future__ import annotations

import contextlib
from typing import Iterator

import torch


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Run the block's torch CPU ops on the calling thread, then restore the thread count.

    An element-wise op on a few thousand items takes microseconds; handing it to the intra-op
    thread pool makes it wait for every pool thread, which on a busy machine is a scheduler
    time slice per op. Blocks of many such ops (the FoV overlap, the side affinities) thus run
    serially, while the matrix products of the network keep the pool. Cheap (~2 us) and nests.
    """
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
