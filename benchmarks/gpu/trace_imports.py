"""Which installed distributions arli's GPU jobs import, and who imports each (for fetch_wheels.py's EXCLUDE).

    JAX_PLATFORMS=cpu nice -n 10 taskset -c 0 .venv/bin/python benchmarks/gpu/trace_imports.py [DIST ...]

Imports what `arli finetune`/`arli compare`/benchmarks/kinetix_finetune.py and `arli pretrain` load
on a Kinetix level, builds the swimmer and car_launch envs (with the expert's delayed observation
and start states) and steps them, then prints the distributions whose top-level modules were
imported; for each DIST named, the chain of modules that first imported it.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import sys

first_importer: dict[str, str] = {}


class Tracer:
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if top not in first_importer:
            f = sys._getframe(1)
            while f is not None and (f.f_globals.get("__name__", "").startswith("importlib") or f.f_globals.get("__name__") == __name__):
                f = f.f_back
            first_importer[top] = f"{name} <- {f.f_globals.get('__name__') if f else '?'}"
        return None


sys.meta_path.insert(0, Tracer())

import jax  # noqa: E402

import arli.cli  # noqa: E402,F401
import arli.experiments.compare  # noqa: E402,F401
import arli.pretrain.kinetix as pk  # noqa: E402
import arli.train  # noqa: E402,F401
from arli.envs.kinetix import KinetixConfig, make_kinetix  # noqa: E402

for level in ("l/mjc_swimmer", "l/car_launch"):
    env = make_kinetix(KinetixConfig(level=level, action_noise=0.1))
    s, o = env.reset(jax.random.PRNGKey(0))
    s, o, r, d, info = env.step(s, jax.numpy.zeros(env.action_dim), jax.random.PRNGKey(1))
    pk._expert_env(pk.PretrainConfig(level=level), dense_reward=True, dense_scale=1.0)

pd = md.packages_distributions()
dists = sorted({d for t in first_importer for d in pd.get(t, []) if t in sys.modules})
print(json.dumps(dists))
for want in sys.argv[1:]:
    tops = [t for t, ds in pd.items() if want in ds]
    for t in tops:
        print(f"{want}: {first_importer.get(t, 'not imported') if t in sys.modules else 'not imported'}")
