"""Generation time and size of the synthetic LaMAR scene per preset.

    python -m benchmarks.dev.synthetic_scene [--presets tiny default] [--seed 0] [--num_workers N]
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from gcsa_hloc import synthetic


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (render workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _data_lines(path: Path) -> list[str]:
    if not path.exists():
        return []
    return [x for x in path.read_text().splitlines() if x.strip() and not x.startswith("#")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "default"],
                        choices=sorted(synthetic.PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num_workers", type=int, default=None)
    args = parser.parse_args()
    for preset in args.presets:
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp) / "scene"
            t0, c0 = time.perf_counter(), _cpu_seconds()
            synthetic.generate(root, preset=preset, seed=args.seed, num_workers=args.num_workers)
            wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
            s = root / "sessions"
            counts = {sid: len(_data_lines(s / sid / "images.txt"))
                      for sid in ("map", "query_val_phone", "query_val_hololens")}
            keys = {sid: len(_data_lines(s / sid / "queries.txt"))
                    for sid in ("query_val_phone", "query_val_hololens")}
            wifi = sum(len(_data_lines(s / sid / "wifi.txt")) for sid in counts)
            bt = sum(len(_data_lines(s / sid / "bt.txt")) for sid in counts)
            subs = {sid: len(_data_lines(s / sid / "proc/subsessions.txt")) for sid in counts}
            floors = {fr[0] for fr in synthetic.load_image_rooms(root).values()}
            n = sum(counts.values())
            print(f"{preset:8s} {wall:6.1f} s wall ({cpu:5.1f} s CPU incl. render workers), "
                  f"{n} images ({wall / n * 1000:.0f} ms/image): map {counts['map']} "
                  f"({subs['map']} subsessions), phone queries {keys['query_val_phone']} "
                  f"({subs['query_val_phone']} subsessions), HoloLens rig queries "
                  f"{keys['query_val_hololens']} = {counts['query_val_hololens']} images "
                  f"({subs['query_val_hololens']} subsessions), {len(floors)} floors, "
                  f"{wifi} WiFi rows, {bt} BT rows")


if __name__ == "__main__":
    main()
