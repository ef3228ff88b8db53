"""Where this process stands in a torchrun process group, and how a step shares its work.

Without torchrun (WORLD_SIZE unset or 1) every function here is a no-op around the step's own
code: one process, one output file, written as before. Under `torchrun --nproc_per_node N`
(on one node or several: only RANK, WORLD_SIZE and LOCAL_RANK are read) a step that writes an
hloc h5 file (features, matching, the matching of the labels) runs `h5_share`:

1. rank 0 merges the part files that a killed run left (`merge_parts`), then lists the items
   still missing from the output and sends that list to every rank (so all ranks agree on it);
2. each rank takes its `shard` of the list (contiguous blocks, aligned to the step's batch
   size, so every batch is the one a single process computes) and appends it to its own part
   file `<output>.part-<rank>-of-<world>` beside the output;
3. a barrier, then rank 0 appends every part to the output through `H5Appender` (locked, in
   place, item by item: the same datasets and attributes, byte for byte, as one process writes)
   and removes the parts; a last barrier, and every rank returns the output path.

A kill at any point leaves the output holding only complete items and the parts holding the
rest of what was computed; the next run merges those first and computes only what is missing.
The process group uses gloo on CPUs and nccl on GPUs; each rank uses cuda:LOCAL_RANK. A step
that is not sharded runs on rank 0 inside `alone()`, where this process counts as one of one,
while the other ranks wait for it (`steps.Steps.run`); the group's timeout (`WAIT`) is long
enough for such a step (a training) to take hours.
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Callable, Iterator, Sequence, TypeVar

import torch
import torch.distributed as dist

from . import logger
from .backends import resolve_device
from .io import LOCK_SUFFIX, H5Appender, h5_items, locked, opened_h5

T = TypeVar("T")
WAIT = timedelta(hours=24)  # how long a rank waits in a collective for the others
_alone = [False]  # inside `alone()`: no process group is used


@dataclass
class Dist:
    """Process group position (rank 0 of 1 without torchrun) and the device of this process."""

    rank: int
    world: int
    device: torch.device


def init_distributed(device: str | torch.device | None = None) -> Dist:
    """Join the torchrun process group if there is one (nccl on CUDA, gloo on the CPU) and
    resolve the device of this process (`backends.resolve_device`: cuda:LOCAL_RANK under
    torchrun). Joining twice (several steps in one process) reuses the group."""
    dev = resolve_device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1 or _alone[0]:
        return Dist(0, 1, dev)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", timeout=WAIT)
    return Dist(dist.get_rank(), dist.get_world_size(), dev)


@contextlib.contextmanager
def alone() -> Iterator[None]:
    """Run the block as a single process would, also under torchrun: `init_distributed` gives
    rank 0 of 1 (a step that rank 0 runs by itself: one output, no collective)."""
    before, _alone[0] = _alone[0], True
    try:
        yield
    finally:
        _alone[0] = before


def barrier(d: Dist) -> None:
    """Wait for every rank (a no-op without a process group)."""
    if d.world > 1:
        dist.barrier()


def broadcast(d: Dist, value: T) -> T:
    """Rank 0's `value` on every rank (picklable; returned as is without a process group)."""
    if d.world <= 1:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def on_first_rank(d: Dist, fn: Callable[[], T]) -> T:
    """Run `fn` on rank 0 only (a step we do not shard, e.g. one of hloc's) and return its
    result on every rank once it is done."""
    result = fn() if d.rank == 0 else None
    return broadcast(d, result)


def shard(items: Sequence[T], rank: int, world: int, chunk: int = 1) -> list[T]:
    """The share of `rank` among `world` ranks: contiguous blocks of whole `chunk`s (a step's
    batches), as even as chunks allow; the shares are disjoint, in order and cover `items`."""
    num_chunks = -(-len(items) // chunk)
    start, stop = (num_chunks * r // world * chunk for r in (rank, rank + 1))
    return list(items[start:stop])


def part_path(path: Path, rank: int, world: int) -> Path:
    """The part file of `rank` beside the output `path`."""
    return path.with_name(f"{path.name}.part-{rank}-of-{world}")


def part_files(path: Path) -> list[Path]:
    """Every part file beside `path` (of any world size), by rank."""
    parts = path.parent.glob(f"{path.name}.part-*-of-*")
    return sorted(parts, key=lambda p: [int(x) for x in p.name.rsplit(".part-", 1)[1]
                                        .split("-of-")])


def remove_part(part: Path) -> None:
    """Remove a part file (under its lock, so no append is cut) and then its lock file."""
    with locked(part):
        part.unlink()
    part.with_name(f".{part.name}{LOCK_SUFFIX}").unlink(missing_ok=True)


def merge_parts(path: Path, required: Sequence[str], overwrite: bool = False,
                batch_size: int = 256) -> int:
    """Append the complete items of every part file of `path` to it (through `H5Appender`:
    locked, in place, items already there kept unless `overwrite`) and remove the parts;
    returns the number of items merged. Each part is removed only once its items are written.
    """
    path, required = Path(path), set(required)
    merged = 0
    parts = part_files(path)
    if not parts:
        return 0
    with H5Appender(path, required, batch_size=batch_size, overwrite=overwrite) as output:
        for part in parts:
            with opened_h5(part) as fd:
                for name, keys in sorted(h5_items(fd).items()):
                    if not required <= keys or (name in output.done and not overwrite):
                        continue  # cut short by a kill / already in the output
                    keys = sorted(keys, key=lambda k: (k in required, k))  # required last
                    group = fd[name]
                    output.add(name, {k: group[k][()] for k in keys},
                               {k: dict(group[k].attrs) for k in keys if len(group[k].attrs)})
                    merged += 1
            output.flush()
            remove_part(part)
    logger.info("Merged %d items of %d part file(s) into %s.", merged, len(parts), path)
    return merged


@dataclass
class Share:
    """The work of one rank: its `items`, and `pending`, every item missing from the output
    (the same list on every rank)."""

    items: list
    pending: list


def rank_note(d: Dist, share: Share) -> str:
    """For a step's log line: ' (rank r of w, k of the n pending)' under torchrun, else ''."""
    if d.world <= 1:
        return ""
    return f" (rank {d.rank} of {d.world}, {len(share.items)} of the {len(share.pending)} pending)"


@contextlib.contextmanager
def h5_share(d: Dist, path: Path, required: Sequence[str],
             pending: Callable[[set[str]], list], batch_size: int = 256,
             overwrite: bool = False, chunk: int = 1) -> Iterator[tuple[H5Appender, Share]]:
    """An appender for this rank's share of the items of the h5 output `path` and the share.

    `pending(done)` lists the items still to compute given the complete ones in the output.
    One process: the output's own `H5Appender` and every pending item (as without torchrun).
    Under torchrun: the share and part file of this rank; on leaving, the parts are merged
    into `path` by rank 0 between two barriers (module docstring)."""
    path = Path(path)
    if d.world <= 1:
        with H5Appender(path, required, batch_size=batch_size, overwrite=overwrite) as output:
            todo = pending(output.done)
            yield output, Share(todo, todo)
        return
    todo = None
    if d.rank == 0:
        if overwrite:
            for part in part_files(path):  # of a killed run, computed before the overwrite
                remove_part(part)
        else:
            merge_parts(path, required, batch_size=batch_size)
        with H5Appender(path, required, overwrite=overwrite) as output:
            todo = pending(output.done)
    todo = broadcast(d, todo)
    mine = shard(todo, d.rank, d.world, chunk)
    with H5Appender(part_path(path, d.rank, d.world), required, batch_size=batch_size) as output:
        yield output, Share(mine, todo)
    barrier(d)
    if d.rank == 0:
        merge_parts(path, required, overwrite, batch_size)
    barrier(d)
