#!/usr/bin/env bash
# AlohaTransferCube with the paper's preset (paper_aloha: pixel SAC, 10 critics, UTD 25, H 50 / e 25,
# d = 20, d_rl = 10) on one GPU machine: scripted demonstrations, BC of the image base policy, its
# table at d = 0, 10, 20, then the seven methods x three seeds (the six noise-space methods and
# residual RL, all on the MuJoCo host engine's step clocks).
#
#   bash benchmarks/gpu_aloha.sh                     # jax[cuda12]==0.9.0 and the aloha extra installed
#   EPISODES=2 BC_EPOCHS=1 ENV_STEPS=300 EVAL_EPISODES=1 UTD=1 CRITICS=2 WARMUP=4 METHODS=arli_rtc SEEDS=0 WORKERS=1 \
#     OUT=/tmp/aloha_try RUNS=/tmp/aloha_try/runs bash benchmarks/gpu_aloha.sh      # a tiny CPU try
#   PRESET=cpu_aloha POLICY=src/arli/assets/policies/aloha_transfer_cube.msgpack ENV_STEPS=20000 \
#     WORKERS=2 bash benchmarks/gpu_aloha.sh          # the CPU preset with the shipped base policy
#
# MuJoCo steps on the CPU cores (one process per method, WORKERS at once); the SAC updates and the
# policies run on the GPU. Runs resume (RUNS/...); results go to OUT: base/ (the base table), the
# finetuning summary.json and its plot (ENV_RATE: a benchmarks/aloha_throughput.py JSON to include).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
OUT=${OUT:-results/aloha_gpu}
RUNS=${RUNS:-runs/bench_aloha}
EPISODES=${EPISODES:-100}
ENV_STEPS=${ENV_STEPS:-50000}
EVAL_EPISODES=${EVAL_EPISODES:-50}
WORKERS=${WORKERS:-6}
PRESET=${PRESET:-paper_aloha}
METHODS=${METHODS:-dsrl dsrl_rtc arli_actions arli_state arli arli_rtc residual}
SEEDS=${SEEDS:-0 1 2}
DEMOS=$RUNS/demos_scripted
POLICY=${POLICY:-$RUNS/aloha_base.msgpack}
extra=()
[[ -n "${UTD:-}" ]] && extra+=(--utd "$UTD")
[[ -n "${CRITICS:-}" ]] && extra+=(--num-critics "$CRITICS")
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$HOME/.cache/arli-jax}
"$PY" -c "import jax; print('devices:', jax.devices())"
mkdir -p "$OUT" "$RUNS"
[[ -f "$DEMOS/meta/info.json" ]] || "$PY" benchmarks/aloha_demos.py --episodes "$EPISODES" --root "$DEMOS" --stats "$OUT/demos_stats_gpu.json"
[[ -f "$POLICY" ]] || arli train-base --env aloha/transfer_cube --demos "$DEMOS" --out "$POLICY" ${BC_EPOCHS:+--epochs "$BC_EPOCHS"}
"$PY" benchmarks/kinetix_base.py --levels aloha/transfer_cube --preset "$PRESET" --base-policy "$POLICY" \
  --delays 0 10 20 --episodes "$EVAL_EPISODES" --out "$OUT/base"
STATS=$OUT/demos_stats_gpu.json; [[ -f "$STATS" ]] || STATS=
"$PY" -c "import sys; from arli.pretrain import aloha; print(open(aloha.write_card(*sys.argv[1:])).read())" \
  "$POLICY" "$OUT/base/summary.json" $STATS
"$PY" benchmarks/kinetix_finetune.py --preset "$PRESET" --tasks aloha/transfer_cube --base-policy "$POLICY" \
  --methods $METHODS --env-steps "$ENV_STEPS" --eval-every $((ENV_STEPS / 5)) \
  --seeds $SEEDS --workers "$WORKERS" --runs "$RUNS" --out "$OUT" "${extra[@]}" \
  ${ENV_RATE:+--env-throughput "$ENV_RATE"} \
  ${WARMUP:+--warmup-transitions "$WARMUP"} ${EVAL_EPISODES:+--eval-episodes "$EVAL_EPISODES"}
echo "results in $OUT"
