"""Named, typed run configurations (`paper_*`: the paper's tables exactly; `cpu_*`: documented
CPU budgets that sit beside them; `debug_*`: seconds, for tests). Override any field from the CLI."""

from __future__ import annotations

import dataclasses
from typing import Literal

from arli.agents import dsrl, residual
from arli.agents.dsrl import NoiseConfig
from arli.agents.sac import SACConfig
from arli.config import ConfigError, Timing, from_dict
from arli.policies.rtc import RTCConfig


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """One finetuning run (docs/design.md sections 2, 6 and 9)."""

    env: str = "toy"
    """Task: `toy` or `kinetix/<level>`."""
    env_action_noise: float = 0.0
    """Std of Gaussian noise a Kinetix level adds to every executed action, in training and in
    evaluation (RTC's Kinetix benchmark: 0.1). 0: the level's deterministic physics, so that one
    start state and pi_rl's mean noise make an evaluation one trajectory per seed."""
    env_dense_reward: bool = False
    """Add a Kinetix level's dense distance shaping to the env reward (the term its PPO expert
    trains on); pi_rl sees it with `reward="sum"`. Success is the sparse goal either way."""
    method: str = "arli"
    """sync | dsrl | dsrl_rtc | arli_actions | arli_state | arli | arli_rtc."""
    base_policy: str | None = None
    """Path of a base policy file; None uses the one shipped for `env`."""
    base_server: str | None = None
    """`host:port` of an `arli serve` whose policy is the base instead (a LeRobot VLA served with
    `--backend lerobot`), run through the host engine's step clock: a host env only."""
    timing: Timing = Timing()
    """Chunk length H, execute horizon e, delays d and d_rl (mode is set by the method)."""
    noise: NoiseConfig = NoiseConfig()
    """Noise parametrisation of w and the warm-up noise distribution."""
    rtc: RTCConfig = RTCConfig()
    """RTC guidance settings, used by the *_rtc methods."""
    sac: SACConfig = SACConfig()
    """Noise-space SAC hyperparameters (b_w, critics, UTD, learning rates)."""
    residual_sac: SACConfig = residual.PAPER_KINETIX_RESIDUAL_SAC
    """SAC hyperparameters of the residual baseline (paper residual table; b_w <= 0.1)."""
    residual_gamma: float = 0.99
    """Per-step discount of the residual baseline (its transitions are single steps)."""
    rl_obs: Literal["all", "varying"] = "all"
    """Observation features pi_rl and the critic see: `all`, or `varying` (only those that vary over
    the base policy's demonstrations, recorded in its file; the CPU pruning of docs/design.md section 9)."""
    reward: Literal["dsrl", "sum"] = "dsrl"
    """Latent-MDP reward: dsrl (-1 per chunk, 0 at success) or the summed env reward."""
    gamma: float = 0.999
    """Per-step discount (a chunk transition is discounted by gamma ** steps in the cycle)."""
    num_envs: int = 1
    """Environments stepped in parallel per seed (UTD counts gradient steps per transition)."""
    env_steps: int = 100_000
    """Environment steps per seed, warm-up included."""
    warmup_transitions: int = 500
    """Latent transitions collected with warm-up noise before training."""
    eval_every: int = 5_000
    """Environment steps between evaluations."""
    eval_episodes: int = 50
    """Rollouts per evaluation (pi_rl's mean noise; the base policy with N(0, I) noise)."""
    eval_sampled: bool = False
    """Also evaluate pi_rl sampling its noise (`eval/success_sampled`). On a deterministic level the
    mean-noise evaluation is one trajectory per seed (success 0 or 1); the sampled one is not.
    Doubles the evaluation cost."""
    keep_checkpoints: bool = False
    """Also keep pi_rl's actor after every evaluation in `checkpoints/<iteration>.msgpack`, which
    `arli analyze` replays (a few hundred kB each)."""
    buffer_capacity: int = 1_000_000
    """Replay capacity in latent transitions."""
    seeds: tuple[int, ...] = (0,)
    """Run seeds; all are trained together in one vmapped program."""
    control_hz: float = 50.0
    """Control rate at which the simulated env steps are counted as robot time, for the paper's
    successes-per-hour estimate (`train/successes_per_hour`; the runtime's default rate)."""

    def __post_init__(self):
        if self.num_envs < 1 or self.eval_episodes < 1 or not self.seeds:
            raise ConfigError("num_envs and eval_episodes must be >= 1 and seeds non-empty")
        if self.warmup_transitions > self.buffer_capacity:
            raise ConfigError("warmup_transitions exceeds buffer_capacity; raise --buffer-capacity")
        if self.sac.batch_size > self.buffer_capacity:
            raise ConfigError("sac.batch_size exceeds buffer_capacity")
        try:
            residual.check_residual_config(self.residual_sac)
        except ValueError as err:
            raise ConfigError(str(err)) from err



PRESETS: dict[str, FinetuneConfig] = {
    # Paper appendix tables (Kinetix): exact values; a GPU preset (~1 s per transition on 2 CPU cores).
    # The env's action noise 0.1 is RTC's Kinetix benchmark, which the paper's experiments use.
    "paper_kinetix": FinetuneConfig(
        env="kinetix/l/mjc_swimmer", env_action_noise=0.1, timing=Timing(H=8, e=4, d=4, d_rl=1),
        noise=dsrl.PAPER_KINETIX_NOISE, rtc=RTCConfig("exp", 5.0), sac=dsrl.PAPER_KINETIX_SAC, gamma=0.999, num_envs=1, env_steps=1_000_000,
        warmup_transitions=500, eval_every=20_000, eval_episodes=50, eval_sampled=True,
    ),
    # Kinetix on 2 CPU cores: the paper's networks and timing with 2 critics, UTD 2 and 8 envs per
    # seed (gradient steps per env step 0.5 instead of 5; residual RL: 2 critics, 1 instead of 4),
    # and pi_rl sees only the observation features that vary over the base policy's demonstrations;
    # reported beside paper_kinetix, never for it.
    "cpu_kinetix": FinetuneConfig(
        env="kinetix/l/mjc_swimmer", env_action_noise=0.1, timing=Timing(H=8, e=4, d=4, d_rl=1),
        noise=dsrl.PAPER_KINETIX_NOISE, rtc=RTCConfig("exp", 5.0),
        sac=dataclasses.replace(dsrl.PAPER_KINETIX_SAC, num_critics=2, utd=2),
        residual_sac=dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, num_critics=2, utd=1),
        rl_obs="varying", gamma=0.999, num_envs=8, env_steps=200_000, warmup_transitions=512,
        eval_every=10_000, eval_episodes=50, eval_sampled=True, buffer_capacity=100_000, seeds=(0, 1, 2),
    ),
    # Paper appendix tables (AlohaTransferCube, pixel SAC): exact values; a GPU preset. H = 50, e = 25,
    # d = 20, d_rl = 10, 10 critics, UTD 25, b_w 2.0, 1000 warm-up transitions with N(0, 0.3) noise,
    # RTC beta 10; the CNN of 4 x 32 filters and random shifts of 4 pixels. The replay holds the
    # 64x64 images of s_rl as floats (~200 kB per transition), hence its capacity.
    "paper_aloha": FinetuneConfig(
        env="aloha/transfer_cube", timing=Timing(H=50, e=25, d=20, d_rl=10), noise=dsrl.PAPER_ALOHA_NOISE,
        rtc=RTCConfig("exp", 10.0), sac=dsrl.PAPER_ALOHA_SAC, residual_sac=residual.PAPER_ALOHA_RESIDUAL_SAC,
        gamma=0.999, num_envs=1, env_steps=50_000, warmup_transitions=1000, eval_every=5_000, eval_episodes=50,
        buffer_capacity=10_000,
    ),
    # AlohaTransferCube on 2 CPU cores: the paper's timing, networks of 3 x 128 with a CNN of 4 x 16
    # filters whose first two convolutions have stride 2 (half the update time of one), 2 critics,
    # UTD 2, batch 128, 400 warm-up transitions, 50 evaluation episodes. Residual RL acts every env
    # step, 25 transitions per chunk: UTD 0.08 gives it the same 2 gradient steps per cycle as the
    # noise-space methods (UTD 1 would cost 12x their compute), and an actor lr of 1e-4 (as
    # cpu_toy) moves its residual within that budget. RTC's largest guidance weight is 1, not the
    # paper's 10: the shipped clean-chunk base at d = 20 succeeds 0.28 with beta 1, 0.12 with 3,
    # 0.08 with 10 and 0.18 naive (results/aloha/base*). Reported beside paper_aloha, never for it.
    "cpu_aloha": FinetuneConfig(
        env="aloha/transfer_cube", timing=Timing(H=50, e=25, d=20, d_rl=10), noise=dsrl.PAPER_ALOHA_NOISE,
        rtc=RTCConfig("exp", 1.0),
        sac=dataclasses.replace(dsrl.PAPER_ALOHA_SAC, num_critics=2, utd=2, batch_size=128, encoder_filters=16,
                                encoder_strided=2),
        residual_sac=dataclasses.replace(residual.PAPER_ALOHA_RESIDUAL_SAC, num_critics=2, utd=0.08, batch_size=128,
                                         encoder_filters=16, encoder_strided=2, actor_lr=1e-4),
        gamma=0.999, num_envs=1, env_steps=40_000, warmup_transitions=400, eval_every=10_000, eval_episodes=50,
        buffer_capacity=4_000, seeds=(0, 1, 2),
    ),
    # The toy task on 2 CPU cores: 2 critics, 2x128 nets, UTD 2, 8 envs per seed.
    # Residual RL there: the same networks, UTD 1 per step, and an actor lr of 1e-4 instead of the
    # paper's 1e-6, which moves a residual too little for a 30k-step budget.
    "cpu_toy": FinetuneConfig(
        env="toy", timing=Timing(H=8, e=4, d=4, d_rl=1), noise=NoiseConfig("repeated", 1.0),
        rtc=RTCConfig("exp", 5.0),
        sac=SACConfig(hidden=128, depth=2, num_critics=2, batch_size=256, utd=2, b_w=1.0),
        residual_sac=dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=128, depth=2, num_critics=2,
                                         utd=1, actor_lr=1e-4),
        gamma=0.99, num_envs=8, env_steps=30_000, warmup_transitions=512, eval_every=4_000,
        eval_episodes=256, buffer_capacity=20_000, seeds=(0, 1, 2),
    ),
    # Seconds: for tests and smoke runs.
    "debug_toy": FinetuneConfig(
        env="toy", timing=Timing(H=8, e=4, d=4, d_rl=1),
        sac=SACConfig(hidden=32, depth=2, num_critics=2, batch_size=32, utd=1),
        residual_sac=dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=32, depth=2, num_critics=2,
                                         batch_size=32, utd=1),
        num_envs=2, env_steps=400, warmup_transitions=32, eval_every=160, eval_episodes=8,
        buffer_capacity=1_000, seeds=(0,),
    ),
}


def get_preset(name: str) -> FinetuneConfig:
    """A preset by name, with the list of names on error."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def config_from_dict(d: dict) -> FinetuneConfig:
    """Rebuild a saved config; unknown fields are dropped with a warning, missing ones take defaults."""
    return from_dict(FinetuneConfig, d)
