"""Coarse CPU parallelism of the small-op kernels: single_threaded scopes, spread over threads,
batch slices; and that the affinities give the same numbers at any thread count."""
import math
import threading
from pathlib import Path

import pytest
import torch

from gcsa_hloc.affinity import heading_affinity, positional_db, radio_affinity
from gcsa_hloc.geometry import fov_may_overlap, fov_overlap_views, sector_overlap
from gcsa_hloc.threads import (available_threads, network_seconds, network_time, single_threaded,
                               spread, spread_batch, spread_items)


def with_threads(n: int):
    class Scope:
        def __enter__(self):
            self.before = torch.get_num_threads()
            torch.set_num_threads(n)

        def __exit__(self, *exc):
            torch.set_num_threads(self.before)
    return Scope()


def test_single_threaded_nests_restores_and_remembers_the_outer_count():
    with with_threads(2):
        with single_threaded():
            assert torch.get_num_threads() == 1 and available_threads() == 2
            with single_threaded():
                assert torch.get_num_threads() == 1 and available_threads() == 2
            assert available_threads() == 2
        assert torch.get_num_threads() == 2 and available_threads() == 2


def test_spread_uses_other_threads_whose_ops_are_single_threaded():
    seen = {}

    def work(i):
        seen[i] = (threading.get_ident(), torch.get_num_threads())
        return torch.full((3,), float(i)) * 2

    with with_threads(2):
        out = spread(work, list(range(6)))
    assert [float(o[0]) for o in out] == [2.0 * i for i in range(6)]  # order kept
    assert all(n == 1 for _, n in seen.values())
    assert threading.get_ident() not in {t for t, _ in seen.values()}  # ran on the pool
    with with_threads(1):
        seen.clear()
        spread(work, list(range(3)))
    assert {t for t, _ in seen.values()} == {threading.get_ident()}  # one thread: inline


def test_spread_batch_slices_cover_the_batch_once():
    calls = []

    def fn(part):
        calls.append((part.start, part.stop))
        return torch.arange(10)[part]

    with with_threads(2):
        out = spread_batch(fn, 10, torch.device("cpu"), most=3)
    assert torch.equal(out, torch.arange(10))
    assert sorted(calls) == [(0, 3), (3, 6), (6, 9), (9, 12)]
    calls.clear()
    assert torch.equal(spread_batch(fn, 10, torch.device("cpu")), torch.arange(10))


def random_cameras(B: int, N: int, seed: int, spread_m: float = 25.0):
    g = torch.Generator().manual_seed(seed)
    yaw = torch.rand(B, N, generator=g, dtype=torch.float64) * 2 * math.pi
    f = torch.stack([yaw.cos(), yaw.sin(), torch.zeros_like(yaw)], -1)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(f)
    x = torch.linalg.cross(f, up)
    T = torch.eye(4, dtype=torch.float64).repeat(B, N, 1, 1)
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2] = x, torch.linalg.cross(f, x), f
    T[..., :2, 3] = torch.rand(B, N, 2, generator=g, dtype=torch.float64) * spread_m
    T[..., 2, 3] = 1.5 + 4.0 * torch.randint(0, 2, (B, N), generator=g)
    return T


def test_affinities_do_not_depend_on_the_thread_count_or_the_batch_split():
    T = random_cameras(9, 40, 0)
    has = torch.rand(9, 40, generator=torch.Generator().manual_seed(1)) > 0.1
    radio = torch.rand(9, 41, 30, generator=torch.Generator().manual_seed(2)) * 80
    has_radio = torch.ones(9, 41, dtype=torch.bool)
    heading = torch.rand(9, 41, generator=torch.Generator().manual_seed(3)) * 6
    results = {}
    for n in (1, 2):
        with with_threads(n):
            results[n] = (positional_db(T, has), radio_affinity(radio, has_radio),
                          heading_affinity(heading, has_radio))
    for a, b in zip(*results.values()):
        assert torch.equal(a, b)
    one_by_one = torch.cat([positional_db(T[b:b + 1], has[b:b + 1]) for b in range(9)])
    assert torch.equal(results[2][0], one_by_one)


def test_pair_filter_is_conservative_and_prunes():
    T = random_cameras(1, 300, 4, spread_m=40.0)[0]
    pos, yaw = T[:, :3, 3], torch.atan2(T[:, 1, 2], T[:, 0, 2])
    exact = fov_overlap_views(pos[:, None], yaw[:, None], pos[None], yaw[None])
    may = fov_may_overlap(pos[:, None], yaw[:, None], pos[None], yaw[None])
    assert not (exact > 0)[~may].any()  # never drops an overlapping pair
    assert may.float().mean() < 0.8 * (torch.cdist(pos[:, :2], pos[:, :2]) <= 20).float().mean()
    for angle in (0.4, 2.6):  # narrow and wide sectors: their own enclosing circles
        exact = fov_overlap_views(pos[:, None], yaw[:, None], pos[None], yaw[None], angle=angle)
        may = fov_may_overlap(pos[:, None], yaw[:, None], pos[None], yaw[None], angle=angle)
        assert not (exact > 0)[~may].any()


def test_sector_overlap_same_at_one_and_two_threads_over_many_chunks():
    g = torch.Generator().manual_seed(5)
    ca = torch.rand(70000, 2, generator=g, dtype=torch.float64) * 30
    cb = torch.rand(70000, 2, generator=g, dtype=torch.float64) * 30
    ha, hb = torch.rand(2, 70000, generator=g, dtype=torch.float64) * 6
    with with_threads(1):
        one = sector_overlap(ca, ha, cb, hb, 10.0)
    with with_threads(2):
        two = sector_overlap(ca, ha, cb, hb, 10.0)
    assert torch.equal(one, two) and (one > 0).sum() > 1000


def test_positional_kernel_ops_run_single_threaded_whatever_the_batch(monkeypatch):
    import gcsa_hloc.affinity as affinity
    from gcsa_hloc.geometry import views

    seen = []
    for module, name in [(affinity, "fov_may_overlap"), (views, "_overlap_in_frame_of_a")]:
        original = getattr(module, name)

        def spy(*args, _f=original, **kwargs):
            seen.append(torch.get_num_threads())
            return _f(*args, **kwargs)
        monkeypatch.setattr(module, name, spy)
    T = random_cameras(4, 30, 6, spread_m=10.0)
    with with_threads(2):
        for B in (1, 4):
            positional_db(T[:B], torch.ones(B, 30, dtype=torch.bool))
        assert torch.get_num_threads() == 2
    assert len(seen) >= 4 and set(seen) == {1}


def test_spread_works_in_a_forked_child():
    import multiprocessing

    def work(i):
        return torch.full((2,), float(i))

    with with_threads(2):
        spread(work, list(range(8)))  # the parent's pool exists, its threads idle
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(1) as pool:  # without gcsa_hloc.threads' fork handler the child hangs
        assert pool.apply_async(_spread_in_child, ()).get(timeout=60) == [0.0, 2.0, 4.0]


def _spread_in_child():
    with with_threads(2):
        return [float(t[0]) for t in spread(lambda i: torch.full((1,), 2.0 * i), [0, 1, 2])]


def test_spread_items_keeps_order_reads_ahead_boundedly_and_runs_on_the_pool():
    read, seen = [], {}

    def items():
        for i in range(20):
            read.append(i)
            yield i

    def work(i):
        seen[i] = (threading.get_ident(), torch.get_num_threads())
        return i * i

    with with_threads(2):
        outputs = spread_items(work, items(), "cpu", ahead=2)
        assert next(outputs) == 0
        assert len(read) <= 2 * 2 + 1  # not the whole input at once
        assert list(outputs) == [i * i for i in range(1, 20)]
        assert torch.get_num_threads() == 2  # restored once exhausted
    assert all(n == 1 for _, n in seen.values())
    assert threading.get_ident() not in {t for t, _ in seen.values()}
    seen.clear()
    with with_threads(2):  # a GPU device: on this thread, as the items come
        assert list(spread_items(work, range(3), "cuda")) == [0, 1, 4]
    assert {t for t, _ in seen.values()} == {threading.get_ident()}


def test_spread_items_raises_the_error_of_an_item():
    def work(i):
        if i == 3:
            raise ValueError("item 3")
        return i

    with with_threads(2):
        outputs = spread_items(work, range(8), "cpu")
        assert [next(outputs) for _ in range(3)] == [0, 1, 2]
        with pytest.raises(ValueError, match="item 3"):
            next(outputs)
        assert torch.get_num_threads() == 2



# Loaded first by the interpreter (PYTHONPATH): records THP_MEM_ALLOC_ENABLE at the moment
# torch is first imported, and prints it at exit.
PROBE = """
import atexit, os, sys

class TorchProbe:
    seen = "not imported"

    def find_spec(self, name, path=None, target=None):
        if name == "torch" and TorchProbe.seen == "not imported":
            TorchProbe.seen = os.environ.get("THP_MEM_ALLOC_ENABLE")
        return None

sys.meta_path.insert(0, TorchProbe())
atexit.register(lambda: sys.stderr.write(f"THP at torch import: {TorchProbe.seen}\\n"))
"""


@pytest.mark.parametrize("start, expected", [
    (["-m", "gcsa_hloc.features", "--help"], "1"),
    (["-m", "pipelines.lamar_localize", "--help"], "1"),
    (["-m", "benchmarks.rerank_speed", "--help"], "1"),
    (["-c", "import gcsa_hloc.features"], "None"),  # a library import sets nothing
    (["-c", "import pipelines.lamar_localize"], "None"),
])
@pytest.mark.parametrize("preset", [None, "0"])
def test_programs_turn_torch_huge_pages_on_before_torch_loads(start, expected, preset, tmp_path):
    """A `python -m` start of the project's modules sets THP_MEM_ALLOC_ENABLE (read by torch's
    CPU allocator when torch loads) before torch is imported, unless the user set it; importing
    the package from a user's program leaves the process alone."""
    import os
    import subprocess
    import sys

    (tmp_path / "sitecustomize.py").write_text(PROBE)
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path), str(Path(__file__).parents[1])])
    if preset is not None:
        env["THP_MEM_ALLOC_ENABLE"] = preset
    err = subprocess.run([sys.executable, *start], env=env, capture_output=True, text=True,
                         check=True, cwd=Path(__file__).parents[1]).stderr
    assert f"THP at torch import: {preset or expected}" in err, err


def test_network_time_counts_an_item_at_its_share_of_the_threads():
    """`network_time` inside items spread over 2 threads adds half of each block's wall time
    (the threads compute side by side): at least half the blocks' durations, and no more than
    the spread's wall time, which their sum (2/3 of each thread's busy time) would exceed.
    On this thread, all of it."""
    import time

    def work(i):
        with network_time():
            time.sleep(0.02)
        time.sleep(0.01)  # outside the block: not counted
        return i

    with with_threads(2):
        before, start = network_seconds(), time.perf_counter()
        assert list(spread_items(work, range(8), "cpu")) == list(range(8))
        wall, counted = time.perf_counter() - start, network_seconds() - before
    assert 8 * 0.02 / 2 <= counted <= wall  # the sum over the threads would exceed the wall
    before = network_seconds()
    work(0)
    assert network_seconds() - before >= 0.02
