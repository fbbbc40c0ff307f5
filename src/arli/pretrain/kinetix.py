"""Base policies for Kinetix levels: PPO expert -> demonstrations -> BC flow policy -> model card.

`arli pretrain kinetix/<level>` runs the stages in order and skips any stage whose output already
exists in the work directory, so an interrupted pipeline continues where it stopped. Differences
from the RTC pipeline (docs/design.md section 4): a PPO expert (no RPO) for a few million steps instead
of 65M that acts on a 4-step-old observation plus the 4 actions in flight (`expert_obs_delay`; a
plain expert on `l/mjc_swimmer` solves 1.0 undelayed but 0.26 with one step of observation delay,
and its BC chunks fail at d >= 2), on l/mjc_walker a dense distance reward at scale 1.0 instead of the
level's 0.1 (`expert_dense_scale`; at 0.1 PPO learns to stand still, away from the hazard), on
l/car_launch also PPO episodes reset half the time along open-loop solutions found by random
shooting (`expert_start_solutions`; from the start alone PPO stops at the gap's edge), 262k
demonstration transitions instead of ~1M, and BC stopped
early (5 epochs by default; ARLI used RTC's checkpoint after 5 of 32 epochs) so that the base
policy leaves room for RL.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from arli import checkpoint, procs
from arli.config import ConfigError
from arli.envs.delayed import DelayedObs
from arli.envs.kinetix import KinetixConfig, make_kinetix
from arli.envs.start_states import StartStates
from arli.policies import flow
from arli.pretrain import demos as demos_mod
from arli.pretrain import ppo, search


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """The whole base-policy pipeline for one Kinetix level (CPU budget by default)."""

    level: str = "l/mjc_swimmer"
    """Packaged level name or level JSON path."""
    devices: int | None = None
    """XLA host devices PPO's batch is split over (None: one per CPU core this process may use, or
    the count JAX already runs with). A PPO run differs across device counts, so the count is
    recorded in the expert and its model card, and an interrupted expert continues only on its own."""
    work_dir: str = "runs/pretrain"
    """Stage outputs go to <work_dir>/<level>/ (expert, demos, policy, model card)."""
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    """Expert PPO (dense reward on); ~40 min for 6.3M steps on 2 CPU cores."""
    demos: demos_mod.DemoConfig = demos_mod.DemoConfig()
    """Demonstration rollout and chunking (H = 8)."""
    env_action_noise: float = 0.1
    """Gaussian action noise in the env while collecting demonstrations (RTC pipeline: 0.1)."""
    expert_obs_delay: int = 4
    """k > 0: the expert acts on (s_{t-k}, a_{t-k:t}) (`arli.envs.delayed`) in training and while
    demonstrating, so that its demonstrations' chunks stay valid under an inference delay up to k;
    the demonstrations record the undelayed s_t, and stage outputs go to <level>_k<k>/. 0: the RTC
    pipeline's plain expert, whose chunks collapse under delay on reactive levels."""
    expert_dense_scale: float | None = None
    """Scale of the expert's dense distance reward (None: the level's 0.1). Where PPO learns to stand
    still to avoid the hazard (l/mjc_walker) a larger scale (1.0) makes progress pay."""
    expert_start_solutions: int = 0
    """n > 0: before PPO, find n open-loop action sequences that solve the level by random shooting
    (`arli.pretrain.search`) and reset PPO's episodes, with probability `expert_start_prob`, to the
    states along them (`arli.envs.start_states`). For levels where PPO from the start settles on a
    safe local optimum (l/car_launch stands still at the gap's edge). 0: plain resets."""
    expert_start_prob: float = 0.5
    """Probability that a PPO episode starts from a state on a shooting solution."""
    shooting_batches: int = 64
    """At most this many batches of 1024 sequences are shot for `expert_start_solutions`."""
    expert_init: str | None = None
    """Start PPO from this expert (an expert.msgpack of the same architecture) instead of from scratch,
    with a fresh optimizer: to train a finished expert longer, or on with other coefficients
    (e.g. `--ppo.ent-coef 0`). Use another --work-dir than the expert's own."""
    expert_eval_episodes: int = 256
    """Episodes of the expert's evaluation from the level's start, recorded with the expert."""
    bc_epochs: int = 5
    """BC epochs (deliberately early, as ARLI's base policy)."""
    bc_hidden: int = 256
    """Width of the flow policy's MLPs."""
    bc_depth: int = 3
    """Hidden layers of the flow policy's MLPs."""
    bc_lr: float = 3e-4
    """BC Adam learning rate."""
    bc_batch_size: int = 256
    """BC minibatch size."""
    num_steps: int = 5
    """Euler denoising steps of the base policy."""
    seed: int = 0
    """Seed of every stage."""


PRESETS: dict[str, PretrainConfig] = {
    # One level end to end in about an hour on 2 CPU cores (PPO ~4-6M steps, 262k demo transitions).
    "cpu": PretrainConfig(),
    # The RTC pipeline's budgets, for a GPU: 65.5M PPO steps (2048 envs x 64 steps x 500 iterations),
    # ~1M demonstration transitions (256 envs x 4096 steps), BC minibatches of 512. Still one PPO seed
    # (RTC: the best of 8, RPO) and the delay-aware expert (--expert-obs-delay 0 gives RTC's plain
    # one); 5 BC epochs, the checkpoint of RTC's 32 that ARLI finetuned (--bc-epochs 32 for RTC's own).
    "rtc": PretrainConfig(
        work_dir="runs/pretrain_rtc",
        ppo=ppo.PPOConfig(total_timesteps=65_536_000, num_envs=2048),
        demos=demos_mod.DemoConfig(num_envs=256, num_steps=4096),
        bc_batch_size=512,
    ),
}


def get_preset(name: str) -> PretrainConfig:
    """A pipeline preset by name, with the list of names on error."""
    if name not in PRESETS:
        raise ConfigError(f"unknown pretrain preset {name!r}; available: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


# The config fields each stage's output depends on (a stage's inputs include the earlier stages').
_STAGES = (
    ("expert.msgpack", ("level", "ppo", "expert_obs_delay", "expert_dense_scale", "expert_start_solutions",
                        "expert_start_prob", "shooting_batches", "expert_init", "expert_eval_episodes", "seed")),
    ("demos.npz", ("demos", "env_action_noise")),
    ("policy.msgpack", ("bc_epochs", "bc_hidden", "bc_depth", "bc_lr", "bc_batch_size", "num_steps")),
)


def _check_work_dir(out: Path, cfg: PretrainConfig) -> None:
    """Refuse to continue a work directory whose finished stages were made with other settings
    (they would be skipped silently); fields the saved record lacks are not compared."""
    record = out / "pretrain_config.json"
    if not record.exists():
        return
    saved = json.loads(record.read_text())["config"]
    now = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    fields: list[str] = []
    for name, deps in _STAGES:
        fields += deps
        if (out / name).exists():
            diff = [k for k in fields if k in saved and saved[k] != now[k]]
            if diff:
                raise ConfigError(
                    f"{out / name} was made with other settings ({', '.join(diff)} differ from "
                    f"{record}); use another --work-dir, or delete {name} and the stages after it to redo them")


def _level_dir(cfg: PretrainConfig) -> Path:
    name = cfg.level.replace("/", "_").replace(".json", "")
    name += f"_k{cfg.expert_obs_delay}" if cfg.expert_obs_delay else ""
    name += f"_dense{cfg.expert_dense_scale:g}" if cfg.expert_dense_scale is not None else ""
    name += f"_start{cfg.expert_start_solutions}" if cfg.expert_start_solutions else ""
    return Path(cfg.work_dir) / name


def _expert_env(cfg: PretrainConfig, **kinetix):
    """The level as the expert sees it (observation-delayed when `expert_obs_delay` > 0)."""
    env = make_kinetix(KinetixConfig(level=cfg.level, **kinetix))
    return DelayedObs(env, cfg.expert_obs_delay) if cfg.expert_obs_delay else env


def _with_start_states(cfg: PretrainConfig, env, path: Path) -> StartStates:
    """`env` with PPO resets along shooting solutions (found now, or read from `path`)."""
    if path.exists():
        with np.load(path, allow_pickle=False) as f:
            actions, lengths = f["actions"], f["lengths"]
    else:
        print(f"[0/3] random shooting for {cfg.expert_start_solutions} open-loop solutions of {cfg.level}")
        actions, lengths, stats = search.shoot(make_kinetix(KinetixConfig(level=cfg.level)), cfg.seed,
                                               cfg.expert_start_solutions, max_batches=cfg.shooting_batches)
        if len(lengths) == 0:
            raise StageFailed(f"random shooting found no solution of {cfg.level} in {stats['tried']} sequences; "
                              "raise --shooting-batches or set --expert-start-solutions 0")
        buf = io.BytesIO()
        np.savez(buf, actions=actions, lengths=lengths, meta=np.array(json.dumps(stats)))
        checkpoint.atomic_write_bytes(path, buf.getvalue())
        print(json.dumps(stats))
    states, obs = search.trajectory_states(env, actions, lengths)
    return StartStates(env, states, obs, cfg.expert_start_prob)


class StageFailed(ConfigError):
    """A pipeline stage that cannot lead to a base policy; the message names what to change."""


RECIPES = """\
| what the expert's PPO training shows | recipe (flags) | the shipped level that needed it |
|---|---|---|
| it solves episodes | plain (the defaults) | l/mjc_swimmer |
| no solve; its episodes run to the time limit (it stands still, away from the hazard) | `--expert-dense-scale 1.0` | l/mjc_walker |
| no solve with dense scale 1.0; its progress stalls at a gap or obstacle | `--expert-dense-scale 1.0 --expert-start-solutions 8` | l/car_launch |
| no solve with start states either | more steps (`--ppo.total-timesteps`), or another level |  |
"""
"""The decision table `arli pretrain` follows when an expert solves nothing (docs/guide.md, model cards)."""


def recipe_hint(cfg: PretrainConfig, log: list[dict]) -> str:
    """The next recipe to try (`RECIPES`) for an expert that solved nothing, from its PPO log."""
    tail = [r for r in log[-8:] if r.get("train/episode_length") is not None]
    length = float(np.mean([r["train/episode_length"] for r in tail])) if tail else float("nan")
    stands_still = bool(tail) and length >= 0.9 * 256
    if cfg.expert_start_solutions:
        return ("try another --seed, train longer (--ppo.total-timesteps) or pick another level: "
                "start states did not help")
    if cfg.expert_dense_scale is None or cfg.expert_dense_scale < 1.0:
        if stands_still:
            return (f"its episodes last {length:.0f} of 256 steps (it stands still, away from the hazard): "
                    "rerun with --expert-dense-scale 1.0")
        return "rerun with --expert-dense-scale 1.0, or train longer (--ppo.total-timesteps)"
    return "its progress stalls: rerun with --expert-dense-scale 1.0 --expert-start-solutions 8 (start states from random shooting)"


AUTO_RECIPES: tuple[dict, ...] = ({}, {"expert_dense_scale": 1.0}, {"expert_dense_scale": 1.0, "expert_start_solutions": 8})
"""The recipes of `RECIPES` in the order `--recipe auto` tries them."""


def pretrain_auto(cfg: PretrainConfig) -> tuple[Path, PretrainConfig]:
    """`arli pretrain --recipe auto`: the recipes of `RECIPES` in order, from the first one at least as
    strong as `cfg`'s, each in its own stage folder, until one's expert solves episodes. A stage-1
    failure moves on to the next recipe; any other failure, or the last recipe's, stops the
    pipeline with its message. Returns the base policy's path and the config that made it."""
    own = {"expert_dense_scale": cfg.expert_dense_scale, "expert_start_solutions": cfg.expert_start_solutions}
    start = max(i for i, r in enumerate(AUTO_RECIPES) if all(own[k] == v for k, v in r.items()))
    for i, recipe in enumerate(AUTO_RECIPES[start:], start):
        c = dataclasses.replace(cfg, **recipe)
        try:
            return pretrain(c), c
        except StageFailed as err:
            if not str(err).startswith("stage 1/3") or i == len(AUTO_RECIPES) - 1:
                raise
            flags = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in AUTO_RECIPES[i + 1].items())
            print(f"recipe {i + 1}/{len(AUTO_RECIPES)} failed ({err}); --recipe auto goes on with {flags}", flush=True)
    raise AssertionError("unreachable")


def pretrain(cfg: PretrainConfig) -> Path:
    """Run (or continue) the pipeline; returns the path of the BC base policy."""
    try:
        devices = procs.host_devices(cfg.devices)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    out = _level_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    _check_work_dir(out, cfg)
    checkpoint.write_json(out / "pretrain_config.json", checkpoint.config_record(cfg) | {"devices": devices})
    expert_path, demos_path, policy_path = out / "expert.msgpack", out / "demos.npz", out / "policy.msgpack"
    t0 = time.time()
    if not expert_path.exists():
        env = _expert_env(cfg, dense_reward=True, dense_scale=cfg.expert_dense_scale)
        if cfg.expert_start_solutions:
            env = _with_start_states(cfg, env, out / "shooting.npz")
        print(f"[1/3] PPO expert on {cfg.level} (observation delay {cfg.expert_obs_delay}): {cfg.ppo.total_timesteps} steps")
        ckpt = out / "expert.ckpt.msgpack"  # an interrupted expert continues from here
        started_on = checkpoint.read_meta(ckpt).get("devices") if ckpt.exists() else None
        if started_on is not None and started_on != devices:
            raise ConfigError(f"{ckpt} was trained on {started_on} XLA host device(s), this process has {devices}; "
                              f"continue it with --devices {started_on} (a PPO run differs across device counts)")
        print(f"      on {devices} XLA host device(s)")
        init, init_meta = None, {}
        if cfg.expert_init:
            if Path(cfg.expert_init).resolve() == expert_path.resolve():
                raise ConfigError(f"--expert-init {cfg.expert_init} is this work directory's own expert; use another --work-dir")
            init, _, init_meta = ppo.load_expert(cfg.expert_init)
            print(f"      from {cfg.expert_init} ({init_meta.get('env_steps')} env steps)")
        model, history = ppo.train_ppo(env, cfg.ppo, cfg.seed, log_fn=ppo.jsonl_logger(str(expert_path) + ".jsonl"),
                                       checkpoint_path=ckpt, init=init)
        result = ppo.evaluate(_expert_env(cfg), model, cfg.expert_eval_episodes, seed=cfg.seed + 1)
        meta = {"env": {"level": cfg.level, "max_steps": 256, "obs_delay": cfg.expert_obs_delay,
                        "dense_scale": cfg.expert_dense_scale, "start_solutions": cfg.expert_start_solutions,
                        "start_prob": cfg.expert_start_prob}, "seed": cfg.seed, "devices": devices,
                "env_steps": history["env_steps"][-1] + init_meta.get("env_steps", 0), **result}
        if cfg.expert_init:
            meta["init"] = {"path": cfg.expert_init, "env_steps": init_meta.get("env_steps")}
        ppo.save_expert(expert_path, model, cfg.ppo, meta)
        ckpt.unlink(missing_ok=True)
        print(json.dumps(result))
    expert, _, expert_meta = ppo.load_expert(expert_path)
    solved = expert_meta.get("eval/solve_rate") or expert_meta.get("eval/solve_rate_stochastic")
    if not solved and cfg.demos.successful_only:  # (--demos.no-successful-only keeps failed demonstrations)
        log = checkpoint.read_jsonl(str(expert_path) + ".jsonl") if Path(str(expert_path) + ".jsonl").exists() else []
        raise StageFailed(
            f"stage 1/3: the expert in {expert_path} solved 0 of {expert_meta.get('eval/episodes')} episodes after "
            f"{expert_meta.get('env_steps')} steps, so no demonstrations can be made; {recipe_hint(cfg, log)}")
    if not demos_path.exists():
        print("[2/3] demonstrations")
        env = _expert_env(cfg, action_noise=cfg.env_action_noise)
        data, stats = demos_mod.collect_demos(env, expert, cfg.demos, cfg.seed)
        if stats["dataset_size"] == 0:
            raise StageFailed(f"stage 2/3: the expert in {expert_path} solved none of {stats['episodes']} demonstration "
                              f"episodes under the env's action noise {cfg.env_action_noise}; train it longer "
                              "(--ppo.total-timesteps, --expert-init to continue it)")
        demos_mod.save_demos(demos_path, data, stats | {"level": cfg.level, "env_action_noise": cfg.env_action_noise})
    data, demo_stats = demos_mod.load_demos(demos_path)
    if not policy_path.exists():
        print(f"[3/3] BC flow policy on {data['obs'].shape[0]} chunks, {cfg.bc_epochs} epochs")
        fc = flow.FlowPolicyConfig(
            obs_dim=data["obs"].shape[1], action_dim=data["actions"].shape[2], H=data["actions"].shape[1],
            hidden=cfg.bc_hidden, depth=cfg.bc_depth, num_steps=cfg.num_steps,
        )
        policy, losses = flow.train_bc(fc, data["obs"], data["actions"], mask=data["mask"], seed=cfg.seed,
                                       epochs=cfg.bc_epochs, lr=cfg.bc_lr, batch_size=cfg.bc_batch_size)
        meta = {
            "env": f"kinetix/{cfg.level}", "expert": {k: v for k, v in expert_meta.items() if k.startswith("eval/")},
            "expert_env_steps": expert_meta.get("env_steps"), "expert_devices": expert_meta.get("devices"),
            "expert_init": expert_meta.get("init"), "demo_samples": int(data["obs"].shape[0]),
            "demo_expert_success": demo_stats.get("expert_success_rate"), "env_action_noise": cfg.env_action_noise,
            "expert_obs_delay": cfg.expert_obs_delay, "expert_dense_scale": cfg.expert_dense_scale, "bc_epochs": cfg.bc_epochs,
            "bc_loss_mask": "positions past an episode's end are left out of the loss", "bc_loss": [float(x) for x in losses], "seed": cfg.seed,
            "obs_varying_features": demos_mod.varying_features(data["obs"]),
            "pipeline_wall_s": time.time() - t0,
        }
        flow.save_policy(policy_path, policy, meta)
    print(f"base policy: {policy_path}")
    return policy_path


def success_rows(success_by_delay: dict) -> str:
    """The rows `| d | async | async + RTC | sync |` of a base table (`compare.base_success_by_delay`)."""
    return "\n".join(f"| {d} | {r['async']:.3f} | {r['rtc']:.3f} | {r['sync']:.3f} |"
                     for d, r in sorted(success_by_delay.items(), key=lambda x: int(x[0])))


def model_card(policy_path: Path, success_by_delay: dict, episodes: int, cfg: PretrainConfig | None = None,
               conditions: dict | None = None) -> str:
    """A short markdown model card: how the policy was trained, data size, success at d = 0..4."""
    _, meta = flow.load_policy(policy_path)
    conditions = conditions or {"env_action_noise": "?", "noise": "?", "first_chunk": "?"}
    start = ""
    if cfg is not None and cfg.expert_start_solutions:
        start = (f"\n  PPO episodes started, with probability {cfg.expert_start_prob}, from a state on one of "
                 f"{cfg.expert_start_solutions} open-loop\n  solutions found by random shooting (`arli.pretrain.search`).")
    init = meta.get("expert_init")
    cont = f" (the first {init['env_steps']} those of {init['path']}, trained on)" if init else ""
    rows = success_rows(success_by_delay)
    return f"""# Base policy for {meta.get('env')}

- Expert: PPO (2x256 tanh MLPs, dense distance reward on at scale {meta.get('expert_dense_scale') or "0.1 (the level's)"}),
  {meta.get('expert_env_steps')} env steps{cont} on {meta.get('expert_devices') or '?'} XLA host device(s), acting on
  (s_(t-k), a_(t-k:t)) with observation delay k = {meta.get('expert_obs_delay', 0)};
  solve rate {meta.get('expert', {}).get('eval/solve_rate')} deterministic and {meta.get('expert', {}).get('eval/solve_rate_stochastic')} with sampled actions
  over {meta.get('expert', {}).get('eval/episodes', 256)} episodes from the level's start (sparse reward).{start}
- Demonstrations: {meta.get('demo_samples')} chunks (H = 8) from successful expert episodes with Gaussian
  action noise {meta.get('env_action_noise')} in the env; expert success while collecting {meta.get('demo_expert_success')}.
- BC: flow matching, {meta.get('bc_epochs')} epochs, 5 Euler steps; final loss {np.round(meta.get('bc_loss', [np.nan])[-1], 4)}.
- Success of the base policy under the conditions finetuning starts from (`cpu_kinetix`: env action
  noise {conditions['env_action_noise']}, {conditions['noise']}, first chunk `{conditions['first_chunk']}`;
  e = 4, H = 8, {episodes} episodes each):

| d | async | async + RTC | sync |
|---|---|---|---|
{rows}
"""


def finish(cfg: PretrainConfig, ship: bool = False, delay_episodes: int = 512, auto: bool = False) -> Path:
    """Pipeline (`auto`: the recipes of `RECIPES` in turn, `pretrain_auto`), then the base policy's
    success at d = 0..4 (model card), optionally shipped."""
    import shutil
    from importlib import resources

    from arli import presets, train
    from arli.experiments.compare import base_success_by_delay
    from arli.envs.registry import shipped_policy_name

    policy_path, cfg = pretrain_auto(cfg) if auto else (pretrain(cfg), cfg)
    env_name = f"kinetix/{cfg.level}"
    # the conditions a `cpu_kinetix` finetuning run starts from: env noise, warm-up noise, first chunk
    fc = dataclasses.replace(presets.get_preset("cpu_kinetix"), env=env_name, base_policy=str(policy_path), method="dsrl")
    by_delay = base_success_by_delay(fc, range(fc.timing.e + 1), delay_episodes, seed=cfg.seed)
    conditions = {"env_action_noise": fc.env_action_noise, "noise": train.start_noise_description(fc),
                  "first_chunk": fc.timing.first_chunk}
    card = model_card(policy_path, by_delay, delay_episodes, cfg, conditions)
    out = policy_path.parent
    checkpoint.write_json(out / "base_success_by_delay.json",
                          {"episodes": delay_episodes, "success": by_delay, "conditions": conditions})
    checkpoint.atomic_write_bytes(out / "MODEL_CARD.md", card.encode())
    print(card)
    if ship:
        assets = Path(str(resources.files("arli") / "assets" / "policies"))
        name = shipped_policy_name(env_name)
        shutil.copyfile(policy_path, assets / name)
        checkpoint.atomic_write_bytes(assets / name.replace(".msgpack", ".md"), card.encode())
        print(f"shipped {assets / name}")
    return policy_path
