"""How well an Aloha base policy learned its demonstrations, and how much of its sampler's noise
reaches the chunk it plays.

    python benchmarks/aloha_bc_probe.py --policies runs/aloha/bc_e40.msgpack ... [--out results/aloha/bc_probe.json]

For each policy file: the mean absolute error of its chunks against the demonstrated ones on 512
training frames (frame seed 0), in the flow's standardised units (per target's std), with the
sampler's noise w = 0, w ~ N(0, I) over the whole chunk, and w ~ N(0, 0.3^2) repeated along it
(the warm-up noise of `cpu_aloha`); then the success over `--episodes` episodes at each of
`--delays` with w ~ N(sigma^2) repeated for each `--sigmas` (async, RTC, sync; the base-table
code, `compare.base_success_by_delay`). Records are merged into `--out` by policy file name.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import hashlib
import sys
from pathlib import Path

from arli.envs import aloha as _aloha  # noqa: F401  (first: the headless GL backend before mujoco)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from arli import checkpoint, presets  # noqa: E402
from arli.checkpoint import machine  # noqa: E402
from arli.experiments.compare import base_success_by_delay  # noqa: E402
from arli.policies import flow  # noqa: E402
from arli.pretrain import aloha, aloha_dataset  # noqa: E402


def chunk_errors(policy: flow.FlowPolicy, data: dict, frames: int = 512) -> dict:
    idx = np.random.default_rng(0).choice(data["obs"].shape[0], frames, replace=False)
    obs, target, mask = jnp.asarray(data["obs"][idx]), data["actions"][idx], data["mask"][idx]
    H, A = target.shape[1:]
    scale = np.asarray(policy.config.action_scale if policy.config.action_scale is not None else np.ones(A))
    sample = jax.jit(lambda o, w: flow.sample(policy, o, w))
    k1, k2 = jax.random.split(jax.random.key(1))
    noises = {"w0": jnp.zeros((frames, H, A)), "full_1.0": jax.random.normal(k1, (frames, H, A)),
              "repeated_0.3": 0.3 * jax.random.normal(k2, (frames, 1, A)) * jnp.ones((1, H, 1))}
    return {name: float((np.abs(np.asarray(sample(obs, w)) - target) / scale)[mask].mean()) for name, w in noises.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policies", nargs="+", required=True)
    p.add_argument("--demos", default="runs/aloha/demos_scripted")
    p.add_argument("--sigmas", nargs="+", type=float, default=[0.001, 0.3])
    p.add_argument("--delays", nargs="+", type=int, default=[0, 20])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", default="results/aloha/bc_probe.json")
    args = p.parse_args()
    out = Path(args.out)
    record = json.loads(out.read_text()) if out.exists() else {"policies": {}}
    record.update(benchmark="aloha_bc_probe", machine=machine())
    data = aloha.chunk_dataset(aloha_dataset.load_dataset(args.demos), 50)
    base = dataclasses.replace(presets.get_preset("cpu_aloha"), method="dsrl")
    for path in args.policies:
        policy, meta = flow.load_policy(path)
        success = {}
        for sigma in args.sigmas:
            cfg = dataclasses.replace(base, base_policy=path, noise=dataclasses.replace(base.noise, warmup_sigma=sigma))
            success[f"{sigma:g}"] = base_success_by_delay(cfg, args.delays, args.episodes, act_mode="warmup")
        record["policies"][Path(path).name] = {
            "command": "python " + " ".join(sys.argv), "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
            "bc": meta.get("bc"), "bc_wall_s": meta.get("wall_s"), "final_bc_loss": (meta.get("bc_loss") or [None])[-1],
            "chunk_error_std_units": chunk_errors(policy, data), "success_repeated_noise_by_sigma": success,
            "episodes": args.episodes,
        }
        print(Path(path).name, record["policies"][Path(path).name]["chunk_error_std_units"], success, flush=True)
        checkpoint.write_json(out, record)


if __name__ == "__main__":
    main()
