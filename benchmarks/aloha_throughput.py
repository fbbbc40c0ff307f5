"""AlohaTransferCube env throughput: physics alone, rendering every step, and rendering on demand.

    taskset -c 0 nice -n 5 python benchmarks/aloha_throughput.py [--steps 1000] [--out results/aloha/env_throughput.json]

Drives `AlohaEnv` with the scripted demonstration's joint targets (so contacts and the grasp are in
the timing) and measures env steps/s for:

- `physics`: no image at all;
- `render_every_step`: a 64x64 `top` image each step, shadows off, no multisampling;
- `render_every_step_stock_look`: the same with gym-aloha's shadows and 4x multisampling;
- `render_on_demand_arli`: images only at the steps the paper's schedule (H 50, e 25, d 20, d_rl 10)
  hands to a consumer: the backbone's `s_{S_j}` and pi_rl's `s_{S_j + d - d_rl}` (2 per 25 steps);
- `render_only`: `AlohaEnv.render` of one observation, renders/s;
- `gym_aloha_stock`: gym-aloha's own `AlohaEnv` (three 480x640 cameras per step), a few steps.

Single process, one core; the numbers depend on what else the machine runs (stated in the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from arli.envs import aloha  # first: chooses the headless GL backend before mujoco loads

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from arli import schedule  # noqa: E402
from arli.config import Timing  # noqa: E402
from arli.pretrain import aloha_script  # noqa: E402


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def gl_renderer(env: aloha.AlohaEnv) -> str:
    env.render(env.reset_seed(0)[1])
    try:
        from OpenGL import GL

        return GL.glGetString(GL.GL_RENDERER).decode()
    except Exception as err:  # noqa: BLE001 - informational only
        return f"unknown ({err})"


def run(env: aloha.AlohaEnv, actions: np.ndarray, steps: int, render_at) -> float:
    """Env steps/s over `steps` steps (episodes restart at success/time-out), rendering where asked."""
    state, obs = env.reset_seed(0)
    t_ep = 0
    start = time.perf_counter()
    for _ in range(steps):
        if render_at(t_ep):
            env.render(obs)
        state, obs, _, done, _ = env.step(state, actions[t_ep])
        t_ep += 1
        if done or t_ep >= len(actions):
            state, obs = env.reset_seed(0)
            t_ep = 0
    return steps / (time.perf_counter() - start)


def arli_render_steps(timing: Timing, horizon: int) -> set[int]:
    """Steps of an episode whose observation a consumer receives under `timing`."""
    out, j = set(), 0
    while schedule.backbone_obs_step(timing, j) < horizon:
        out.add(schedule.backbone_obs_step(timing, j))
        out.add(schedule.rl_obs_step(timing, j))
        j += 1
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=1000, help="env steps per measurement")
    p.add_argument("--stock-steps", type=int, default=10, help="steps of gym-aloha's stock env (0 skips it)")
    p.add_argument("--out", default="results/aloha/env_throughput.json")
    args = p.parse_args(argv)

    env = aloha.AlohaEnv()
    ik = aloha_script.JointIK(env.model)
    actions, _ = aloha_script.plan_to_joint_targets(ik, aloha.sample_box_pose(0))
    timing = Timing(H=50, e=25, d=20, d_rl=10)
    on_demand = arli_render_steps(timing, env.max_steps)
    renderer = gl_renderer(env)
    results = {}
    results["physics"] = run(env, actions, args.steps, lambda t: False)
    results["render_every_step"] = run(env, actions, args.steps, lambda t: True)
    results["render_on_demand_arli"] = run(env, actions, args.steps, lambda t: t in on_demand)
    stock_look = aloha.AlohaEnv(aloha.AlohaConfig(shadows=True, multisample=4))
    results["render_every_step_stock_look"] = run(stock_look, actions, max(args.steps // 4, 50), lambda t: True)
    stock_look.close()
    obs = env.reset_seed(0)[1]
    n = max(args.steps // 4, 50)
    start = time.perf_counter()
    for _ in range(n):
        env.render(obs)
    results["render_only_renders_per_s"] = n / (time.perf_counter() - start)
    if args.stock_steps:
        import gym_aloha.env as ga

        stock = ga.AlohaEnv("transfer_cube", obs_type="pixels_agent_pos")
        stock.reset(seed=0)
        start = time.perf_counter()
        for t in range(args.stock_steps):
            stock.step(actions[t].astype(np.float64))
        results["gym_aloha_stock"] = args.stock_steps / (time.perf_counter() - start)

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = "unknown"
    from importlib.metadata import version

    record = {
        "machine": {
            "cpu": cpu_model(), "cores": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0)),
            "load_average": os.getloadavg(), "python": platform.python_version(), "gl": renderer,
            "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
        },
        "versions": {"mujoco": mujoco.__version__, "gym-aloha": version("gym-aloha"), "dm_control": version("dm_control")},
        "command": " ".join(["python", *sys.argv]),
        "commit": commit,
        "config": {"image_size": 64, "camera": "top", "shadows": False, "multisample": 0, "steps": args.steps,
                   "actions": "scripted transfer plan, seed 0, restarted at success (214 steps)",
                   "on_demand_timing": {"H": 50, "e": 25, "d": 20, "d_rl": 10},
                   "on_demand_renders_per_episode": len(on_demand)},
        "steps_per_s": {k: round(v, 1) for k, v in results.items() if k != "render_only_renders_per_s"},
        "renders_per_s": round(results["render_only_renders_per_s"], 1),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
