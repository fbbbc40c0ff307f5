# Sourced by run_kinetix.sh and run_car_launch_ppo.sh (from the repository root): installs the
# carried wheels (benchmarks/gpu/wheels) into $SITE with pip --no-index --no-deps --target, puts
# it and arli's src/ on PYTHONPATH, and prints the versions and JAX's devices.
PY=${PY:-$(command -v python3 || command -v python)}
SITE=${SITE:-/tmp/arli_gpu_site}
"$PY" benchmarks/gpu/install_site.py --site "$SITE" ${INSTALL_ALL:+--all} || return 1 2>/dev/null || exit 1
export PYTHONPATH="$SITE:$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
"$PY" - <<'PYEOF' || { echo "setup: arli does not import"; return 1 2>/dev/null || exit 1; }
import importlib.metadata as md, sys
print("python", sys.version.split()[0])
for d in ("jax", "jaxlib", "flax", "optax", "chex", "orbax-checkpoint", "numpy", "kinetix-env", "matplotlib", "tyro"):
    try:
        print(f"  {d:18s} {md.version(d)}")
    except md.PackageNotFoundError:
        print(f"  {d:18s} MISSING")
import jax
print("jax.devices():", jax.devices())
import arli.cli, arli.envs.kinetix  # noqa: F401  (the import chain kinetix-env needs)
import kinetix.environment  # noqa: F401
print("arli imports from", arli.cli.__file__)
PYEOF
