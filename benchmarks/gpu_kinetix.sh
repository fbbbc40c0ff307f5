#!/usr/bin/env bash
# The Kinetix matrix with the paper's preset (paper_kinetix: 10 critics, UTD 20, one env per seed)
# on one GPU: three tasks x five methods x three seeds, 100k env steps per seed, evaluation every
# 10k steps over 50 episodes with pi_rl's mean and sampled noise, env action noise 0.1.
#
#   bash benchmarks/gpu_kinetix.sh                       # on a machine with jax[cuda12]==0.9.0 installed
#   ENV_STEPS=400 EVAL_EVERY=200 UTD=1 CRITICS=2 RUNS=/tmp/try OUT=/tmp/try bash benchmarks/gpu_kinetix.sh  # a tiny CPU try
#
# Each task's methods run as the batched programs of `arli compare` (equal shapes together), one
# task after another; runs resume (runs/bench_kinetix/paper_kinetix_noise0.1/...), and the results
# go to results/kinetix/finetune_paper/ (summary.json with the claim records, one plot per task).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
ENV_STEPS=${ENV_STEPS:-100000}
EVAL_EVERY=${EVAL_EVERY:-10000}
OUT=${OUT:-results/kinetix/finetune_paper}
RUNS=${RUNS:-runs/bench_kinetix}
extra=()
[[ -n "${UTD:-}" ]] && extra+=(--utd "$UTD")
[[ -n "${CRITICS:-}" ]] && extra+=(--num-critics "$CRITICS")
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$HOME/.cache/arli-jax}
"$PY" -c "import jax; print('devices:', jax.devices())"
for task in l/mjc_swimmer l/mjc_walker l/car_launch; do
  "$PY" benchmarks/kinetix_finetune.py --preset paper_kinetix --tasks "$task" --env-steps "$ENV_STEPS" \
    --eval-every "$EVAL_EVERY" --seeds 0 1 2 --env-action-noise 0.1 --buffer-capacity 100000 --workers 1 \
    --runs "$RUNS" --out "$OUT" "${extra[@]}"
done
echo "results in $OUT"
