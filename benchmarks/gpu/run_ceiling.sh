#!/usr/bin/env bash
# The noise-steering ceiling (benchmarks/kinetix_ceiling.py) at its full budget on one bare, offline
# GPU machine: l/mjc_swimmer and l/mjc_walker, naive and RTC, repeated and full noise, K = 1, 16,
# 256 candidates, 256 episodes a cell, within BUDGET_S seconds (default 540); results under $OUT.
#
#   bash benchmarks/gpu/run_ceiling.sh          # device tool: carry ["benchmarks/gpu/wheels"]
#   OUT=/tmp/gpu_out BUDGET_S=300 EPISODES=4 BATCH=2 CANDIDATES="1 4" LEVELS=l/mjc_swimmer \
#     PY=.venv/bin/python bash benchmarks/gpu/run_ceiling.sh      # a tiny CPU try
#
# Cells run cheapest first (K = 1, then 16, then 256; naive before RTC), each batch written to
# $OUT/ceiling/summary.json as it ends, so a call stopped by BUDGET_S keeps every batch it finished
# and a second call (the same $OUT) resumes. Its cells are measured afresh in batches of BATCH
# episodes (a GPU runs K x BATCH branches at once), not extended from the CPU summary's smaller
# batches; commit the result as results/kinetix/ceiling_gpu/summary.json.
set -uo pipefail
cd "$(dirname "$0")/../.."
T0=$(date +%s)
BUDGET_S=${BUDGET_S:-540}
OUT=${OUT:-/tmp/gpu_out}
EPISODES=${EPISODES:-256}
BATCH=${BATCH:-64}
CANDIDATES=${CANDIDATES:-1 16 256}
LEVELS=${LEVELS:-l/mjc_swimmer l/mjc_walker}
mkdir -p "$OUT/ceiling"
exec > >(tee -a "$OUT/run_ceiling.log") 2>&1
left() { echo $((BUDGET_S - ($(date +%s) - T0))); }
stamp() { echo "[$(($(date +%s) - T0)) s] $*"; }

stamp "setup"
source benchmarks/gpu/setup_site.sh || exit 1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/arli-jax-cache}
for exe in naive rtc; do
  for k in $CANDIDATES; do
    for noise in repeated full; do
      [[ $(left) -gt 30 ]] || { stamp "out of time"; break 3; }
      stamp "$exe $noise K=$k ($(left) s left)"
      timeout -s INT $(( $(left) - 15 )) "$PY" benchmarks/kinetix_ceiling.py --levels $LEVELS --candidates "$k" \
        --execution "$exe" --noise "$noise" --episodes "$EPISODES" --batch "$BATCH" --horizon 2 --out "$OUT/ceiling" \
        2>&1 | grep -v "^WARNING"
    done
  done
done
"$PY" - "$OUT/ceiling/summary.json" <<'PYEOF' || true
import json, sys
s = json.load(open(sys.argv[1]))
for level, rec in s["levels"].items():
    for name, c in rec["cells"].items():
        print(f"{level} {name:22s} {c['success']:.3f} ± {c['stderr']:.3f} ({c['episodes']} episodes, {c['wall_s']:.0f} s)")
PYEOF
stamp "done; $OUT/ceiling/summary.json"
