#!/usr/bin/env bash
# car_launch's PPO expert at the RTC pipeline's budget (`arli pretrain --preset rtc`: 65.5M steps,
# 2048 envs x 64 steps, 500 iterations) with the level's recipe (docs/reproduce.md: dense reward at
# scale 1.0, PPO resets along 8 random-shooting solutions), on one bare, offline GPU machine inside
# BUDGET_S seconds (default 540 of the 600 a command may run); resumable across commands.
#
#   bash benchmarks/gpu/run_car_launch_ppo.sh     # device tool: carry ["benchmarks/gpu/wheels"] (+ "runs/pretrain_rtc" to resume on a fresh machine)
#   OUT=/tmp/gpu_out BUDGET_S=300 START=1 PY=/tmp/gpuimage/bin/python DELAY_EPISODES=4 \
#     EXTRA="--ppo.total-timesteps 4096 --ppo.num-envs 32 --ppo.num-minibatches 4 --shooting-batches 8 --expert-eval-episodes 8 \
#            --demos.num-envs 8 --demos.num-steps 64 --bc-epochs 1" bash benchmarks/gpu/run_car_launch_ppo.sh   # a tiny CPU try
#
# The pipeline (`arli pretrain`, src/arli/pretrain/kinetix.py) runs under `timeout -s INT` in
# $WORK (default runs/pretrain_rtc, the preset's own; ignored by git): random shooting ->
# shooting.npz, PPO -> expert.ckpt.msgpack every 16 iterations (2.1M steps) and expert.msgpack
# + expert.msgpack.jsonl (one log row per iteration) at the end, then demonstrations, BC and the
# base table, each stage skipped when its output exists. A second call continues where the first
# stopped: on the same warm machine from $WORK as it is; on a fresh one from the copy this script
# leaves in $OUT/pretrain_rtc/ (put it back at runs/pretrain_rtc/ and carry that path).
# $OUT gets the stage outputs except demos.npz (too large to bring back), the log, and status.json.
set -uo pipefail
cd "$(dirname "$0")/../.."
T0=$(date +%s)
BUDGET_S=${BUDGET_S:-540}
OUT=${OUT:-/tmp/gpu_out}
WORK=${WORK:-runs/pretrain_rtc}
START=${START:-8}
LEVEL_DIR="$WORK/l_car_launch_k4_dense1_start$START"
mkdir -p "$OUT" "$LEVEL_DIR"
exec > >(tee -a "$OUT/run_car_launch_ppo.log") 2>&1
stamp() { echo "[$(($(date +%s) - T0)) s] $*"; }

stamp "setup"
source benchmarks/gpu/setup_site.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/arli-jax-cache}
[[ -n "${SHOOTING:-}" && ! -e "$LEVEL_DIR/shooting.npz" ]] && cp "$SHOOTING" "$LEVEL_DIR/shooting.npz"
# a checkpoint carried back from an earlier command's $OUT travels gzipped (2048 env states: ~55 MiB raw, <1 MiB gzipped)
if [[ -e "$LEVEL_DIR/expert.ckpt.msgpack.gz" && ! -e "$LEVEL_DIR/expert.ckpt.msgpack" ]]; then
  gunzip -c "$LEVEL_DIR/expert.ckpt.msgpack.gz" > "$LEVEL_DIR/expert.ckpt.msgpack.tmp" && mv "$LEVEL_DIR/expert.ckpt.msgpack.tmp" "$LEVEL_DIR/expert.ckpt.msgpack"
fi
rm -f "$LEVEL_DIR/expert.ckpt.msgpack.gz"
ls -la "$LEVEL_DIR"
[[ -e "$LEVEL_DIR/expert.ckpt.msgpack" ]] && "$PY" -c "
from arli import checkpoint; import sys; m = checkpoint.read_meta(sys.argv[1]); print('resuming PPO at iteration', m.get('iteration'), 'on', m.get('devices'), 'device(s)')" "$LEVEL_DIR/expert.ckpt.msgpack"

left=$(( BUDGET_S - ($(date +%s) - T0) - 25 ))
stamp "arli pretrain kinetix/l/car_launch --preset rtc ($left s)"
timeout -s INT "$left" "$PY" -m arli.cli pretrain kinetix/l/car_launch --preset rtc --expert-dense-scale 1.0 \
  --expert-start-solutions "$START" --delay-episodes "${DELAY_EPISODES:-128}" --work-dir "$WORK" ${EXTRA:-}
rc=$?
stamp "pretrain exit $rc$([[ $rc -eq 124 || $rc -eq 130 ]] && echo ' (time limit: rerun this command to continue)')"

mkdir -p "$OUT/pretrain_rtc/$(basename "$LEVEL_DIR")"
for f in "$LEVEL_DIR"/*; do
  case "$(basename "$f")" in
    demos.npz) ;;  # ~2.7 GB at this budget: stays on the machine's disk
    expert.ckpt.msgpack) gzip -c "$f" > "$OUT/pretrain_rtc/$(basename "$LEVEL_DIR")/expert.ckpt.msgpack.gz" ;;
    *) cp -p "$f" "$OUT/pretrain_rtc/$(basename "$LEVEL_DIR")/" ;;
  esac
done
"$PY" - "$LEVEL_DIR" "$rc" > "$OUT/status.json" <<'PYEOF'
import json, sys
from pathlib import Path
d, rc = Path(sys.argv[1]), int(sys.argv[2])
log = [json.loads(l) for l in (d / "expert.msgpack.jsonl").read_text().splitlines()] if (d / "expert.msgpack.jsonl").exists() else []
st = {"exit": rc, "stages": {f: (d / f).exists() for f in ("shooting.npz", "expert.ckpt.msgpack", "expert.msgpack", "demos.npz",
                                                           "policy.msgpack", "MODEL_CARD.md")}}
if log:
    last = log[-1]
    st["ppo"] = {k: last.get(k) for k in ("iteration", "env_steps", "train/solve_rate", "train/episode_return",
                                          "train/episode_length", "train/steps_per_s", "time/compile_s")}
if (d / "expert.msgpack").exists():
    import flax.serialization
    meta = json.loads(flax.serialization.msgpack_restore((d / "expert.msgpack").read_bytes())["meta"])
    st["expert"] = {k: v for k, v in meta.items() if k.startswith("eval/") or k in ("env_steps", "devices")}
print(json.dumps(st, indent=1))
PYEOF
cat "$OUT/status.json"
du -sh "$OUT/pretrain_rtc" 2>/dev/null
stamp "done"
