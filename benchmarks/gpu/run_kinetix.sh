#!/usr/bin/env bash
# paper_kinetix on l/mjc_swimmer (dsrl, arli, dsrl_rtc, arli_rtc; seeds 0 1 2) on one bare, offline
# GPU machine, inside BUDGET_S seconds (default 480 = 8 min), summary and logs under $OUT.
#
#   bash benchmarks/gpu/run_kinetix.sh          # device tool: carry ["benchmarks/gpu/wheels"]
#   OUT=/tmp/gpu_out BUDGET_S=500 WARMUP=64 EVAL_EVERY=200 MAX_STEPS=1200 UTD=1 CRITICS=2 EVAL_EPISODES=4 \
#     SMOKE_STEPS=200 PY=/tmp/gpuimage/bin/python bash benchmarks/gpu/run_kinetix.sh   # a tiny CPU try
#
# 1. setup_site.sh: the carried wheels into $SITE (pip --no-index --no-deps --target), arli from src/
#    on PYTHONPATH; prints jax/jaxlib/flax/optax/kinetix-env versions and jax.devices().
# 2. smoke test (~30 s): `arli finetune --preset debug_toy` on the device.
# 3. phase 1: benchmarks/kinetix_finetune.py at PHASE1_STEPS env steps per seed (the warm-up's 4 x WARMUP
#    transitions' steps, 2000, plus two evaluation blocks of EVAL_EVERY): writes $OUT/kinetix/summary.json, and measures the
#    seconds per evaluation block of each batched program (dsrl+dsrl_rtc, arli+arli_rtc).
# 4. phase 2: the same call at the env steps that fit in the time left (plan_steps.py, from phase
#    1's metrics), which extends the runs from their checkpoints (compiled programs come from the
#    compilation cache) and rewrites the summary. It runs under `timeout -s INT`: on the signal the
#    finetuning saves its checkpoint (KeyboardInterrupt) and phase 1's summary stays.
# 5. always: $OUT/kinetix/progress.json (every run's last evaluation and curve, from metrics.jsonl,
#    as far as it got) and the runs' metrics/config/summary files under $OUT/kinetix/runs/.
# Runs live in $RUNS (default runs/gpu_kinetix, ignored by git, kept while the machine stays warm):
# a second call resumes and extends them.
set -uo pipefail
cd "$(dirname "$0")/../.."
T0=$(date +%s)
BUDGET_S=${BUDGET_S:-480}
OUT=${OUT:-/tmp/gpu_out}
RUNS=${RUNS:-runs/gpu_kinetix}
EVAL_EVERY=${EVAL_EVERY:-2000}
WARMUP=${WARMUP:-500}
PHASE1_STEPS=${PHASE1_STEPS:-$((4 * WARMUP + 2 * EVAL_EVERY))}
MAX_STEPS=${MAX_STEPS:-100000}
METHODS=${METHODS:-dsrl arli dsrl_rtc arli_rtc}
mkdir -p "$OUT/kinetix"
exec > >(tee -a "$OUT/run_kinetix.log") 2>&1
left() { echo $((BUDGET_S - ($(date +%s) - T0))); }
stamp() { echo "[$(($(date +%s) - T0)) s] $*"; }

stamp "setup"
source benchmarks/gpu/setup_site.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/arli-jax-cache}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true

stamp "smoke test: arli finetune --preset debug_toy"
rm -rf "$OUT/smoke"
timeout -s INT "${SMOKE_S:-150}" "$PY" -m arli.cli finetune --preset debug_toy --method arli ${SMOKE_STEPS:+--env-steps $SMOKE_STEPS} \
  --run-dir "$OUT/smoke/debug_toy" 2>&1 | grep -v "^\s*$" | tail -n 6
"$PY" -c "import json,sys; s=json.load(open(sys.argv[1])); print('smoke: final success', s['final_success'], 'env steps', s['env_steps'], 'wall', round(s['wall_s'] or 0, 1), 's')" \
  "$OUT/smoke/debug_toy/summary.json" || echo "smoke test FAILED (see above); going on"

extra=(--buffer-capacity "${BUFFER:-100000}" --warmup-transitions "$WARMUP")
[[ -n "${UTD:-}" ]] && extra+=(--utd "$UTD")
[[ -n "${CRITICS:-}" ]] && extra+=(--num-critics "$CRITICS")
[[ -n "${EVAL_EPISODES:-}" ]] && extra+=(--eval-episodes "$EVAL_EPISODES")
task_runs="$RUNS/paper_kinetix_noise0.1/l_mjc_swimmer"
finetune() {  # env_steps, seconds
  timeout -s INT "$2" "$PY" benchmarks/kinetix_finetune.py --preset paper_kinetix --tasks l/mjc_swimmer \
    --methods $METHODS --seeds 0 1 2 --env-action-noise 0.1 --env-steps "$1" --eval-every "$EVAL_EVERY" \
    --workers 1 --runs "$RUNS" --out "$OUT/kinetix" "${extra[@]}"
}
collect() {
  "$PY" benchmarks/gpu/plan_steps.py progress "$task_runs" > "$OUT/kinetix/progress.json" 2>/dev/null
  for d in "$task_runs"/*/; do
    [[ -d "$d" ]] || continue
    m=$(basename "$d"); mkdir -p "$OUT/kinetix/runs/$m"
    cp "$d"/{metrics.jsonl,config.json,summary.json} "$OUT/kinetix/runs/$m/" 2>/dev/null
  done
}

stamp "phase 1: paper_kinetix, $PHASE1_STEPS env steps per seed, evaluation every $EVAL_EVERY ($(left) s left)"
finetune "$PHASE1_STEPS" $(( $(left) - 20 ))
rc=$?; collect
stamp "phase 1 exit $rc"
if [[ $rc -eq 0 && $(left) -gt 60 ]]; then
  steps=$("$PY" benchmarks/gpu/plan_steps.py plan "$task_runs" --done-steps "$PHASE1_STEPS" --eval-every "$EVAL_EVERY" \
          --seconds-left $(( $(left) - 20 )) --max-steps "$MAX_STEPS")
  if [[ "$steps" -gt "$PHASE1_STEPS" ]]; then
    stamp "phase 2: extend to $steps env steps per seed ($(left) s left)"
    finetune "$steps" $(( $(left) - 20 ))
    rc=$?; collect
    stamp "phase 2 exit $rc$([[ $rc -ne 0 ]] && echo ' (stopped: summary.json is phase 1'"'"'s, progress.json how far each run got)')"
  else
    stamp "no time for another evaluation block (plan: $steps)"
  fi
fi
"$PY" - "$OUT/kinetix/summary.json" <<'PYEOF' || true
import json, sys
s = json.load(open(sys.argv[1]))
for task, rec in s["tasks"].items():
    print(f"{task}: {rec['env_steps']} env steps per seed; base {rec.get('base_success')}, base with RTC {rec.get('base_success_rtc')}")
    for m, r in rec["methods"].items():
        print(f"  {m:10s} final {r['final_success_mean']:.3f} ± {r['final_success_stderr']:.3f}  per seed {r['final_success_per_seed']}"
              f"  sampled {r.get('final_success_sampled_mean')}  {r.get('env_steps_per_s') or 0:.1f} env steps/s")
    for k, g in rec.get("claim", {}).items():
        print(f"  {k}: {g['mean']:+.3f} ± {g['stderr']:.3f}")
PYEOF
stamp "done; $OUT/kinetix/summary.json, progress.json, runs/"
