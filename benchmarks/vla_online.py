"""Online RL in wall-clock time with a LeRobot VLA as the base policy: `arli online aloha-real-cpu
--server` on the simulated AlohaTransferCube, ARLI + RTC against DSRL + RTC -> results/vla/online/.

    python benchmarks/vla_online.py --policy-path runs/vla/smolvla_cpu/policy [--methods arli_rtc dsrl_rtc] \
        [--seeds 0 1 2] [--min-episodes 125] [--rate-hz 25] [--server-cpu 0] [--out-dir results/vla/online] [--runs-dir runs/vla/online]

The checkpoint is served by `arli serve --backend lerobot` in its own process, pinned to
`--server-cpu`, and `benchmarks/runtime_online.py` runs each (method, seed) as `arli online aloha-real-cpu
--server`: H 50 / e 25, d 20 / d_rl 10 ticks, the VLA fed the top camera, joint state and the task
string, pi_rl a pixel SAC on the 64x64 image and the joint state. Two cores hold three busy
processes: the learner keeps core 1 to itself, the server shares core 0 with the robot loop, and the
robot runs at 25 Hz (d = 20 ticks is 800 ms, d_rl = 10 ticks 400 ms; on a shared core at 50 Hz the
VLA's RTC call took 450 ms p50 and 870 ms p95: `results/vla/online_smoke_shared_core.json`). At 50 Hz the robot loop
fills a core by itself, and a server on the learner's core still answered late (438 ms p50) and left
the learner 216 gradient steps in 20 minutes (`results/vla/online_server_on_learner_core/`).

Sessions repeat until each run has `--min-episodes` ended episodes; rerunning the command continues
an interrupted benchmark. The summary (success per episode, successes per hour, the learner's
progress, each run's measured latencies) has `runtime_online.py`'s schema.
"""

from __future__ import annotations

import argparse
import sys

import runtime_online
import vla_base


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy-path", required=True, help="a LeRobot checkpoint directory (benchmarks/vla_train.py's <out>/policy)")
    p.add_argument("--methods", nargs="+", default=["arli_rtc", "dsrl_rtc"])
    p.add_argument("--seeds", nargs="+", default=["0", "1", "2"])
    p.add_argument("--min-episodes", default="125")
    p.add_argument("--duration-s", default="1200", help="length of each run's first session (robot time)")
    p.add_argument("--port", type=int, default=8768)
    p.add_argument("--server-cpu", type=int, default=0, help="core to pin the server to (the robot loop's; the learner keeps core 1)")
    p.add_argument("--rate-hz", default="25", help="the robot's control rate")
    p.add_argument("--out-dir", default="results/vla/online")
    p.add_argument("--runs-dir", default="runs/vla/online")
    args, rest = p.parse_known_args(argv)
    proc = vla_base.serve(args.policy_path, args.port, args.server_cpu)
    try:
        runtime_online.main(["--preset", "aloha_real_cpu", "--env", "aloha/transfer_cube", "--env-action-noise", "0",
                             "--backbone-latency-ms", "0", "--rate-hz", args.rate_hz, "--methods", *args.methods, "--seeds", *args.seeds,
                             "--min-episodes", args.min_episodes, "--duration-s", args.duration_s,
                             "--server", f"127.0.0.1:{args.port}", "--runs-dir", args.runs_dir, "--out-dir", args.out_dir,
                             *rest])
    finally:
        proc.terminate()
        proc.wait(timeout=30)


if __name__ == "__main__":
    sys.exit(main())
