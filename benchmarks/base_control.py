"""The base policy under the final evaluation's conditions -> results/<benchmark>/base_control.json.

    python benchmarks/base_control.py --preset cpu_aloha --tasks aloha/transfer_cube \
        [--methods dsrl arli dsrl_rtc arli_rtc] [--episodes 50] [--out results/aloha/base_control.json]

A finetuning run's base success is measured with the noise its warm-up draws (sampled, e.g.
N(0, 0.3^2) on Aloha), its final success with pi_rl's deterministic mean. A base that runs better
at low noise gains from the mean alone, so each method's gain is read against three controls,
per seed on the same evaluation keys as the run's first row (`arli.train`'s evaluation keys at
iteration 0) and the preset's episode count, RTC as the method has it:
- `start`: the warm-up noise (the run's own `base_success`; it reproduces the committed figure);
- `untrained_mean`: an untrained pi_rl's mean (the seed's initial actor, deterministic);
- `zero`: w = 0, the noise-free chunk.
The gains of the finetuning summary named by `--summary` are restated against each control (its
tasks named as the benchmark names them: `l/mjc_swimmer` for `kinetix/l/mjc_swimmer`). A task whose
controls `--out` already holds for these methods, preset, seeds and episodes is not measured again,
so a second call restates the gains of another summary, and an interrupted call resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from arli import checkpoint, loop, presets, train


def controls(cfg: presets.FinetuneConfig, methods: list[str], episodes: int) -> dict:
    """Per method: per-seed success under each control, and their means and stderrs. `start` and
    `zero` use no pi_rl, so they are measured once per RTC setting and shared by its methods."""
    out, shared = {}, {}  # shared: (control, with RTC) -> per-seed success
    n = len(cfg.seeds)
    for group in train.batch_groups(cfg, methods):
        cfgs = [dataclasses.replace(cfg, method=m) for m in group]
        env, spec, policy, seeds, rtc_scale = train.setup_batch(cfgs)
        ts = jax.vmap(lambda s: loop.init_state(cfgs[0], env, spec, s))(seeds)
        keys = train._eval_keys(seeds, 0)
        rtc = [bool(r) for r in np.asarray(rtc_scale)[::n]]
        zero_spec = dataclasses.replace(spec, noise=dataclasses.replace(spec.noise, base_sigma=0.0))
        rows = {}
        for name, sp, mode in (("start", spec, loop.start_mode(spec)), ("untrained_mean", spec, "mean"),
                               ("zero", zero_spec, "base")):
            if name != "untrained_mean" and all((name, r) in shared for r in rtc):
                rows[name] = np.concatenate([shared[name, r] for r in rtc])
                continue
            t0 = time.time()
            _, _, ev = loop.block_programs(env, sp, policy, cfg.num_envs, 1, episodes, seeds, rtc_scale)
            rows[name] = np.asarray(ev(policy, ts.agent, keys, rtc_scale, mode))
            print(f"{'+'.join(group)} {name}: {rows[name].tolist()} ({time.time() - t0:.0f} s)", flush=True)
        for i, (m, r) in enumerate(zip(group, rtc)):
            per_run = {name: v[i * n:(i + 1) * n] for name, v in rows.items()}
            shared |= {(name, r): v for name, v in per_run.items() if name != "untrained_mean"}
            out[m] = {name: _stat(v) for name, v in per_run.items()}
    return out


def _stat(v: np.ndarray) -> dict:
    v = np.asarray(v, np.float64)
    return {"per_seed": v.tolist(), "mean": float(v.mean()), "stderr": float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0}


def summary_task(summary: dict | None, task: str) -> str | None:
    """The key of `task` in a finetuning summary (`kinetix/<level>` is filed as `<level>`), or None."""
    tasks = (summary or {}).get("tasks", {})
    return next((t for t in (task, task.removeprefix("kinetix/")) if t in tasks), None)


def restate(summary: dict, task: str, control: dict) -> dict:
    """Each method's final success and its gain over every control (per-seed paired mean)."""
    methods = summary["tasks"][task]["methods"]
    gains = {}
    for m, c in control.items():
        if m not in methods:
            continue
        final = np.asarray(methods[m]["final_success_per_seed"], np.float64)
        gains[m] = {"final": float(final.mean()),
                    **{f"gain_vs_{name}": float((final - np.asarray(s["per_seed"])).mean()) for name, s in c.items()}}
    return gains


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n", 1)[1])
    p.add_argument("--preset", default="cpu_aloha")
    p.add_argument("--tasks", nargs="+", default=["aloha/transfer_cube"])
    p.add_argument("--methods", nargs="+", default=["dsrl", "dsrl_rtc", "arli", "arli_rtc", "arli_state", "arli_actions"])
    p.add_argument("--episodes", type=int, default=None, help="per seed (default: the preset's eval_episodes)")
    p.add_argument("--summary", default="results/aloha/summary.json", help="the finetuning summary whose gains are restated")
    p.add_argument("--out", default="results/aloha/base_control.json")
    args = p.parse_args()
    base_cfg = presets.get_preset(args.preset)
    episodes = args.episodes or base_cfg.eval_episodes
    summary = json.loads(Path(args.summary).read_text()) if Path(args.summary).exists() else None
    out = {"benchmark": "base_control", "command": "python " + " ".join(sys.argv), "machine": checkpoint.machine(),
           "preset": args.preset, "seeds": list(base_cfg.seeds), "episodes_per_seed": episodes,
           "timing": dataclasses.asdict(base_cfg.timing), "tasks": {}}
    previous = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {}
    same = all(previous.get(k) == out[k] for k in ("preset", "seeds", "episodes_per_seed", "timing"))
    for task in args.tasks:
        kept = previous.get("tasks", {}).get(task, {}).get("controls", {}) if same else {}
        t1 = time.time()
        if all(m in kept for m in args.methods):
            c, wall = {m: kept[m] for m in args.methods}, previous["tasks"][task].get("wall_s")
            print(f"{task}: controls from {args.out}", flush=True)
        else:
            c = controls(dataclasses.replace(base_cfg, env=task), args.methods, episodes)
            wall = time.time() - t1
        key = summary_task(summary, task)
        out["tasks"][task] = {"controls": c, "wall_s": wall, **({"gains": restate(summary, key, c),
                                                                  "summary": args.summary} if key else {})}
        out["wall_s"] = sum(r["wall_s"] or 0.0 for r in out["tasks"].values())
        checkpoint.write_json(Path(args.out), out)
    print(json.dumps({t: r.get("gains") for t, r in out["tasks"].items()}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
