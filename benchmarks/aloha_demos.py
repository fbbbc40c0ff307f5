"""Collect scripted AlohaTransferCube demonstrations into a LeRobotDataset v3.0 folder.

    taskset -c 0 nice -n 5 python benchmarks/aloha_demos.py [--episodes 60] [--root runs/aloha/demos_scripted] \
        [--stats results/aloha/demos_stats.json]

For cube seeds 0, 1, ...: the pick-and-transfer plan is converted to joint targets by inverse
kinematics (`arli.pretrain.aloha_script`) and replayed in `AlohaEnv` until success (stage 4) or the
400-step time-out (each seed's plan varied by `--vary`, as human demonstrations differ); each frame's 64x64 `top` image is rendered on demand from the positions the
observation carries. Successful episodes are written (`arli.pretrain.aloha_dataset`) until
`--episodes` of them exist; failures are counted, not written. Each plan is also replayed to its end
(400 steps, ignoring the stage-4 termination) to check the cube ends up held by the left gripper
alone, off the table: the stricter "transferred" rate. The dataset goes under runs/ (git-ignored);
the stats JSON (success rate, lengths, timings, sizes) under results/.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from arli.envs import aloha  # first: chooses the headless GL backend before mujoco loads

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from arli.pretrain import aloha_dataset, aloha_script  # noqa: E402


def transferred(env: aloha.AlohaEnv, seed: int, actions: np.ndarray) -> bool:
    """The whole plan played out: at its end only the left finger touches the cube, off the table."""
    state, _ = env.reset_seed(seed)
    for a in actions:
        state, *_ = env.step(state, a)
    box, table, left, right = env._geoms
    d = env._data
    pairs = set(zip(d.contact.geom1[: d.ncon].tolist(), d.contact.geom2[: d.ncon].tolist()))
    return (box, left) in pairs and (box, right) not in pairs and (box, table) not in pairs


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=60, help="successful episodes to write")
    p.add_argument("--max-attempts", type=int, default=200, help="seeds to try at most")
    p.add_argument("--root", default="runs/aloha/demos_scripted", help="dataset folder (must be new or empty)")
    p.add_argument("--stats", default="results/aloha/demos_stats.json")
    p.add_argument("--vary", type=float, default=1.0,
                   help="how much each episode's plan differs (aloha_script.vary: meeting point, approach height, pace; "
                        "0: ACT's one plan), drawn from the cube seed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset folder")
    args = p.parse_args(argv)

    env = aloha.AlohaEnv()
    ik = aloha_script.JointIK(env.model)
    records, outcomes = [], []
    t_ik = t_replay = t_render = 0.0
    start = time.perf_counter()
    for seed in range(args.max_attempts):
        if len(records) >= args.episodes:
            break
        t0 = time.perf_counter()
        plan = aloha_script.vary(aloha_script.ScriptConfig(), np.random.default_rng([seed, 1]), args.vary)
        actions, ik_err = aloha_script.plan_to_joint_targets(ik, aloha.sample_box_pose(seed), plan)
        t1 = time.perf_counter()
        ep = aloha_script.replay(env, seed, actions)
        full = transferred(env, seed, actions)
        t2 = time.perf_counter()
        outcomes.append({"seed": seed, "success": ep.success, "length": ep.length, "max_stage": int(ep.reward.max()),
                         "transferred_at_plan_end": full, "ik_max_err": float(ik_err.max())})
        if ep.success:
            images = np.stack([env.render(aloha.AlohaObs(state=s, qpos=q)) for s, q in zip(ep.state, ep.qpos)])
            records.append(aloha_dataset.EpisodeRecord(images=images, state=ep.state, env_state=ep.qpos[:, 16:23].astype(np.float32),
                                                       action=ep.action, reward=ep.reward, success=True, seed=seed))
        t3 = time.perf_counter()
        t_ik, t_replay, t_render = t_ik + t1 - t0, t_replay + t2 - t1, t_render + t3 - t2
        print(f"seed {seed}: success {ep.success} length {ep.length} transferred {full}", flush=True)
    if len(records) < args.episodes:
        raise SystemExit(f"only {len(records)} successes in {len(outcomes)} seeds; raise --max-attempts")
    t4 = time.perf_counter()
    info = aloha_dataset.write_dataset(args.root, records, overwrite=args.overwrite)
    t_write = time.perf_counter() - t4
    size = sum(f.stat().st_size for f in Path(args.root).rglob("*") if f.is_file())
    lengths = [o["length"] for o in outcomes if o["success"]]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    from importlib.metadata import version

    stats = {
        "command": " ".join(["python", *sys.argv]),
        "commit": commit,
        "versions": {"mujoco": mujoco.__version__, "gym-aloha": version("gym-aloha")},
        "machine": {"cores": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0)), "load_average": os.getloadavg()},
        "dataset": {"root": args.root, "format": f"LeRobotDataset {info['codebase_version']} (parquet, PNG image column)",
                    "episodes": info["total_episodes"], "frames": info["total_frames"], "bytes": size},
        "vary": args.vary,
        "attempts": len(outcomes),
        "successes": sum(o["success"] for o in outcomes),
        "success_rate": sum(o["success"] for o in outcomes) / len(outcomes),
        "transferred_at_plan_end_rate": sum(o["transferred_at_plan_end"] for o in outcomes) / len(outcomes),
        "length": {"min": min(lengths), "max": max(lengths), "mean": float(np.mean(lengths))},
        "seconds": {"ik": round(t_ik, 1), "replay_and_full_plan_check": round(t_replay, 1), "render": round(t_render, 1),
                    "write": round(t_write, 1), "total": round(time.perf_counter() - start, 1)},
        "episodes": outcomes,
    }
    out = Path(args.stats)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(stats, indent=2) + "\n")
    print(json.dumps({k: v for k, v in stats.items() if k != "episodes"}, indent=2))


if __name__ == "__main__":
    main()
