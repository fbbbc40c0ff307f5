#!/usr/bin/env bash
# The ablation matrix (benchmarks/ablations.py: state, delay and RL-delay studies) with the paper's
# preset (paper_kinetix: 10 critics, UTD 20) on one GPU, 100k env steps per seed, seeds 0 1 2,
# env action noise 0.1 (the preset's), evaluation every 10k steps.
#
#   bash benchmarks/gpu_ablations.sh                      # on a machine with jax[cuda12]==0.9.0 installed
#   ENV_STEPS=400 EVAL_EVERY=200 UTD=1 CRITICS=2 RUNS=/tmp/try OUT=/tmp/try STUDIES=rl_delay bash benchmarks/gpu_ablations.sh
#
# Runs resume (runs/ablations/paper_kinetix_noise0.1/...); results go to results/ablations_paper/.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
extra=()
[[ -n "${UTD:-}" ]] && extra+=(--utd "$UTD")
[[ -n "${CRITICS:-}" ]] && extra+=(--num-critics "$CRITICS")
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$HOME/.cache/arli-jax}
"$PY" -c "import jax; print('devices:', jax.devices())"
"$PY" benchmarks/ablations.py --preset paper_kinetix --studies ${STUDIES:-state delay rl_delay} \
  --env-steps "${ENV_STEPS:-100000}" --eval-every "${EVAL_EVERY:-10000}" --seeds 0 1 2 --buffer-capacity 100000 \
  --workers 1 --runs "${RUNS:-runs/ablations}" --out "${OUT:-results/ablations_paper}" "${extra[@]}"
