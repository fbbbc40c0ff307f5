"""The simulated-delay asynchronous rollout for pure-JAX environments (DESIGN.md section 2).

One decision cycle per latent-MDP step, for one environment (callers vmap over environments and
seeds). A cycle starts at a decision point `S_j + d - d_rl`:

    1. at an episode start, a prologue plays what is committed before the first decision (the
       hold action for `d - d_rl` steps while the first chunk is computed from `s_0`; nothing with
       `first_chunk="zero_latency"`, whose first chunk is decided at `s_0`);
    2. `pi_rl` sees `s_rl = (s_{S_j}, a_{S_j : S_j+d}, s_{S_j+d-d_rl})` (or an ablation of it) and
       chooses `w`; the frozen base policy denoises `encode(s_{S_j})` from it, RTC-guided towards
       the committed actions if enabled;
    3. the cycle's steps are executed up to the next decision point: committed actions while the
       chunk is not ready, then the new chunk's positions; the observation at the next inference
       start `S_{j+1}` is kept for the next backbone call.

No timing is derived here: which action plays at each step of a cycle, what is committed for the
next one and where its backbone observation lies come from `arli.schedule.cycle_plan` (the
episode's first cycle and every later one), evaluated at trace time into constant index arrays.

The cycle emits its own complete latent transition `(s_rl, w, r, mask, discount, s_rl')`, since
`s_rl'` is known at the next decision point, which is where the cycle ends. An episode that ends
mid-cycle freezes the environment for the rest of the cycle and resets at the cycle's end, so every
episode starts on a cycle boundary; the frozen final observation stands in for `s_rl'` on time-outs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct

from arli import schedule
from arli.agents import dsrl, residual, sac
from arli.config import ConfigError, Timing
from arli.envs.base import Env, EnvState
from arli.policies import flow, rtc

RLState = Literal["naive", "actions", "state", "full"]
ActMode = Literal["policy", "mean", "warmup", "base"]
ACT_MODES: tuple[ActMode, ...] = ("policy", "mean", "warmup", "base")


def mode_index(act_mode: ActMode) -> jax.Array:
    """An act mode as the traced index `choose_w` and `residual_edit` also take: one compiled
    program then serves every mode (evaluation of the base, of pi_rl's mean, of its samples)."""
    if act_mode not in ACT_MODES:
        raise ConfigError(f"act_mode must be one of {'|'.join(ACT_MODES)}, got {act_mode!r}")
    return jnp.int32(ACT_MODES.index(act_mode))


def _by_mode(act_mode: ActMode | jax.Array, branches: dict[str, Callable[[], jax.Array]]) -> jax.Array:
    """The branch of an act mode: chosen at trace time for a name, by `lax.switch` for an index."""
    if isinstance(act_mode, str):
        if act_mode not in branches:
            raise ConfigError(f"act_mode must be one of {'|'.join(ACT_MODES)}, got {act_mode!r}")
        return branches[act_mode]()
    return jax.lax.switch(act_mode, [branches[m] for m in ACT_MODES])


@dataclasses.dataclass(frozen=True)
class RTCConfig:
    """Real-time chunking guidance during denoising (DESIGN.md section 4)."""

    schedule: Literal["exp", "linear", "hard"] = "exp"
    """Prefix-weight schedule (`exp` is the paper's soft masking)."""
    beta: float = 5.0
    """Maximum guidance weight (5 Kinetix, 10 Aloha/real)."""
    end: int | None = None
    """Where the prefix weights reach 0 (default H - e)."""


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Everything static about how a method acts in the environment."""

    timing: Timing = Timing()
    """Chunking and latency (mode sync/async)."""
    rl_state: RLState = "full"
    """What pi_rl and the critic see: naive s_{t-d}; actions (+a_{t-d:t}); state (+s_{t-d_rl}); full."""
    rtc: RTCConfig | None = None
    """RTC guidance towards the committed actions, or None for plain denoising."""
    noise: dsrl.NoiseConfig = dsrl.NoiseConfig()
    """Noise parametrisation of w (repeated or full) and warm-up noise."""
    reward: Literal["dsrl", "sum"] = "dsrl"
    """`dsrl`: -1 per chunk, 0 with mask 0 on success; `sum`: summed env reward."""
    gamma: float = 0.999
    """Per-step discount; a chunk transition is discounted by gamma ** cycle_length."""
    b_w: float = 1.0
    """Noise magnitude bound of pi_rl (warm-up noise is kept inside it)."""
    residual: bool = False
    """Residual RL (DESIGN section 6): the base policy samples N(0, I) noise and pi_rl adds
    a_res = b_w tanh(.) to every executed action, acting on (s_t, a_t) each step."""
    rl_features: tuple[int, ...] | None = None
    """Observation indices pi_rl and the critic see (None: all). The base policy always gets the
    whole observation; `arli.pretrain.demos.varying_features` finds the non-constant ones."""

    def __post_init__(self):
        if self.rtc is not None and self.timing.mode != "async":
            raise ConfigError("RTC guidance needs timing.mode='async' (nothing is committed past a sync hold)")
        if self.rl_state not in ("naive", "actions", "state", "full"):
            raise ConfigError(f"rl_state must be naive|actions|state|full, got {self.rl_state!r}")

    def rl_obs(self, obs: jax.Array) -> jax.Array:
        """The part of an observation pi_rl and the critic see."""
        return obs if self.rl_features is None else obs[..., jnp.asarray(self.rl_features)]

    def rl_state_dim(self, obs_dim: int, action_dim: int) -> int:
        """Size of the flat s_rl vector (residual RL: (s_t, a_t))."""
        if self.rl_features is not None:
            if not self.rl_features or max(self.rl_features) >= obs_dim or min(self.rl_features) < 0:
                raise ConfigError(f"rl_features must be non-empty indices into the {obs_dim} observation features")
            obs_dim = len(self.rl_features)
        if self.residual:
            return obs_dim + action_dim
        n = obs_dim
        if self.rl_state in ("actions", "full"):
            n += self.timing.d * action_dim
        if self.rl_state in ("state", "full"):
            n += obs_dim
        return n

    def obs_offsets(self, obs_dim: int, action_dim: int) -> tuple[int, ...]:
        """Where each observation s_rl holds starts in it: s_{t-d} at 0, and s_{t-d_rl} after the
        intermediate actions for the `state` and `full` variants (pixel SAC finds its images there)."""
        if self.rl_features is not None:
            obs_dim = len(self.rl_features)
        if self.residual or self.rl_state in ("naive", "actions"):
            return (0,)
        return (0, obs_dim + (self.timing.d * action_dim if self.rl_state == "full" else 0))

    def w_dim(self, action_dim: int) -> int:
        """Size of pi_rl's output (w, or a_res for residual RL)."""
        return action_dim if self.residual else dsrl.w_dim(self.noise, self.timing.H, action_dim)

    @property
    def transitions_per_cycle(self) -> int:
        """Latent transitions a cycle emits: one chunk decision, or one per step for residual RL."""
        return self.timing.cycle_length if self.residual else 1


@struct.dataclass
class Carry:
    """Per-environment rollout state between decision points."""

    env_state: EnvState
    obs: jax.Array  # [O] observation at the decision point (s_0 at an episode start)
    obs_b: jax.Array  # [O] the backbone's observation s_{S_j}
    committed: jax.Array  # [H, A] actions committed for steps S_j, S_j+1, ...
    committed_valid: jax.Array  # [H] bool
    start: jax.Array  # [] bool: a new episode, the prologue is still to play
    finished: jax.Array  # [] bool: an ended episode that is not reset (evaluation)


Transition = dict  # one latent-MDP transition (DESIGN.md section 2), as the replay buffer stores it:
# obs [R] s_rl, actions [W] w, rewards [], masks [] (0 at a true terminal), discounts [], next_obs [R]


def make_transition(obs, actions, rewards, masks, discounts, next_obs) -> Transition:
    """A transition dict in the layout `arli.agents.sac.update` reads."""
    return dict(obs=obs, actions=actions, rewards=rewards, masks=masks, discounts=discounts, next_obs=next_obs)


def rl_state(spec: RolloutSpec, obs_b: jax.Array, intermediate: jax.Array, obs_rl: jax.Array) -> jax.Array:
    """s_rl for the chosen variant: concat of s_{t-d}, flattened a_{t-d:t}, s_{t-d_rl}."""
    parts = [spec.rl_obs(obs_b)]
    if spec.rl_state in ("actions", "full"):
        parts.append(intermediate.reshape(-1))
    if spec.rl_state in ("state", "full"):
        parts.append(spec.rl_obs(obs_rl))
    return jnp.concatenate(parts).astype(jnp.float32)


def _hold_committed(env: Env, spec: RolloutSpec, env_state: EnvState) -> tuple[jax.Array, jax.Array]:
    H, d = spec.timing.H, spec.timing.d
    hold = env.hold_action(env_state)
    committed = jnp.zeros((H, env.action_dim), jnp.float32).at[:d].set(hold)
    return committed, jnp.arange(H) < d


def init_carry(env: Env, spec: RolloutSpec, key: jax.Array) -> Carry:
    """A fresh episode about to play its prologue."""
    env_state, obs = env.reset(key)
    committed, valid = _hold_committed(env, spec, env_state)
    if spec.timing.first_chunk == "zero_latency":  # nothing is committed before the first chunk
        committed, valid = jnp.zeros_like(committed), jnp.zeros_like(valid)
    f = jnp.asarray(False)
    return Carry(env_state, obs, jnp.copy(obs), committed, valid, jnp.asarray(True), f)  # no aliased leaves (donation)


def choose_w(spec: RolloutSpec, agent, act_mode: ActMode | jax.Array, s_rl, action_dim: int, key) -> jax.Array:
    """The noise w of one decision: pi_rl sampled (`policy`) or its mean (`mean`), the warm-up
    distribution (`warmup`) or the base policy's N(0, I) (`base`); `act_mode` a name or its
    `mode_index`."""
    H = spec.timing.H
    return _by_mode(act_mode, {
        "policy": lambda: sac.sample_actions(agent, s_rl, key),
        "mean": lambda: sac.sample_actions(agent, s_rl, key, deterministic=True),
        "warmup": lambda: dsrl.sample_warmup_noise(key, spec.noise, H, action_dim, spec.b_w),
        "base": lambda: dsrl.sample_base_noise(key, spec.noise, H, action_dim),
    })


def _play(env: Env, env_state, obs, alive, actions, keys, active=None):
    """Step the env through `actions` [n, A] while alive (and `active` [n], if given); returns
    per-step outputs. An inactive step leaves the env as it is (a first cycle shorter than the rest)."""
    active = jnp.ones(actions.shape[:1], bool) if active is None else active

    def body(c, xs):
        s, o, alive = c
        a, k, act = xs
        live = alive & act
        s2, o2, r, done, info = env.step(s, a, k)
        s = jax.tree_util.tree_map(lambda new, old: jnp.where(live, new, old), s2, s)
        o = jnp.where(live, o2, o)
        out = dict(
            reward=jnp.where(live, r, 0.0),
            success=live & info["success"],
            truncated=live & info["truncated"],
            done=live & done,
            stepped=live,
            obs=o,
        )
        return (s, o, alive & ~(live & done)), out

    (env_state, obs, alive), out = jax.lax.scan(body, (env_state, obs, alive), (actions, keys, active))
    return env_state, obs, alive, out


def residual_state(spec: RolloutSpec, obs: jax.Array, base_action: jax.Array) -> jax.Array:
    """Residual RL's x = (s_t, a_t): pi_rl's features of the observation and the base action."""
    return residual.residual_obs(spec.rl_obs(obs), base_action)


def residual_edit(agent, act_mode: ActMode | jax.Array, x: jax.Array, key: jax.Array, action_dim: int, b_w: float) -> jax.Array:
    """Residual RL's a_res `[A]` on x = (s_t, a_t) for an act mode: pi_rl's sample or mean, the
    warm-up's uniform edit inside [-b_w, b_w], or (the base policy alone) zero; `act_mode` a name or
    its `mode_index`."""
    return _by_mode(act_mode, {
        "policy": lambda: sac.sample_actions(agent, x, key),
        "mean": lambda: sac.sample_actions(agent, x, key, deterministic=True),
        "warmup": lambda: jax.random.uniform(key, (action_dim,), minval=-b_w, maxval=b_w) * dsrl.SUPPORT_MARGIN,
        "base": lambda: jnp.zeros((action_dim,), jnp.float32),
    })


def residual_reward(spec: RolloutSpec, success, terminal):
    """Residual RL's per-step reward: -1, 0 at success, -1/(1-gamma) at a failure terminal."""
    return jnp.where(success, 0.0, jnp.where(terminal, -1.0 / (1.0 - spec.gamma), -1.0))


def _play_residual(env, spec, agent, act_mode, env_state, obs, alive, base_actions, next_actions, active, key):
    """`_play` with residual RL: each step executes a_t + a_res, a_res = pi_rl(s_t, a_t).

    Emits one transition per step: ((s_t, a_t), a_res, r, mask, gamma, (s_{t+1}, a_{t+1})), where
    `next_actions[k]` is the base action of the step after step k (past the cycle's last step, the
    next cycle's first). Reward: -1 per step, 0 with mask 0 at success, -1/(1-gamma) with mask 0
    at a failure terminal. Inactive steps emit invalid transitions.
    """
    L, A = base_actions.shape
    b_w = agent.config.b_w if agent is not None else spec.b_w

    def body(c, xs):
        s, o, alive_in = c
        a, a_next, k, act = xs
        alive = alive_in & act
        k_act, k_env = jax.random.split(k)
        x = residual_state(spec, o, a)
        a_res = residual_edit(agent, act_mode, x, k_act, A, b_w)
        s2, o2, r, done, info = env.step(s, a + a_res, k_env)
        s = jax.tree_util.tree_map(lambda new, old: jnp.where(alive, new, old), s2, s)
        o_next = jnp.where(alive, o2, o)
        success, truncated = alive & info["success"], alive & info["truncated"]
        terminal = alive & done & ~truncated
        reward = residual_reward(spec, success, terminal)
        trans = make_transition(
            obs=x, actions=a_res, rewards=jnp.float32(reward), masks=jnp.where(terminal, 0.0, 1.0),
            discounts=jnp.float32(spec.gamma), next_obs=residual_state(spec, o_next, a_next),
        )
        out = dict(reward=jnp.where(alive, r, 0.0), success=success, truncated=truncated,
                   done=alive & done, stepped=alive, obs=o_next)
        return (s, o_next, alive_in & ~(alive & done)), (out, trans, alive)

    keys = jax.random.split(key, L)
    (env_state, obs, alive_end), (out, trans, valid) = jax.lax.scan(
        body, (env_state, obs, alive), (base_actions, next_actions, keys, active)
    )
    return env_state, obs, alive_end, out, (trans, valid)


def run_cycle(
    env: Env,
    spec: RolloutSpec,
    policy: flow.FlowPolicy,
    agent: sac.SACAgent | None,
    act_mode: ActMode | jax.Array,
    carry: Carry,
    key: jax.Array,
    auto_reset: bool = True,
    rtc_scale: jax.Array | float = 1.0,
    starting: bool | None = None,
) -> tuple[Carry, Transition, jax.Array, dict[str, jax.Array]]:
    """One decision cycle for one environment -> (carry, transition, transition_valid, stats).

    `rtc_scale` multiplies the RTC prefix weights (with `spec.rtc` set): 1 guides, 0 denoises
    exactly as without guidance (the correction is then 0), so runs with and without RTC can share
    one compiled program with a per-run value.
    `starting` states `carry.start` when it is known at trace time (True: a fresh episode; False: an
    episode past its first cycle): the program then holds one cycle plan, and without a prologue to
    play it steps no env for one (under `vmap` a dynamic `carry.start` steps it in every cycle).
    """
    T = spec.timing
    H, d, L = T.H, T.d, T.cycle_length
    A = env.action_dim
    k_pro, k_w, k_steps, k_reset = jax.random.split(key, 4)
    # where each action of this cycle comes from: arli.schedule's plans, as constants at trace time
    first, steady = schedule.cycle_plan(T, first=True), schedule.cycle_plan(T, first=False)
    if starting is None:
        pick = lambda name: jnp.where(carry.start, jnp.asarray(getattr(first, name)), jnp.asarray(getattr(steady, name)))
    else:
        pick = lambda name: jnp.asarray(getattr(first if starting else steady, name))
    kind, index, active, target = pick("kind"), pick("index"), pick("active"), pick("next_target")

    def decide(obs_rl, cur_committed, cur_valid):
        """pi_rl chooses w from s_rl; the base policy denoises encode(s_{S_j}) from it."""
        s_rl = rl_state(spec, carry.obs_b, cur_committed[:d], obs_rl)  # intermediate actions [d, A]
        w = choose_w(spec, agent, "base" if spec.residual else act_mode, s_rl, A, k_w)
        guidance = None
        if spec.rtc is not None:
            prefix = rtc.prefix_weights(H, d, T.e, spec.rtc.schedule, spec.rtc.end)
            guidance = rtc.Guidance(target=cur_committed, weights=prefix * cur_valid * rtc_scale, beta=spec.rtc.beta)
        context = policy.encode(carry.obs_b)
        return s_rl, w, flow.denoise(policy, context, dsrl.to_chunk_noise(w, spec.noise, H, A), guidance)

    # 1. prologue: a new episode plays what is committed before its first decision (the hold)
    alive0 = ~carry.finished
    n_pro = len(first.prologue) if starting is not False else 0
    if n_pro:
        env_state, obs, alive, pro = _play(
            env, carry.env_state, carry.obs, alive0 & carry.start,
            carry.committed[jnp.asarray(first.prologue)], jax.random.split(k_pro, n_pro),
        )
        alive = jnp.where(carry.start, alive, alive0)
    else:
        env_state, obs, alive = carry.env_state, carry.obs, alive0
        pro = dict(done=jnp.zeros((1,), bool), success=jnp.zeros((1,), bool), stepped=jnp.zeros((1,), bool))
    # 2. decision
    s_rl, w, chunk = decide(obs, carry.committed, carry.committed_valid)
    decided = alive  # the decision is taken in a live episode

    # what is committed for the next cycle's steps S_{j+1}, S_{j+1}+1, ... (absolute time)
    hold = env.hold_action(env_state)
    committed = jnp.where((target >= 0)[:, None], chunk[jnp.clip(target, 0, H - 1)],
                          jnp.where((target == -1)[:, None], hold[None], 0.0)).astype(jnp.float32)
    committed_valid = target != -2

    # 3. execute the cycle's steps: the chunk just decided, what was committed, or (past S_{j+1})
    #    what is committed for the next cycle, as the plan says
    safe = jnp.clip(index, 0, H - 1)
    actions = jnp.where((kind == 0)[:, None], chunk[safe],
                        jnp.where((kind == 1)[:, None], carry.committed[safe], committed[safe]))
    if spec.residual:
        nxt = jnp.concatenate([actions[1:], committed[steady.index[0]][None]], axis=0)  # the base action one step later
        env_state, obs_end, alive_end, out, res = _play_residual(
            env, spec, agent, act_mode, env_state, obs, alive, actions, nxt, active, k_steps
        )
    else:
        env_state, obs_end, alive_end, out = _play(env, env_state, obs, alive, actions, jax.random.split(k_steps, L), active)

    obs_seq = jnp.concatenate([obs[None], out["obs"]], axis=0)  # [L+1, O]
    obs_b_next = obs_seq[pick("next_backbone")]  # s_{S_{j+1}}
    s_rl_next = rl_state(spec, obs_b_next, committed[:d], obs_end)

    success = out["success"].any()
    ended = out["done"].any()
    truncated = out["truncated"].any()
    failed_terminal = ended & ~success & ~truncated
    discount = jnp.asarray(spec.gamma ** pick("steps"), jnp.float32)
    if spec.reward == "dsrl":
        # -1 per chunk; success absorbs at 0; a failure terminal absorbs at -1 forever
        reward = jnp.where(success, 0.0, jnp.where(failed_terminal, -1.0 / (1.0 - discount), -1.0))
    else:
        reward = out["reward"].sum()
    mask = jnp.where(ended & ~truncated, 0.0, 1.0)
    transition = make_transition(
        obs=s_rl, actions=w, rewards=jnp.float32(reward), masks=jnp.float32(mask),
        discounts=discount, next_obs=s_rl_next,
    )
    if spec.residual:
        transition, decided = res  # [L] per-step transitions and their validity
    episode_over = pro["done"].any() | ended
    stats = dict(
        env_steps=pro["stepped"].sum() + out["stepped"].sum(),
        episodes=episode_over,
        successes=pro["success"].any() | success,
    )

    # 4. episode end: reset (training) or freeze (evaluation)
    new_carry = Carry(env_state, obs_end, obs_b_next, committed, committed_valid, jnp.asarray(False), carry.finished)
    if auto_reset:
        fresh = init_carry(env, spec, k_reset)
        new_carry = jax.tree_util.tree_map(lambda a, b: jnp.where(episode_over, a, b), fresh, new_carry)
    else:
        new_carry = new_carry.replace(finished=carry.finished | episode_over)
    return new_carry, transition, decided, stats


def evaluate(
    env: Env,
    spec: RolloutSpec,
    policy: flow.FlowPolicy,
    agent: sac.SACAgent | None,
    act_mode: ActMode | jax.Array,
    key: jax.Array,
    num_episodes: int,
    rtc_scale: jax.Array | float = 1.0,
) -> jax.Array:
    """Success rate over `num_episodes` fresh episodes (one jitted program; vmappable).

    Cycles run until every episode has ended (at most the cycles `env.max_steps` needs), so an
    evaluation whose episodes all finish early stops early."""
    n_cycles = -(-env.max_steps // spec.timing.cycle_length) + 2
    k_init, k_run = jax.random.split(key)
    carries = jax.vmap(lambda k: init_carry(env, spec, k))(jax.random.split(k_init, num_episodes))
    keys = jax.random.split(k_run, n_cycles)

    def cycle(c, starting: bool):
        i, carries, successes = c
        step_keys = jax.random.split(keys[i], num_episodes)
        carries, _, _, stats = jax.vmap(
            lambda c, kk: run_cycle(env, spec, policy, agent, act_mode, c, kk, auto_reset=False,
                                    rtc_scale=rtc_scale, starting=starting)
        )(carries, step_keys)
        return i + 1, carries, successes | stats["successes"]

    def running(c):
        i, carries, _ = c
        return (i < n_cycles) & ~carries.finished.all()

    # every episode starts in the first cycle and none after it: two plans known at trace time
    first = cycle((jnp.int32(0), carries, jnp.zeros((num_episodes,), bool)), starting=True)
    _, _, successes = jax.lax.while_loop(running, lambda c: cycle(c, starting=False), first)
    return successes.mean()
