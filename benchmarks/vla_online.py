"""Online RL in wall-clock time with a LeRobot VLA as the base policy: `arli online aloha-real-cpu
--server` on the simulated AlohaTransferCube, ARLI + RTC against DSRL + RTC -> results/vla/online/.

    python benchmarks/vla_online.py --policy-path runs/vla/smolvla_cpu/policy [--methods arli_rtc dsrl_rtc] \
        [--seeds 0 1 2] [--min-episodes 125] [--server-cpu 1] [--out-dir results/vla/online] [--runs-dir runs/vla/online]

The checkpoint is served by `arli serve --backend lerobot` in its own process, pinned to
`--server-cpu`: the learner's core, where the learner runs at nice 10 so that the server preempts
it, while the robot loop keeps the other core. `benchmarks/runtime_online.py` runs each (method, seed) as `arli online aloha-real-cpu --server`:
the robot at 50 Hz, H 50 / e 25, d 20 / d_rl 10, the VLA fed the top camera, joint state and the task
string, pi_rl a pixel SAC on the 64x64 image and the joint state. Sessions repeat until each run has
`--min-episodes` ended episodes; rerunning the command continues an interrupted benchmark. The
summary (success per episode, successes per hour, the learner's progress, each run's measured
latencies) has `runtime_online.py`'s schema.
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
    p.add_argument("--server-cpu", type=int, default=1,
                   help="core to pin the server to (the learner's, where it runs niced; the robot loop keeps core 0)")
    p.add_argument("--out-dir", default="results/vla/online")
    p.add_argument("--runs-dir", default="runs/vla/online")
    args, rest = p.parse_known_args(argv)
    proc = vla_base.serve(args.policy_path, args.port, args.server_cpu)
    try:
        runtime_online.main(["--preset", "aloha_real_cpu", "--env", "aloha/transfer_cube", "--env-action-noise", "0",
                             "--backbone-latency-ms", "0", "--methods", *args.methods, "--seeds", *args.seeds,
                             "--min-episodes", args.min_episodes, "--duration-s", args.duration_s,
                             "--server", f"127.0.0.1:{args.port}", "--runs-dir", args.runs_dir, "--out-dir", args.out_dir,
                             *rest])
    finally:
        proc.terminate()
        proc.wait(timeout=30)


if __name__ == "__main__":
    sys.exit(main())
