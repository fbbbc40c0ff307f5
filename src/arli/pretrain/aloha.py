"""The AlohaTransferCube base policy: an image flow policy trained by BC on scripted demonstrations.

    arli train-base --env aloha/transfer_cube --demos runs/aloha/demos_scripted --out runs/base/aloha.msgpack

The demonstrations are a LeRobotDataset folder (`benchmarks/aloha_demos.py`,
`arli.pretrain.aloha_dataset`). Every frame starts a chunk of the next H joint targets of its
episode; positions past the episode's end repeat its last target (the hold) and are left out of
the BC loss (`flow.bc_loss(mask=...)`). The observation is what `AlohaEnv.view` gives the policies:
the 64x64 `top` image in [0, 1], then the 14-dim joint state; the backbone is a CNN (`encode`) and
the action expert a flow MLP (`denoise`, 10 Euler steps as the paper's pi0 setting).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from arli import checkpoint
from arli.policies import flow


@dataclasses.dataclass(frozen=True)
class AlohaBCConfig:
    """BC of the Aloha image flow policy (chunk 50 and 10 denoising steps, as the paper's base)."""

    H: int = 50
    """Chunk length (the paper's H = 50)."""
    num_steps: int = 10
    """Euler steps of the sampler (the paper: 10)."""
    epochs: int = 60
    """BC epochs over every frame's chunk."""
    hidden: int = 256
    """Width of the backbone and expert MLPs."""
    depth: int = 3
    """Hidden layers of each MLP."""
    prediction: str = "action"
    """What the expert outputs (`FlowPolicyConfig.prediction`): the clean chunk. A velocity must
    carry the noise in all H x 14 = 700 directions of the chunk, which a 256-wide expert cannot
    pass through (measured: a quarter to a half of the noise then reaches the sampled chunk, and
    a 1024-wide expert, 24 MB, still leaves a quarter); a clean chunk has no such need."""
    context_dim: int = 128
    """Backbone output the expert conditions on."""
    cnn_filters: int = 16
    """Channels of the CNN's 3x3 convolutions (16: 0.30 s per batch of 256 on one CPU core against
    0.77 s with 32, at 3 strided layers; 1.80 s with 32 and the paper encoder's one)."""
    cnn_layers: int = 4
    """Convolutions of the CNN (stride 2, then 1)."""
    cnn_features: int = 64
    """The CNN's feature vector."""
    cnn_strided: int = 3
    """Leading convolutions with stride 2 (64x64 -> 31 -> 15 -> 7 -> 5): about a sixth of the
    compute of one strided layer, which makes tens of epochs affordable on a CPU core."""
    batch_size: int = 64
    """BC minibatch (64: 0.037 s per Adam step on one CPU core, against 0.20 s for 256; more steps
    for the same compute)."""
    lr: float = 1e-3
    """Adam learning rate (its peak)."""
    lr_decay: bool = True
    """Cosine decay of the learning rate to 1% over the run (`flow.train_bc`)."""
    normalize: bool = True
    """Run the flow on the joint targets standardised per dimension (the demonstrations' mean and
    std, `FlowPolicyConfig.action_loc/action_scale`): their stds span 0.01 to 0.41 rad."""
    seed: int = 0
    """Initialisation and shuffling."""


def chunk_dataset(frames: dict, H: int) -> dict:
    """Frames of `aloha_dataset.load_dataset` -> {obs [M, S*S*3 + 14] (AlohaEnv.view's layout),
    actions [M, H, 14], mask [M, H], episode [M]}: one chunk per frame, padded with the episode's
    last target past its end."""
    ep, frame = frames["episode_index"], frames["frame_index"]
    order = np.lexsort((frame, ep))
    ep, act = ep[order], frames["action"][order]
    images = frames["image"][order]
    starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1]
    ends = np.r_[starts[1:], ep.shape[0]]
    end_of = np.repeat(ends, ends - starts)  # per frame: one past its episode's last frame
    src = np.arange(ep.shape[0])[:, None] + np.arange(H)[None, :]
    mask = src < end_of[:, None]
    src = np.minimum(src, end_of[:, None] - 1)
    obs = np.concatenate([images.reshape(images.shape[0], -1).astype(np.float32) / 255.0,
                          frames["state"][order].astype(np.float32)], axis=1)
    return {"obs": obs, "actions": act[src].astype(np.float32), "mask": mask, "episode": ep}


def train_base(demos: str | Path, config: AlohaBCConfig = AlohaBCConfig(), progress: bool = True) -> tuple[flow.FlowPolicy, dict]:
    """BC on a demonstration folder -> (policy, metadata for its file and model card)."""
    from arli.pretrain import aloha_dataset

    t0 = time.time()
    frames = aloha_dataset.load_dataset(demos)
    data = chunk_dataset(frames, config.H)
    size = frames["image"].shape[1]
    affine = {}
    if config.normalize:
        valid = data["actions"][data["mask"]]  # [n, A]: the real targets, not the padding
        affine = dict(action_loc=tuple(valid.mean(0).tolist()), action_scale=tuple(np.maximum(valid.std(0), 1e-3).tolist()))
    pc = flow.FlowPolicyConfig(
        obs_dim=data["obs"].shape[1], action_dim=data["actions"].shape[2], H=config.H, hidden=config.hidden,
        depth=config.depth, context_dim=config.context_dim, num_steps=config.num_steps, image_shape=(size, size, 3),
        cnn_filters=config.cnn_filters, cnn_layers=config.cnn_layers, cnn_features=config.cnn_features, cnn_strided=config.cnn_strided, prediction=config.prediction, **affine,
    )
    policy, losses = flow.train_bc(pc, data["obs"], data["actions"], mask=data["mask"], seed=config.seed,
                                   epochs=config.epochs, batch_size=config.batch_size, lr=config.lr,
                                   lr_decay=config.lr_decay, progress=progress)
    meta = {"env": "aloha/transfer_cube", "demos": str(demos), "demo_episodes": int(np.unique(data["episode"]).size),
            "demo_samples": int(data["obs"].shape[0]), "bc_loss": [float(x) for x in losses],
            "bc": dataclasses.asdict(config), "wall_s": time.time() - t0,
            "command": checkpoint.command_line()}
    return policy, meta


def model_card(meta: dict, base: dict, demos_stats: dict | None = None) -> str:
    """A markdown model card: demonstrations (with `benchmarks/aloha_demos.py`'s stats if given),
    BC, and the success tables of a base-table record (`benchmarks/kinetix_base.py`'s entry for
    aloha/transfer_cube: one table per noise)."""
    from arli.pretrain.kinetix import success_rows

    demos = ""
    if demos_stats:
        vary = demos_stats.get("vary", 0)
        demos = (f"; each plan varied by `aloha_script.vary` at scale {vary:g}" if vary else "") + \
            f"; {demos_stats['successes']} of {demos_stats['attempts']} seeds succeeded: `{demos_stats['command']}`"

    bc = meta.get("bc", {})
    rtc = f"; RTC's {base['rtc']['schedule']} prefix weights, largest guidance weight {base['rtc']['beta']:g}" if base.get("rtc") else ""
    tables = "\n\n".join(f"Noise {name}:\n\n| d | async | async + RTC | sync |\n|---|---|---|---|\n{success_rows(t)}"
                         for name, t in base["by_noise"].items())
    return f"""# Base policy for aloha/transfer_cube

- Demonstrations: {meta.get('demo_episodes')} scripted episodes (ACT's waypoint script as joint targets{demos}),
  {meta.get('demo_samples')} chunks of H = {bc.get('H')} joint targets, the positions past an episode's end masked.
- Policy: image flow policy; `encode` = CNN ({bc.get('cnn_layers')} x {bc.get('cnn_filters')} filters, 64x64 `top` image)
  ({bc.get('cnn_strided', 1)} leading stride-2 layers) with the joint state, {bc.get('depth')} x {bc.get('hidden')} MLP; `denoise` = flow expert
  ({bc.get('depth')} x {bc.get('hidden')} MLP predicting the {'clean chunk' if bc.get('prediction') == 'action' else 'velocity'}), {bc.get('num_steps')} Euler steps.
- BC: {bc.get('epochs')} epochs, batch {bc.get('batch_size')}, lr {bc.get('lr')}{' (cosine-decayed to 1%)' if bc.get('lr_decay') else ''};
  final loss {float(np.round(meta.get('bc_loss', [np.nan])[-1], 4))}; {meta.get('wall_s', 0) / 60:.0f} min on one CPU core.
- Success over {base.get('episodes')} episodes per cell under the conditions finetuning starts from
  (preset `{base.get('preset')}`, e = {base.get('e')}, H = {base.get('H')}, first chunk `{base.get('first_chunk')}`{rtc}):

{tables}

Made by {f"`{meta['command']}`" if meta.get('command') else f"`arli train-base --env aloha/transfer_cube --demos {meta.get('demos')}` (the recipe's defaults)"}; the tables by `{base.get('command')}`.
"""


def write_card(policy_path: str | Path, base_summary: str | Path, demos_stats: str | Path | None = None) -> Path:
    """`<policy>.md` beside a policy file, from its metadata, its entry in a base-table summary and
    (optional) the stats JSON of its demonstrations."""
    import json

    from arli.checkpoint import atomic_write_bytes

    _, meta = flow.load_policy(policy_path)
    summary = json.loads(Path(base_summary).read_text())
    stats = json.loads(Path(demos_stats).read_text()) if demos_stats else None
    card = model_card(meta, {**summary, **summary["levels"]["aloha/transfer_cube"]}, stats)
    out = Path(policy_path).with_suffix(".md")
    atomic_write_bytes(out, card.encode())
    return out
