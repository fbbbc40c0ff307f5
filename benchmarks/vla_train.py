"""Train a CPU-sized SmolVLA on arli's AlohaTransferCube demonstrations with LeRobot's own
`lerobot-train` -> a self-contained LeRobot checkpoint directory and results/vla/train.json.

    taskset -c 0,1 python benchmarks/vla_train.py [--demos runs/aloha/demos_varied] [--size cpu] \
        [--steps 3000] [--batch-size 16] [--out runs/vla/smolvla_cpu] [--record results/vla/train.json]

The demonstrations are `benchmarks/aloha_demos.py`'s LeRobotDataset v3.0 folder (top camera 64x64,
joint state 14, joint targets 14, the task string). The backbone is an offline SmolVLM of
`arli.policies.smolvlm_local.SIZES[--size]` (random init: no weights can be downloaded here), and
the whole VLA is trained from scratch (`freeze_vision_encoder` and `train_expert_only` off; chunk 50,
10 denoising steps, LeRobot's SmolVLA optimizer and scheduler preset). `lerobot-train` checkpoints
every `--save-every` steps; a second call with the same `--out` resumes from its last checkpoint
(`--resume=true`). At the end the last checkpoint's `pretrained_model` is copied to `<out>/policy`
with the backbone inside it (`vlm_model_name: vlm`), which is what
`arli serve --backend lerobot --policy-path <out>/policy` takes. The record holds the command, the
`lerobot-train` command, the loss every `--log-every` steps, parameters, wall time and machine; a
model card goes beside it (`results/vla/smolvla_card.md`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from arli import checkpoint

START = "# arli: lerobot-train starts at"
LOG = re.compile(r"step:(\S+) smpl:(\S+) ep:(\S+) epch:(\S+) loss:(\S+) grdn:(\S+) lr:(\S+) updt_s:(\S+) data_s:(\S+)")


def _count(s: str) -> float:
    """LeRobot's logged counts ("1K", "2.5M", "12") as numbers."""
    mult = {"K": 1e3, "M": 1e6, "B": 1e9}
    return float(s[:-1]) * mult[s[-1]] if s[-1] in mult else float(s)


def lerobot_train_cmd(args, vlm: Path, resume: bool) -> list[str]:
    """The `lerobot-train` call (a fresh run, or resuming the one in `<out>/train`)."""
    exe = str(Path(sys.executable).with_name("lerobot-train"))
    train = Path(args.out) / "train"
    if resume:
        return [exe, f"--config_path={train / 'checkpoints/last/pretrained_model/train_config.json'}", "--resume=true",
                f"--steps={args.steps}"]
    from arli.policies import smolvlm_local

    size = smolvlm_local.SIZES[args.size]
    return [exe, f"--dataset.repo_id={args.repo_id}", f"--dataset.root={Path(args.demos).resolve()}",
            "--policy.type=smolvla", f"--policy.vlm_model_name={vlm.resolve()}", "--policy.load_vlm_weights=false",
            f"--policy.num_vlm_layers={size.text_layers}",
            f"--policy.resize_imgs_with_padding=[{size.image_size},{size.image_size}]",
            "--policy.freeze_vision_encoder=false", "--policy.train_expert_only=false",
            "--policy.chunk_size=50", "--policy.n_action_steps=50", f"--policy.optimizer_lr={args.lr}",
            "--policy.device=cpu", "--policy.push_to_hub=false", f"--output_dir={train.resolve()}",
            f"--steps={args.steps}", f"--batch_size={args.batch_size}", f"--save_freq={args.save_every}",
            f"--log_freq={args.log_every}", f"--num_workers={args.num_workers}", f"--seed={args.seed}",
            "--wandb.enable=false"]


def export(out: Path) -> Path:
    """`<out>/train`'s last checkpoint as `<out>/policy`, its backbone inside (`vlm_model_name: vlm`)."""
    src, dst = out / "train/checkpoints/last/pretrained_model", out / "policy"
    tmp = out / "policy.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src.resolve(), tmp)
    shutil.copytree(out / "vlm", tmp / "vlm")
    card = json.loads((tmp / "config.json").read_text())
    card["vlm_model_name"] = "vlm"
    (tmp / "config.json").write_text(json.dumps(card, indent=2) + "\n")
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)
    return dst


def card(record: dict) -> str:
    """A markdown card of the trained checkpoint."""
    loss = record["loss"]
    first, last = (loss[0], loss[-1]) if loss else ({}, {})
    return (f"# SmolVLA ({record['size']}) on AlohaTransferCube\n\n"
            f"- Architecture: LeRobot SmolVLA, SmolVLM backbone `{record['size']}` of `arli.policies.smolvlm_local` "
            f"({record['architecture']}), {record['parameters']:,} parameters, random init, all trained.\n"
            f"- Data: `{record['demos']}` ({record['dataset'].get('episodes')} scripted episodes, "
            f"{record['dataset'].get('frames')} frames; top camera 64x64, joint state 14, task string).\n"
            f"- Training: `lerobot-train`, {record['steps']} steps of batch {record['batch_size']}, lr {record['lr']:g} "
            f"(LeRobot's SmolVLA AdamW and cosine schedule), torch on {record.get('torch_threads', 1)} threads, seed {record['seed']}; loss {first.get('loss', float('nan')):.3f} at step "
            f"{first.get('step', 0):g} -> {last.get('loss', float('nan')):.3f} at step {last.get('step', 0):g}; "
            f"{record['wall_s'] / 60:.0f} min on {record['machine']}.\n"
            f"- Command: `{record['command']}`\n- LeRobot: `{' '.join(Path(a).name if i == 0 else a for i, a in enumerate(record['lerobot_train']))}`\n"
            f"- Serve: `arli serve --backend lerobot --policy-path {record['policy']}`\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--demos", default="runs/aloha/demos_varied", help="LeRobotDataset folder (benchmarks/aloha_demos.py)")
    p.add_argument("--repo-id", default="arli/aloha_transfer_cube", help="the dataset's name (it is read from --demos)")
    p.add_argument("--size", default="cpu", help="SmolVLM size (arli.policies.smolvlm_local.SIZES)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--save-every", type=int, default=250)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--num-workers", type=int, default=1, help="data loader processes (LeRobot decodes frames there)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/vla/smolvla_cpu")
    p.add_argument("--record", default="results/vla/train.json")
    p.add_argument("--record-only", action="store_true", help="rewrite the record and the exported policy from --out, no training")
    args = p.parse_args(argv)

    from arli.policies import smolvlm_local

    out = Path(args.out)
    if args.size not in smolvlm_local.SIZES:
        p.error(f"--size must be one of {sorted(smolvlm_local.SIZES)}")
    if not (Path(args.demos) / "meta/info.json").exists():
        p.error(f"{args.demos} holds no LeRobot dataset; make one with benchmarks/aloha_demos.py --root {args.demos}")
    vlm = out / "vlm"
    if not (vlm / "config.json").exists():
        smolvlm_local.write(vlm, args.size)
    last = out / "train/checkpoints/last"
    resume = (last / "pretrained_model/train_config.json").exists()
    log_path = out / "train.log"
    prev = json.loads(Path(args.record).read_text()) if (resume or args.record_only) and Path(args.record).exists() else {}
    wall, cmd = 0.0, None
    if not args.record_only:
        cmd = lerobot_train_cmd(args, vlm, resume)
        wall = train(cmd, log_path, last)
    elif not resume:
        p.error(f"--record-only: {out} holds no lerobot-train run")
    policy = export(out)

    cfg = json.loads((policy / "config.json").read_text())
    import safetensors.numpy

    params = sum(v.size for v in safetensors.numpy.load_file(policy / "model.safetensors").values())
    info = json.loads((Path(args.demos) / "meta/info.json").read_text())
    here = "python benchmarks/" + checkpoint.command_line()
    record = {
        "command": prev.get("command", here), "commands": [*prev.get("commands", []), here],
        "lerobot_train": prev.get("lerobot_train", cmd), "machine": checkpoint.machine(),
        "affinity": sorted(os.sched_getaffinity(0)), "torch_threads": os.environ.get("OMP_NUM_THREADS", "1"),
        "size": args.size, "architecture": dataclasses.asdict(smolvlm_local.SIZES[args.size]),
        "parameters": int(params), "demos": args.demos,
        "dataset": {"episodes": info.get("total_episodes"), "frames": info.get("total_frames"), "fps": info.get("fps")},
        "steps": json.loads((last / "training_state/training_step.json").read_text())["step"],
        "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
        "chunk_size": cfg.get("chunk_size"), "num_steps": cfg.get("num_steps"), "max_action_dim": cfg.get("max_action_dim"),
        "loss": read_log(log_path, args.log_every), "wall_s": prev.get("wall_s", 0.0) + wall, "policy": str(policy),
        "versions": _versions(),
    }
    checkpoint.write_json(args.record, record)
    checkpoint.atomic_write_bytes(Path(args.record).with_name("smolvla_card.md"), card(record).encode())
    print(f"policy: {policy}\nrecord: {args.record}", flush=True)


def train(cmd: list[str], log_path: Path, last: Path) -> float:
    """Run `lerobot-train`, its output appended to `log_path` after a line saying at which step and
    logging interval it starts (LeRobot logs its step rounded to thousands); returns its wall time."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    env.setdefault("OMP_NUM_THREADS", "1")
    step_file, config = last / "training_state/training_step.json", last / "pretrained_model/train_config.json"
    start = json.loads(step_file.read_text())["step"] if step_file.exists() else 0
    every = json.loads(config.read_text())["log_freq"] if config.exists() else int(next(
        a.split("=", 1)[1] for a in cmd if a.startswith("--log_freq=")))
    log_path.parent.mkdir(parents=True, exist_ok=True)
    print(("resuming: " if start else "") + " ".join(cmd), flush=True)
    t0 = time.time()
    with open(log_path, "a") as log:
        log.write(f"{START} step={start} log_every={every}\n")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        for line in proc.stdout:
            log.write(line)
            log.flush()
            if LOG.search(line) or "Checkpoint policy" in line or "Error" in line:
                print(line.rstrip().split("ot_train.py")[-1], flush=True)
        if proc.wait() != 0:
            sys.exit(f"lerobot-train failed (exit {proc.returncode}); its log: {log_path}")
    return time.time() - t0


def read_log(log_path: Path, log_every: int) -> list[dict]:
    """The logged losses by exact step: each call's lines count on from the step it started at (a
    resumed call restarts at its checkpoint and replaces what was logged after it)."""
    rows: dict[int, dict] = {}
    step, every = 0, log_every
    for line in log_path.read_text().splitlines():
        if line.startswith(START):
            step, every = map(int, re.search(r"step=(\d+) log_every=(\d+)", line).groups())
            rows = {k: v for k, v in rows.items() if k <= step}
        elif m := LOG.search(line):
            step += every
            names = ("samples", "episodes", "epochs", "loss", "grad_norm", "lr", "update_s", "data_s")
            rows[step] = {"step": step, **dict(zip(names, map(_count, m.groups()[1:])))}
    return [rows[k] for k in sorted(rows)]


def _versions() -> dict:
    from importlib.metadata import version

    return {k: version(k) for k in ("lerobot", "torch", "transformers")}


if __name__ == "__main__":
    main()
