"""How hard the synthetic scene is for visual retrieval, and how much radios help.

On a generated scene (default preset), for every query image of query_val_phone and
query_val_hololens (rigs expanded): is the top-1 map image by the project's default global
descriptor (ALIKED + VLAD) on the wrong floor, and is the nearest map image by radio descriptor
alone (gcsa_hloc.side_info's descriptors, 10 s window, past-only for queries; L2) on the right
floor? Targets: >= 25% wrong floor visually, >= 90% right floor by radio.

    python -m benchmarks.scene_difficulty --work outputs/difficulty [--preset default --seed 0]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from gcsa_hloc import features, global_features, side_info, synthetic
from gcsa_hloc.capture import Capture, RadioMeasurements
from gcsa_hloc.io import read_global_descriptors

WINDOW_S = 10.0


def radio_descriptors(records, radios: RadioMeasurements, vocab: list[str], past_only: bool
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Radio descriptors (N, V) from side_info (500 = unseen) and a has-radio mask (N,)."""
    desc = side_info.radio_descriptors(records, np.full(len(records), past_only), radios, vocab,
                                       WINDOW_S)
    return desc, (desc < side_info.DELTA_MAX).any(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=Path("outputs/difficulty"))
    parser.add_argument("--preset", default="default", choices=sorted(synthetic.PRESETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--feature_conf", default=features.DEFAULT_CONF)
    args = parser.parse_args()

    scene = args.work / f"scene-{args.preset}-{args.seed}"
    if not (scene / "sessions").exists():
        t = time.time()
        synthetic.generate(scene, preset=args.preset, seed=args.seed)
        print(f"generated {scene} in {time.time() - t:.1f} s")
    cap = Capture(scene)
    sessions = {sid: cap.session(sid) for sid in ("map", "query_val_phone", "query_val_hololens")}
    db = sessions["map"].images()
    queries = {sid: sessions[sid].query_images()
               for sid in ("query_val_phone", "query_val_hololens")}
    names = [r.name for r in db] + [r.name for q in queries.values() for r in q]

    t = time.time()
    feats = features.main(args.feature_conf, scene / "sessions", image_list=names,
                          feature_path=args.work / f"feats-{args.preset}-{args.seed}.h5")
    gpath = global_features.main(global_features.DEFAULT_CONF, feats,
                                 global_path=args.work / f"global-{args.preset}-{args.seed}.h5")
    print(f"features + VLAD in {time.time() - t:.1f} s")
    rooms = synthetic.load_image_rooms(scene)
    _, db_desc = read_global_descriptors(gpath, [r.name for r in db])
    db_floor = np.array([rooms[r.name][0] for r in db])
    db_room = np.array([rooms[r.name] for r in db])

    radios = RadioMeasurements.concatenate([s.radios() for s in sessions.values()])
    vocab = side_info.radio_vocabulary([radios])
    db_radio, db_has = radio_descriptors(db, radios, vocab, past_only=False)

    print(f"scene {args.preset} seed {args.seed}: {len(db)} map images, "
          f"{sum(db_has)} with radios, {len(vocab)} radio sources")
    totals = dict(q=0, vis_wrong=0, vis_wrong_room=0, radio_q=0, radio_right=0, radio_room=0)
    for sid, recs in queries.items():
        _, q_desc = read_global_descriptors(gpath, [r.name for r in recs])
        q_floor = np.array([rooms[r.name][0] for r in recs])
        q_room = np.array([rooms[r.name] for r in recs])
        top1 = np.argmax(q_desc @ db_desc.T, 1)
        vis_wrong = db_floor[top1] != q_floor
        vis_wrong_room = np.any(db_room[top1] != q_room, 1)
        q_radio, q_has = radio_descriptors(recs, radios, vocab, past_only=True)
        d = np.linalg.norm(q_radio[:, None] - db_radio[None], axis=-1)
        d[:, ~db_has] = np.inf
        nn = np.argmin(d, 1)
        radio_right = (db_floor[nn] == q_floor)[q_has]
        radio_room = np.all(db_room[nn] == q_room, 1)[q_has]
        print(f"{sid}: {len(recs)} query images | visual top-1 wrong floor "
              f"{vis_wrong.mean():.1%}, wrong room {vis_wrong_room.mean():.1%} | radio NN right "
              f"floor {radio_right.mean() if len(radio_right) else float('nan'):.1%}, right room "
              f"{radio_room.mean() if len(radio_room) else float('nan'):.1%} "
              f"({q_has.sum()} with radios)")
        totals["q"] += len(recs)
        totals["vis_wrong"] += int(vis_wrong.sum())
        totals["vis_wrong_room"] += int(vis_wrong_room.sum())
        totals["radio_q"] += int(q_has.sum())
        totals["radio_right"] += int(radio_right.sum())
        totals["radio_room"] += int(radio_room.sum())
    print(f"ALL: {totals['q']} query images | visual top-1 wrong floor "
          f"{totals['vis_wrong'] / totals['q']:.1%} (target >= 25%), wrong room "
          f"{totals['vis_wrong_room'] / totals['q']:.1%} | radio NN right floor "
          f"{totals['radio_right'] / max(totals['radio_q'], 1):.1%} (target >= 90%), right room "
          f"{totals['radio_room'] / max(totals['radio_q'], 1):.1%} over {totals['radio_q']} "
          f"query images with radios")


if __name__ == "__main__":
    main()
