"""Torch CPU threads for kernels made of many small element-wise ops, and for networks run item
by item: run each op on the calling thread, and spread whole chunks or items over threads
instead."""
from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Iterable, Iterator, Sequence, TypeVar

import torch
from torch import Tensor

T = TypeVar("T")
R = TypeVar("R")
_scope = threading.local()  # .threads: the torch thread count outside the outermost block
_pools: dict[int, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()
_POOL_PREFIX = "gcsa-chunks"  # the names of the pools' threads
_network = [0.0]  # seconds of network arithmetic so far (`network_time`)
_network_lock = threading.Lock()


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Run the block's torch CPU ops on the calling thread, then restore the thread count.

    An element-wise op on a few thousand items takes microseconds; handing it to the intra-op
    thread pool makes it wait for every pool thread, which on a busy machine is a scheduler
    time slice per op. Blocks of many such ops (the FoV overlap, the side affinities) thus run
    serially, while the matrix products of the network keep the pool; `spread` gives such a
    block the other threads back, one hand-over per chunk. Cheap (~2 us) and nests.
    """
    threads = torch.get_num_threads()
    outermost = getattr(_scope, "threads", None) is None
    if outermost:
        _scope.threads = threads
    try:
        if threads == 1:
            yield
            return
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(threads)
    finally:
        if outermost:
            _scope.threads = None


def _one_thread_worker() -> None:
    """Initializer of `spread`'s threads: their torch ops run on themselves (created inside a
    `single_threaded` block, so the global count is 1 already)."""
    torch.set_num_threads(1)


def _forget_pools() -> None:
    """In a forked child the pools' threads are gone: make new ones when needed."""
    global _pools_lock
    _pools.clear()
    _pools_lock = threading.Lock()


os.register_at_fork(after_in_child=_forget_pools)


def _pool(workers: int) -> ThreadPoolExecutor:
    with _pools_lock:
        if workers not in _pools:
            _pools[workers] = ThreadPoolExecutor(workers, _POOL_PREFIX, _one_thread_worker)
        return _pools[workers]


def available_threads() -> int:
    """The torch thread count outside the enclosing `single_threaded` block: how many threads
    `spread` uses."""
    threads = getattr(_scope, "threads", None)
    return threads if threads is not None else torch.get_num_threads()


def _threads_on(device: torch.device | str) -> int:
    """How many threads `spread_batch` / `spread_items` use on `device`: `available_threads()`
    on the CPU, 1 on a GPU (its work is queued, not computed, by the calling thread)."""
    return available_threads() if torch.device(device).type == "cpu" else 1


def spread(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """[fn(item) for item in items], the items spread over as many threads as torch had
    outside the enclosing `single_threaded` block, each running its ops serially: a kernel
    of many small ops uses every core with one hand-over per item, not one pool barrier per op.
    torch ops release the GIL, so the threads overlap except for Python's dispatch."""
    with single_threaded():
        workers = min(len(items), available_threads())
        if workers <= 1:
            return [fn(item) for item in items]
        return list(_pool(workers).map(fn, items))


def beside(fn: Callable[[], R]) -> Future:
    """Start fn() on a thread of its own, its torch ops serial, and return its Future: the
    caller goes on meanwhile (e.g. a network's first layer on the intra-op threads), one
    hand-over per call. Called on such a thread itself, fn runs right away."""
    if threading.current_thread().name.startswith(_POOL_PREFIX):
        done: Future = Future()
        done.set_result(fn())
        return done
    return _pool(1).submit(fn)


def spread_batch(fn: Callable[[slice], Tensor], size: int, device: torch.device,
                 most: int | None = None) -> Tensor:
    """fn(slice(0, size)) computed as contiguous slices along the batch dimension, one per
    thread (at most `most` items each), `spread` over the threads and concatenated; on a GPU, or
    where one slice is all, in one call on this thread (its ops serially). For batched kernels
    whose items are independent."""
    with single_threaded():
        step = max(1, -(-size // _threads_on(device)))
        step = min(step, most) if most else step
        if step >= size:
            return fn(slice(0, size))
        return torch.cat(spread(fn, [slice(b, b + step) for b in range(0, size, step)]))


@contextlib.contextmanager
def network_time() -> Iterator[None]:
    """Count the block's wall time as network arithmetic (an ALIKED or LightGlue forward): what
    the run's own network floor adds up (`network_seconds`). In an item of `spread_items`,
    1 / threads of it: the threads compute side by side."""
    start = time.perf_counter()
    try:
        yield
    finally:
        elapsed = (time.perf_counter() - start) * getattr(_scope, "share", 1.0)
        with _network_lock:
            _network[0] += elapsed


def network_seconds() -> float:
    """Seconds of network arithmetic (`network_time`) in this process so far."""
    return _network[0]


def _shared(fn: Callable[[T], R], share: float) -> Callable[[T], R]:
    """fn, with its `network_time` counted at `share` on the thread that runs it."""
    def run(item: T) -> R:
        _scope.share = share
        try:
            return fn(item)
        finally:
            _scope.share = 1.0
    return run


def spread_items(fn: Callable[[T], R], items: Iterable[T], device: torch.device | str,
                 ahead: int = 2) -> Iterator[R]:
    """fn(item) for each item, in order, as the items come: on the CPU each item runs whole on
    one of the torch threads (`spread`'s pool, ops serial), at most `ahead` items per thread
    ahead of the consumer; on a GPU or with one thread, on this thread.

    For a network run image by image or pair by pair (local features, LightGlue): an item per
    thread is faster than splitting each layer over the threads (docs/performance.md), and the
    outputs do not depend on the thread count (a convolution or matrix product split over
    threads rounds differently). `items` is read on this thread (e.g. from an h5 file)."""
    workers = _threads_on(device)
    if workers <= 1:
        yield from map(fn, items)
        return
    with single_threaded():
        running: deque = deque()
        fn = _shared(fn, 1 / workers)
        try:
            for item in items:
                running.append(_pool(workers).submit(fn, item))
                if len(running) >= ahead * workers:
                    yield running.popleft().result()
            while running:
                yield running.popleft().result()
        finally:
            for future in running:
                future.cancel()
