"""ARLI against naive DSRL on AlohaTransferCube with a LeRobot VLA as the base policy, through the
host engine's step clock -> results/vla/finetune/.

    python benchmarks/vla_finetune.py --policy-path runs/vla/smolvla_cpu/policy [--methods arli dsrl] \
        [--seeds 0 1 2] [--env-steps 40000] [--server-cpu 1] [--out results/vla/finetune] [--runs runs/vla/finetune]

The checkpoint is served by `arli serve --backend lerobot` in its own process (pinned to
`--server-cpu`), and `benchmarks/kinetix_finetune.py` runs the `cpu_aloha` preset on
aloha/transfer_cube with `base_server` pointing at it: the paper's d = 20, d_rl = 10, e = 25, H = 50,
pi_rl's latent the VLA's repeated noise (32 per step: `max_action_dim`), warm-up N(0, 0.3^2),
evaluation over `cpu_aloha`'s 50 episodes per seed every `--eval-every` env steps with pi_rl's mean
noise. The summary has the Kinetix finetuning schema; runs resume from `--runs`. Each run keeps
pi_rl's actor after every evaluation, for `arli analyze --run-dir <runs>/cpu_aloha/aloha_transfer_cube/arli`
(with the same server up).
"""

from __future__ import annotations

import argparse
import sys

import kinetix_finetune
import vla_base


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy-path", required=True, help="a LeRobot checkpoint directory (benchmarks/vla_train.py's <out>/policy)")
    p.add_argument("--methods", nargs="+", default=["arli", "dsrl"])
    p.add_argument("--seeds", nargs="+", default=["0", "1", "2"])
    p.add_argument("--env-steps", default="40000")
    p.add_argument("--eval-every", default="10000")
    p.add_argument("--port", type=int, default=8766)
    p.add_argument("--server-cpu", type=int, default=None, help="core to pin the server to")
    p.add_argument("--out", default="results/vla/finetune")
    p.add_argument("--runs", default="runs/vla/finetune")
    args = p.parse_args(argv)
    proc = vla_base.serve(args.policy_path, args.port, args.server_cpu)
    try:
        kinetix_finetune.main(["--preset", "cpu_aloha", "--tasks", "aloha/transfer_cube", "--methods", *args.methods,
                               "--workers", "1", "--seeds", *args.seeds, "--env-steps", args.env_steps,
                               "--eval-every", args.eval_every, "--runs", args.runs, "--out", args.out,
                               "--set", f"base_server=127.0.0.1:{args.port}", "keep_checkpoints=true"])
    finally:
        proc.terminate()
        proc.wait(timeout=30)


if __name__ == "__main__":
    sys.exit(main())
