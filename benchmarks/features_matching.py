"""Speed of local features, LightGlue vs MNN matching and Sampson labelling on this CPU.

On a synthetic scene (320 px images, the default preset's size): images/s per extractor,
pairs/s of LightGlue and of the batched MNN matcher on the same candidate pairs (same-design
rooms, i.e. the confusing ones), how often their Sampson labels agree, and the time of Sampson
scoring for 10k pairs against the time of matching them. Also same-room precision@5 of VLAD
variants on the map images. Timings share the machine with whatever else runs: the load
average is printed; compare the ratios, measured side by side.

    python -m benchmarks.features_matching [--scene DIR] [--num_pairs 120]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from gcsa_hloc import features, geometry, global_features, ground_truth, matching, synthetic
from gcsa_hloc.capture import Capture
from gcsa_hloc.io import read_global_descriptors, read_keypoints, read_matches_flat, write_pairs


def timed(fn, *args, **kwargs):
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, help="synthetic scene (default: generate tiny)")
    parser.add_argument("--work_dir", type=Path, help="default: a temporary folder")
    parser.add_argument("--num_pairs", type=int, default=120, help="LightGlue pairs timed")
    parser.add_argument("--extractor_images", type=int, default=8)
    parser.add_argument("--sampson_pairs", type=int, default=10_000)
    args = parser.parse_args()
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="bench-fm-"))
    scene = args.scene
    if scene is None:
        scene = work / "scene"
        if not scene.exists():
            synthetic.generate(scene, preset="tiny", seed=0)
    print(f"torch threads {torch.get_num_threads()}, load average {os.getloadavg()}")

    cap = Capture(scene)
    records = {r.name: r for r in cap.session("map").images()}
    names = sorted(records)
    rooms = synthetic.load_image_rooms(scene)
    design = {(r["floor"], r["room"]): r["design"]
              for r in synthetic.load_scene_description(scene)["rooms"]}
    image_dir = scene / "sessions"

    print("\n== local features (resize None, <= 512 keypoints), images/s")
    subset = names[:: max(1, len(names) // args.extractor_images)][: args.extractor_images]
    for conf_name in ("aliked-n16", "aliked-t16", "disk"):
        out = work / f"feats-{conf_name}.h5"
        if out.exists():
            out.unlink()
        features.main(conf_name, image_dir, image_list=subset[:1], feature_path=out)  # warm-up
        _, dt = timed(features.main, conf_name, image_dir, image_list=subset, feature_path=out)
        print(f"{conf_name:12s} {(len(subset) - 1) / dt:6.2f} images/s")
    feats = work / "feats.h5"
    _, dt = timed(features.main, "aliked-n16", image_dir, image_list=names, feature_path=feats)
    kps = read_keypoints(feats, names)
    print(f"all {len(names)} map images (aliked-n16): {dt:.1f} s, "
          f"{np.mean([len(k) for k, _ in kps.values()]):.0f} keypoints/image")

    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
             if design[rooms[a]] == design[rooms[b]]]
    rng = np.random.default_rng(0)
    pairs = [pairs[i] for i in np.sort(rng.choice(len(pairs), min(args.num_pairs, len(pairs)),
                                                  replace=False))]
    pairs_path = work / "pairs.txt"
    write_pairs(pairs_path, pairs)
    print(f"\n== matching {len(pairs)} same-design map pairs "
          f"({sum(rooms[a] == rooms[b] for a, b in pairs)} same room)")
    results = {}
    for conf_name in ("aliked+lightglue", "mnn"):
        out = work / f"matches-{conf_name}.h5"
        if out.exists():
            out.unlink()
        _, dt = timed(matching.main, conf_name, pairs_path, feats, matches=out)
        results[conf_name] = (out, dt)
        print(f"{conf_name:18s} {len(pairs) / dt:8.1f} pairs/s")
    print(f"mnn / LightGlue speed: "
          f"{results['aliked+lightglue'][1] / results['mnn'][1]:.0f}x")

    cams = {n: r.camera for n, r in records.items()}
    poses = {n: r.cam_to_world for n, r in records.items()}
    labels = {}
    for conf_name, (out, _) in results.items():
        (scores, _), dt_score = timed(ground_truth.score_pairs, pairs, feats, out, cams, poses)
        labels[conf_name] = scores >= ground_truth.MIN_SCORE
        print(f"{conf_name:18s} relevant {int(labels[conf_name].sum()):4d} / {len(pairs)}, "
              f"score_pairs (with h5 reads) {dt_score / len(pairs) * 1e3:.2f} ms/pair")
    lg, mnn = labels["aliked+lightglue"], labels["mnn"]
    print(f"label agreement {np.mean(lg == mnn):.3f}; LightGlue-relevant found by mnn "
          f"{int((lg & mnn).sum())}/{int(lg.sum())}, mnn-only {int((mnn & ~lg).sum())}")
    other_floor = np.array([rooms[a][0] != rooms[b][0] for a, b in pairs])
    print(f"other-floor pairs labelled relevant: LightGlue {int((lg & other_floor).sum())}, "
          f"mnn {int((mnn & other_floor).sum())} of {int(other_floor.sum())}")

    print(f"\n== Sampson scoring of {args.sampson_pairs} pairs vs matching them")
    owner, idx0, idx1, _ = read_matches_flat(results["aliked+lightglue"][0], pairs)
    reps = int(np.ceil(args.sampson_pairs / len(pairs)))
    n_pairs = reps * len(pairs)
    counts = np.bincount(owner, minlength=len(pairs))
    owner_t = (np.tile(owner, reps) + np.repeat(np.arange(reps) * len(pairs), len(owner)))
    index = {n: i for i, n in enumerate(names)}
    pa = np.array([index[p[0]] for p in pairs])
    pb = np.array([index[p[1]] for p in pairs])
    a, b = np.tile(pa, reps), np.tile(pb, reps)
    Ks = np.stack([cams[n].calibration_matrix() for n in names])
    Ts = np.stack([poses[n] for n in names])
    offsets = np.cumsum([0] + [len(kps[n][0]) for n in names])
    pixels = np.concatenate([kps[n][0] for n in names]) + 0.5  # PINHOLE: COLMAP pixels
    x0 = np.tile(pixels[offsets[pa[owner]] + idx0], (reps, 1))
    x1 = np.tile(pixels[offsets[pb[owner]] + idx1], (reps, 1))

    def score_all():
        eps2 = geometry.flat_sampson_errors(Ks[a], Ks[b], Ts[a], Ts[b], owner_t, x0, x1)
        return ground_truth.sampson_score(eps2, owner_t, n_pairs)

    score_all()
    _, dt_sampson = timed(score_all)
    print(f"{n_pairs} pairs, {len(owner_t)} matches ({counts.mean():.0f}/pair): "
          f"Sampson scoring {dt_sampson:.3f} s")
    for conf_name, (_, dt) in results.items():
        t_match = dt / len(pairs) * n_pairs
        print(f"matching them with {conf_name:18s} {t_match:8.1f} s -> Sampson / matching = "
              f"{dt_sampson / t_match:.5f}")

    print("\n== VLAD on the map images: precision@5 (self excluded) of same room / same design")
    room_ids = {r: i for i, r in enumerate(sorted(set(rooms.values())))}
    room_of = np.array([room_ids[rooms[n]] for n in names])
    design_of = np.array([design[rooms[n]] for n in names])
    for k, power in ((16, 0.5), (64, 0.5), (64, 1.0)):
        out = work / f"global-vlad-{k}-{power}.h5"
        for p in (out, global_features.vocabulary_path(out)):
            if p.exists():
                p.unlink()
        conf = {**global_features.confs["vlad"], "num_clusters": k, "power": power}
        _, dt = timed(global_features.main, conf, feats, global_path=out)
        _, desc = read_global_descriptors(out, names)
        sim = desc @ desc.T
        np.fill_diagonal(sim, -np.inf)
        top = np.argsort(-sim, axis=1)[:, :5]
        same_room = np.mean(room_of[top] == room_of[:, None])
        same_design = np.mean(design_of[top] == design_of[:, None])
        print(f"K={k:3d} power={power}: {desc.shape[1]}-D, room {same_room:.3f}, "
              f"design {same_design:.3f}, {dt:.1f} s")
    print(f"(chance: room {np.mean(room_of[:, None] == room_of[None]):.3f}, design "
          f"{np.mean(design_of[:, None] == design_of[None]):.3f}; same-design rooms on other "
          "floors look alike by construction)")


if __name__ == "__main__":
    main()
