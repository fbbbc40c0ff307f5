"""Probe: how many BC epochs (and how wide a network) does a Kinetix base policy need?

    python benchmarks/kinetix_bc_probe.py --level l/mjc_swimmer --work runs/pretrain2/l_mjc_swimmer_k4 \
        --epochs 5 10 20 --episodes 128

Trains one BC flow policy on the demonstrations of an `arli pretrain` work directory (masked loss:
positions past an episode's end are no target) for max(--epochs) epochs, snapshots it after each
epoch listed, and measures each snapshot under naive asynchronous, RTC and synchronous execution at
d = 0..4 (e = 4, H = 8) in the conditions a `cpu_kinetix` run starts from (env action noise 0.1,
warm-up noise), as the model cards do -> results/kinetix/probes/<work>_bc.json (one entry per
epoch count and width; earlier entries of the file are kept). Snapshots are kept beside the
directory's policy as policy_w<hidden>_e<epochs>.msgpack.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from arli import checkpoint, presets, train
from arli.checkpoint import machine
from arli.experiments.compare import base_success_by_delay
from arli.policies import flow
from arli.pretrain import demos


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/mjc_swimmer")
    p.add_argument("--work", required=True, help="pretrain work directory (with demos.npz and policy.msgpack)")
    p.add_argument("--epochs", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--hidden", type=int, default=None, help="MLP width (default: the directory's policy's)")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    work = Path(args.work)
    data, _ = demos.load_demos(work / "demos.npz")
    base, meta = flow.load_policy(work / "policy.msgpack")
    fc = base.config if args.hidden is None else dataclasses.replace(base.config, hidden=args.hidden)
    out_path = Path("results/kinetix/probes") / f"{work.name}_bc.json"
    out = json.loads(out_path.read_text()) if out_path.exists() else {
        "benchmark": "kinetix_bc_probe", "machine": machine(), "level": args.level, "work": str(work),
        "demo_chunks": int(data["obs"].shape[0]), "runs": {}}
    cfg0 = dataclasses.replace(presets.get_preset("cpu_kinetix"), env=f"kinetix/{args.level}", method="dsrl")
    out["conditions"] = {"preset": "cpu_kinetix", "env_action_noise": cfg0.env_action_noise,
                         "noise": train.start_noise_description(cfg0), "first_chunk": cfg0.timing.first_chunk,
                         "episodes": args.episodes, "e": cfg0.timing.e, "H": cfg0.timing.H}
    t0 = time.time()
    snapshots: dict[int, Path] = {}

    def keep(epoch, policy):
        if epoch in args.epochs:
            path = work / f"policy_w{fc.hidden}_e{epoch}.msgpack"
            flow.save_policy(path, policy, {**meta, "bc_epochs": epoch, "bc_loss_mask": True})
            snapshots[epoch] = path

    _, losses = flow.train_bc(fc, data["obs"], data["actions"], mask=data["mask"], seed=args.seed,
                              epochs=max(args.epochs), on_epoch=keep)
    bc_s = time.time() - t0
    for epoch, path in sorted(snapshots.items()):
        t1 = time.time()
        cfg = dataclasses.replace(cfg0, base_policy=str(path))
        success = base_success_by_delay(cfg, args.delays, args.episodes, seed=args.seed)
        out["runs"][f"w{fc.hidden}_e{epoch}"] = {
            "command": "python " + " ".join(sys.argv), "hidden": fc.hidden, "bc_epochs": epoch,
            "bc_loss": [float(x) for x in losses[:epoch]], "bc_wall_s": bc_s, "eval_wall_s": time.time() - t1,
            "policy": str(path), "success_by_delay": success}
        print(f"w{fc.hidden} e{epoch}", json.dumps(success), flush=True)
        checkpoint.write_json(out_path, out)


if __name__ == "__main__":
    main()
