#!/usr/bin/env bash
# Regenerates the README's result tables, in this order; run it from the repository root with
# the package installed (pip install -e .):
#
#   bash docs/results/reproduce.sh 2>&1 | tee docs/results/reproduce.log
#
# docs/results/reproduce.log is the log behind the README's figures. Steps already in the
# outputs folder ($OUTPUTS, default outputs/) are reused; from an empty one this takes 60 to
# 120 minutes on 2 CPU cores (each scene seed's features and LightGlue matching dominate).
set -euo pipefail
# 2 torch threads and AVX2 kernels, as on the machine behind the log: the same log on any
# x86-64 processor with AVX2 or AVX-512 (docs/reproducing.md)
. "$(dirname "$0")/kernels-avx2.sh"
OUT=${OUTPUTS:-outputs}
TIMEFORMAT="wall time: %1R s"
run() { echo; echo "\$ $*"; time "$@"; }
echo "reproduce.sh on $(hostname), $(date -u +%Y-%m-%dT%H:%MZ), $(nproc) cores," \
     "commit $(git rev-parse --short HEAD 2>/dev/null || echo '?'); $(python -m gcsa_hloc.environment)"
MAIN=(--outputs "$OUT" --reranker none gcsa --no_pictures)

# 1. The headline: the main job on 5 scene seeds (each its own scene, labels, RANSAC).
run python -m pipelines.seed_spread --seeds 0 1 2 3 4 -- "${MAIN[@]}"

# 2. Training stability: the default scene (seed 0), 5 training seeds, all else shared; first
#    the training before the ensemble (--train_conf cpu_single) as the baseline of its means.
spread_of_conf() {  # $1 scene name, $2 train conf, then the main job's extra flags
    local name=$1 conf=$2; shift 2
    run python -m pipelines.seed_spread --train_seeds 0 1 2 3 4 \
        --output "$OUT/results/spread-$name-$conf-train_seeds0-1-2-3-4.json" -- "${MAIN[@]}" \
        --train_conf "$conf" --json "$OUT/results/$name/$conf-train{seed}/results.json" "$@"
    run python -m pipelines.seed_spread --train_seeds 0 1 2 3 4 \
        --baseline "$OUT/results/$name/$conf"-train{0,1,2,3,4}/results.json -- "${MAIN[@]}" "$@"
}
spread_of_conf synthetic-default-seed0 cpu_single

# 3. The same on a scene the defaults were not tuned on: another seed and 4 floors.
scene=$OUT/scenes/synth-seed1-floors4
[ -d "$scene/sessions" ] || run python -m gcsa_hloc.synthetic --output "$scene" \
    --preset default --seed 1 --floors 4
spread_of_conf "$(basename "$scene")" cpu_single --scene_dir "$scene"
#    Both scenes together: each cell's difference to the training before the ensemble, averaged
#    over the two scenes (1/sqrt(2) of the chance in one scene's 5 runs a side).
both=()
for name in synthetic-default-seed0 "$(basename "$scene")"; do
    both+=(--runs "$OUT/results/$name"/train-seed{0,1,2,3,4}/results.json
           --baseline "$OUT/results/$name"/cpu_single-train{0,1,2,3,4}/results.json)
done
run python -m pipelines.conf_difference "${both[@]}" \
    --output "$OUT/results/difference-cpu-cpu_single.json"

# 4. Another processor's kernels: torch's portable CPU code instead of AVX2 changes local
#    features and everything after them (own outputs folder: the cache cannot tell).
ATEN_CPU_CAPABILITY=default run python -m pipelines.lamar_localize --outputs "$OUT-aten-default" \
    --reranker none gcsa --no_pictures
ATEN_CPU_CAPABILITY=default run python -m pipelines.lamar_localize --outputs "$OUT-aten-default" \
    --reranker none gcsa --no_pictures --scene_dir "$scene"
#    Where the default scene's run lands against step 1's prediction intervals:
run python -m pipelines.seed_spread "$OUT"/results/synthetic-default-seed{0,1,2,3,4}/results.json \
    --compare "$OUT-aten-default/results/synthetic-default-seed0/results.json"

# 5. The hloc drop-in (pipelines.hloc_example: GCSA trained on the reference model alone, no
#    radio) on the hloc exports of step 1's five scenes, and on step 3's scene over 5 training
#    seeds; each run's recall and held-out gain in a results.json that seed_spread reads.
HLOC=(--reranker none gcsa --num_loc 1 10 --matcher mnn)
export_scene() {  # the hloc layout of a scene, once
    [ -d "$2/images" ] || run python -m gcsa_hloc.hloc_export --scene "$1" --output "$2"
}
for seed in 0 1 2 3 4; do
    name=synthetic-default-seed$seed
    export_scene "$OUT/scenes/$name" "$OUT/hloc/datasets/$name"
    run python -m pipelines.hloc_example --dataset "$OUT/hloc/datasets/$name" \
        --outputs "$OUT/hloc/outputs/$name" "${HLOC[@]}"
done
run python -m pipelines.seed_spread "$OUT"/hloc/outputs/synthetic-default-seed{0,1,2,3,4}/results.json
name=$(basename "$scene")
export_scene "$scene" "$OUT/hloc/datasets/$name"
for seed in 0 1 2 3 4; do
    run python -m pipelines.hloc_example --dataset "$OUT/hloc/datasets/$name" \
        --outputs "$OUT/hloc/outputs/$name" "${HLOC[@]}" --train_seed "$seed" \
        --json "$OUT/hloc/outputs/$name/results-train$seed.json"
done
run python -m pipelines.seed_spread "$OUT/hloc/outputs/$name"/results-train{0,1,2,3,4}.json
