"""Latency of the LeRobot SmolVLA backend on this machine -> results/vla/latency.json.

    python benchmarks/vla_latency.py [--sizes tiny cpu] [--calls 50] [--out results/vla/latency.json]

For each SmolVLM size of `arli.policies.smolvlm_local` (random weights: latency does not depend on
training) a SmolVLA checkpoint is built offline for AlohaTransferCube's shapes (state 14, action 14,
the `top` camera) and served in this process by `arli.policies.lerobot.LeRobotBackend`: `encode`
(preprocessor + prefix), `denoise` (10 expert steps from a given noise), the RTC-guided `denoise`
(arli's vector-Jacobian product, and LeRobot's identity Jacobian), after one warm-up call each,
`--calls` timed calls; milliseconds p50 / p90 / p99 / max. Pin it (`taskset -c 1`) and keep the
core otherwise idle.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from arli import checkpoint
from arli.policies import smolvlm_local
from arli.policies.lerobot import LeRobotBackend
from arli.policies.protocol import example_obs
from arli.policies.rtc import Guidance

S = A = 14


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "calls": len(ms)}


def _time(fn, calls: int) -> dict:
    fn()  # warm-up
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return _stats(out)


def measure(size: str, calls: int, root: Path) -> dict:
    ckpt = smolvlm_local.new_smolvla(root / size, S, A, size=size)
    params = None
    rec = {}
    for vjp in (True, False):
        be = LeRobotBackend(ckpt, device="cpu", task="transfer the cube", rtc_vjp=vjp)
        params = sum(p.numel() for p in be.policy.parameters())
        m = be.metadata
        obs = example_obs(m) | {"task": "transfer the cube"}
        ctx = be.encode(obs)
        w = np.random.default_rng(0).standard_normal(m.noise_shape).astype(np.float32)
        weights = (np.arange(m.H) < 10).astype(np.float32)
        g = Guidance(np.zeros(m.chunk_shape, np.float32), weights, 10.0)
        if vjp:
            rec["encode_ms"] = _time(lambda: be.encode(obs), calls)
            rec["denoise_ms"] = _time(lambda: be.denoise(ctx, w), calls)
            rec["denoise_rtc_vjp_ms"] = _time(lambda: be.denoise(ctx, w, g), calls)
        else:
            rec["denoise_rtc_identity_ms"] = _time(lambda: be.denoise(ctx, w, g), calls)
    return {"size": size, "architecture": vars(smolvlm_local.SIZES[size]), "parameters": int(params),
            "H": 50, "noise_shape": [50, 32], "num_steps": 10, **rec}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", nargs="+", default=["tiny", "cpu"], choices=sorted(smolvlm_local.SIZES))
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--out", default="results/vla/latency.json")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [measure(s, a.calls, Path(tmp)) for s in a.sizes]
    rec = {"command": checkpoint.command_line(), "machine": checkpoint.machine(), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "date": time.strftime("%Y-%m-%d"), "sizes": rows}
    checkpoint.write_json(a.out, rec)
    for r in rows:
        print(f"{r['size']}: {r['parameters']:,} parameters; encode p50 {r['encode_ms']['p50']:.1f} ms, denoise p50 "
              f"{r['denoise_ms']['p50']:.1f} ms, RTC (vjp) p50 {r['denoise_rtc_vjp_ms']['p50']:.1f} ms, RTC (identity) "
              f"p50 {r['denoise_rtc_identity_ms']['p50']:.1f} ms")


if __name__ == "__main__":
    main()
