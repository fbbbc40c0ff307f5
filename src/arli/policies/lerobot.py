"""A LeRobot SmolVLA checkpoint behind arli's base-policy protocol (docs/vla.md, docs/design.md section 8).

Written against LeRobot 0.4.4's policy API (tested there; nothing of it is copied): a checkpoint
directory as `lerobot-train` writes it (`config.json`, `model.safetensors`, the
`policy_preprocessor.json` / `policy_postprocessor.json` pipelines with their state files) is
loaded with `SmolVLAPolicy.from_pretrained` and `make_pre_post_processors(..., pretrained_path=)`,
so observations and actions go through the policy's own normalisation and task tokenisation.

The split the timing needs maps onto SmolVLA's own methods:

- `encode(obs)` runs the policy's preprocessor and `prepare_images` / `prepare_state`, then the
  prefix (`embed_prefix`, one VLM forward that fills the KV cache) once; the context is the cache
  and the prefix mask. The VLM's forward builds new key/value tensors for every denoising step
  from the cache without writing to it, so one context serves any number of `denoise` calls.
- `denoise(context, w, guidance)` integrates the action expert (`denoise_step`) from the explicit
  noise `w [50, 32]` (chunk × `max_action_dim`, the policy's own noise space, padded dimensions
  included) and hands the first `action_dim` dimensions of the result to the postprocessor
  (unnormalisation) -> `[50, action_dim]` robot actions.
- Time: LeRobot runs `t = 1` noise -> `t = 0` data and its velocity is `dx/dt`; arli runs `tau = 0`
  noise -> `tau = 1` data. `_velocity` is the one place that maps them (`t = 1 - tau`,
  `dx/dtau = -dx/dt`); the Euler loop and the RTC guidance are arli's (`policies/rtc.py`): one
  vector-Jacobian product through the expert (torch autograd), the target normalised by the
  policy's own normaliser and compared on the action's dimensions only, the weight
  `min(beta, (tau^2 + (1-tau)^2) / (tau (1-tau)))`, arli's prefix weights given per call.
  LeRobot's own `RTCProcessor.denoise_step` computes the velocity before it tracks gradients, so
  its Jacobian is the identity (no backward pass through the expert); `rtc_vjp=False` gives that
  cheaper variant, and tests/test_vla.py shows it equal to LeRobot's where their conventions meet.
- pi_rl's latent: the metadata's noise shape `(50, 32)`; arli's `repeated` noise kind is then a
  32-dim latent broadcast over the chunk (the paper's choice for pi0), `full` is all 1,600.

An observation is a map (`PolicyMetadata.obs_features`): the state vector under
`observation.state`, every camera as a uint8 frame `[h, w, 3]` under its feature name
(`observation.images.top`, ...), and the `task` string (the backend's default task when left out).

Only `type: smolvla` checkpoints are served; pi0 and pi0.5 share the noise argument and the
prefix / `denoise_step` split but put the state elsewhere (pi0 in the suffix, pi0.5 as tokens), and
they need a patched transformers that cannot be installed here, so they are refused with that
reason rather than run untested. Importing this module imports torch and lerobot: it runs in the
policy server's process (`arli serve --backend lerobot`), never in arli's JAX core.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from arli.config import ConfigError
from arli.policies.protocol import PolicyMetadata, check_noise, check_obs, example_obs
from arli.policies.rtc import Guidance

TASK_KEY = "task"


@dataclasses.dataclass
class Context:
    """What `encode` leaves for `denoise`: the prefix's KV cache and its padding mask (batch 1)."""

    past_key_values: dict
    prefix_pad_masks: torch.Tensor


def _guidance_weight(tau: float, beta: float) -> float:
    """RTC's `min(beta, (tau^2 + (1-tau)^2) / (tau (1-tau)))`, beta at the ends (arli time)."""
    denom = tau * (1.0 - tau)
    return beta if denom <= 0 else min(beta, (tau**2 + (1.0 - tau) ** 2) / denom)


def load(policy_path: str | Path, device: str = "cpu"):
    """`(policy, preprocessor, postprocessor)` of a LeRobot SmolVLA checkpoint directory; a relative
    `vlm_model_name` is resolved against the directory (a checkpoint carrying its backbone)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    path = Path(policy_path)
    if not (path / "config.json").is_file():
        raise ConfigError(f"{path} is not a LeRobot checkpoint directory (no config.json); pass the directory "
                          "lerobot-train wrote (…/checkpoints/<step>/pretrained_model)")
    cfg = PreTrainedConfig.from_pretrained(path)
    if cfg.type != "smolvla":
        raise ConfigError(f"{path} holds a {cfg.type!r} policy; the LeRobot backend serves SmolVLA checkpoints "
                          "(pi0 / pi0.5 need a patched transformers that is not installable here; see docs/vla.md)")
    if cfg.adapt_to_pi_aloha:
        raise ConfigError(f"{path} sets adapt_to_pi_aloha (pi's Aloha joint convention); retrain or serve it with LeRobot")
    vlm = Path(cfg.vlm_model_name)
    if not vlm.is_absolute() and (path / vlm).is_dir():
        cfg.vlm_model_name = str((path / vlm).resolve())
    cfg.device = device
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    policy = SmolVLAPolicy.from_pretrained(path, config=cfg).to(device).eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(path),
        preprocessor_overrides={"device_processor": {"device": device},
                                "tokenizer_processor": {"tokenizer_name": cfg.vlm_model_name}},
        postprocessor_overrides={"device_processor": {"device": "cpu"}})
    return policy, pre, post


class LeRobotBackend:
    """A SmolVLA checkpoint as an arli base policy (module docstring)."""

    def __init__(self, policy_path: str | Path, device: str | None = None, task: str = "",
                 step_time_s: float | None = None, rtc_vjp: bool = True):
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.rtc_vjp = rtc_vjp
        self.policy, self.pre, self.post = load(policy_path, self.device)
        cfg = self.policy.config
        self.config, self.task = cfg, task
        self.action_dim = int(cfg.output_features["action"].shape[0])
        state = cfg.robot_state_feature
        features = {}
        if state is not None:
            features["observation.state"] = {"shape": list(state.shape), "dtype": "float32"}
        for key, f in cfg.image_features.items():
            c, h, w = f.shape
            features[key] = {"shape": [h, w, c], "dtype": "uint8"}
        features[TASK_KEY] = {"shape": [], "dtype": "str"}
        self.metadata = PolicyMetadata(
            H=cfg.chunk_size, action_dim=self.action_dim, obs_shape=tuple(state.shape) if state is not None else (0,),
            obs_features=features, noise_shape=(cfg.chunk_size, cfg.max_action_dim), num_steps=cfg.num_steps,
            step_time_s=step_time_s, name=f"lerobot:{cfg.type}:{Path(policy_path).name}")
        from lerobot.processor import NormalizerProcessorStep

        self._normalizer = next((s for s in self.pre.steps if isinstance(s, NormalizerProcessorStep)), None)

    # ---- observations and actions through the policy's processors -------------------------------
    def _batch(self, obs: dict[str, Any]) -> dict[str, Any]:
        obs = check_obs(self.metadata, obs)
        batch: dict[str, Any] = {TASK_KEY: obs.get(TASK_KEY, self.task)}
        for key, f in self.metadata.obs_features.items():
            if f["dtype"] == "uint8":  # a camera frame [h, w, 3] -> LeRobot's float [3, h, w] in [0, 1]
                batch[key] = torch.from_numpy(np.array(obs[key], copy=True)).permute(2, 0, 1).float() / 255.0
            elif f["dtype"] != "str":
                batch[key] = torch.from_numpy(np.array(obs[key], np.float32))
        return self.pre(batch)

    def normalize_actions(self, actions: np.ndarray) -> torch.Tensor:
        """Robot actions `[..., action_dim]` -> the policy's normalised action space (its normaliser)."""
        from lerobot.processor import create_transition
        from lerobot.processor.core import TransitionKey

        a = torch.as_tensor(np.asarray(actions, np.float32), device=self.device)
        if self._normalizer is None:
            return a
        return self._normalizer(create_transition(action=a))[TransitionKey.ACTION]

    def unnormalize_actions(self, actions: torch.Tensor) -> np.ndarray:
        """The policy's normalised actions `[1, H, action_dim]` -> robot actions `[H, action_dim]` (its postprocessor)."""
        return np.asarray(self.post(actions).detach().cpu().numpy()[0], np.float32)

    # ---- the protocol ---------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, obs: dict[str, Any]) -> Context:
        """The prefix (images, task tokens, state -> KV cache) of one observation, run once."""
        from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks
        from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

        batch = self._batch(obs)
        model = self.policy.model
        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        embs, pad_masks, att_masks = model.embed_prefix(images, img_masks, batch[OBS_LANGUAGE_TOKENS],
                                                        batch[OBS_LANGUAGE_ATTENTION_MASK], state=state)
        _, past_key_values = model.vlm_with_expert.forward(
            attention_mask=make_att_2d_masks(pad_masks, att_masks), position_ids=torch.cumsum(pad_masks, dim=1) - 1,
            past_key_values=None, inputs_embeds=[embs, None], use_cache=self.config.use_cache, fill_kv_cache=True)
        return Context(past_key_values, pad_masks)

    def _velocity(self, ctx: Context, x: torch.Tensor, tau: float) -> torch.Tensor:
        """arli's flow velocity `dx/dtau` at arli time `tau` from LeRobot's expert: the one place the
        time conventions meet (`t = 1 - tau`, `dx/dtau = -dx/dt`)."""
        t = torch.full((x.shape[0],), 1.0 - tau, dtype=torch.float32, device=x.device)
        return -self.policy.model.denoise_step(prefix_pad_masks=ctx.prefix_pad_masks,
                                               past_key_values=ctx.past_key_values, x_t=x, timestep=t)

    def _guided_velocity(self, ctx: Context, x: torch.Tensor, tau: float, y: torch.Tensor, weights: torch.Tensor,
                         beta: float) -> torch.Tensor:
        """RTC: `v + lambda(tau) J_xhat^T (W * (Y - xhat))`, `xhat = x + (1 - tau) v`, by autograd
        (without `rtc_vjp`, J = I: LeRobot's RTCProcessor, no backward pass through the expert)."""
        x = x.detach().requires_grad_(self.rtc_vjp)
        with torch.set_grad_enabled(self.rtc_vjp):
            v = self._velocity(ctx, x, tau)
            xhat = x + (1.0 - tau) * v
            err = weights * (y - xhat)
            g = torch.autograd.grad(xhat, x, err.detach())[0] if self.rtc_vjp else err
        return v.detach() + _guidance_weight(tau, beta) * g

    @torch.no_grad()  # the guided velocity turns gradients on for its own vector-Jacobian product
    def denoise(self, context: Context, w: np.ndarray, guidance: Guidance | None = None) -> np.ndarray:
        """The chunk `[H, action_dim]` from the noise `w [H, max_action_dim]`, RTC-guided if given."""
        x = torch.from_numpy(np.array(check_noise(self.metadata, w), np.float32))[None].to(self.device)
        A, n = self.action_dim, self.config.num_steps
        if guidance is not None:
            y = torch.zeros_like(x)
            y[0, :, :A] = self.normalize_actions(np.asarray(guidance.target, np.float32))
            weights = torch.zeros_like(x)  # the action's dimensions only: the padded ones have no target
            weights[0, :, :A] = torch.as_tensor(np.asarray(guidance.weights, np.float32), device=self.device)[:, None]
        for k in range(n):
            tau = k / n
            v = (self._velocity(context, x, tau) if guidance is None
                 else self._guided_velocity(context, x, tau, y, weights, float(guidance.beta)))
            x = x + (1.0 / n) * v
        return self.unnormalize_actions(x[:, :, :A])

    def reset(self) -> None:
        """A new episode (the policy's own per-episode state)."""
        self.policy.reset()

    def warmup(self, beta: float | None = None) -> None:
        """One encode and denoise (guided too with `beta`), so later calls are timed warm."""
        m = self.metadata
        ctx = self.encode(example_obs(m))
        self.denoise(ctx, np.zeros(m.noise_shape, np.float32))
        if beta is not None:
            self.denoise(ctx, np.zeros(m.noise_shape, np.float32),
                         Guidance(np.zeros(m.chunk_shape, np.float32), np.zeros(m.H, np.float32), float(beta)))

