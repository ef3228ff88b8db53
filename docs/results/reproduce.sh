#!/usr/bin/env bash
# Regenerates every table and time of the README, in this order; run it from the repository
# root with the package installed (pip install -e .):
#
#   bash docs/results/reproduce.sh 2>&1 | tee docs/results/reproduce.log
#
# docs/results/reproduce.log is the log behind the README's figures. Steps already in
# outputs/ are reused (the main job's "Time per step" then shows only what was computed):
# for the cold times, start from an empty outputs/ (about 70 minutes on 2 CPU cores).
set -euo pipefail
TIMEFORMAT="wall time: %1R s"
run() { echo; echo "\$ $*"; time "$@"; }
echo "reproduce.sh on $(hostname), $(date -u +%Y-%m-%dT%H:%MZ), $(nproc) cores, commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')"

# 1. The README's first command (cold when outputs/ is empty), then every re-ranker + oracle.
run python -m pipelines.lamar_localize --reranker none gcsa --no_pictures
run python -m pipelines.lamar_localize --reranker all --oracle
run python -m pipelines.compare_rerankers --results outputs/results/synthetic-default-seed0/results.json

# 2. The same command with seeds 1 and 2 (each its own scene, labels, training, RANSAC): spread.
for seed in 1 2; do
    run python -m pipelines.lamar_localize --reranker none gcsa --seed "$seed" --no_pictures
done
run python -m pipelines.seed_spread outputs/results/synthetic-default-seed{0,1,2}/results.json \
    --output outputs/results/seed-spread.json

# 3. A scene the defaults were not tuned on: another seed and 4 floors.
scene=datasets/synth-seed1-floors4
[ -d "$scene/sessions" ] || run python -m gcsa_hloc.synthetic --output "$scene" --preset default \
    --seed 1 --floors 4
run python -m pipelines.lamar_localize --scene_dir "$scene" --reranker all --oracle

# 4. The hloc drop-in on the default scene exported to hloc's layout.
[ -d datasets/hloc-synth ] || run python -m gcsa_hloc.hloc_export \
    --scene outputs/scenes/synthetic-default-seed0 --output datasets/hloc-synth
run python -m pipelines.hloc_example --dataset datasets/hloc-synth --outputs outputs/hloc-synth \
    --reranker none gcsa --num_loc 1 10 --matcher mnn
