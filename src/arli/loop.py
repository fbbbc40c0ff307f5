"""The finetuning loop's pure programs (docs/design.md section 6), as PureJaxRL keeps its `make_train`.

A run's state is one `TrainState` per seed (a pytree, vmapped over seeds, and over methods of equal
shapes). Its programs are pure functions of it: `collect` (one decision cycle in every environment,
`arli.drivers.simulate.run_cycle`), `absorb` (a cycle's transitions into the replay buffer and its
episode statistics into the counters), `learn` (SAC gradient steps on the buffer), `train_iteration`
(collect, then learn), and the three block programs the driver runs between evaluations (warm-up,
training and evaluation blocks): jitted and vmapped for a pure-JAX env (`jitted_programs`), or with
the same signatures run by the host engine's step clocks for a host env (`HostPrograms`: MuJoCo),
where `absorb` and `learn` are the same jitted functions. The imperative shell around them
(checkpoints, metrics, resume, summaries) is `arli.train`.

Host envs: each environment of each run is a `StepClock` over the env (`arli.drivers.host`), keys
follow the simulator's protocol (collection cycle keys from `collect_keys`, an environment's first
episode from its `init_state` key, evaluation episodes and cycles as `simulate.evaluate` splits
them), so a host run of a pure-JAX env plays what the jitted loop plays. A host env's episodes are
not in the checkpoint: a resumed run starts new episodes (from keys folded from the run's rng),
which the metrics count from there.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from arli import mdp, presets, schedule
from arli.agents import sac
from arli.config import ConfigError
from arli.data import replay
from arli.drivers import simulate as sim
from arli.drivers.host import Engine, StepClock
from arli.envs.base import Env, is_host, seen_dim, view_image_shape
from arli.methods import get_method
from arli.mdp import ActMode, RolloutSpec, Transition
from arli.policies import flow
from arli.policies.protocol import BasePolicy, FlowBackend


@struct.dataclass
class TrainState:
    """Everything a run carries for one seed (a pytree; vmapped over seeds)."""

    agent: sac.SACAgent
    buffer: replay.ReplayBuffer
    carries: sim.Carry | None  # [N] per environment (None: a host env, whose episodes live in step clocks)
    rng: jax.Array
    env_steps: jax.Array
    transitions: jax.Array
    episodes: jax.Array
    successes: jax.Array
    episode_steps: jax.Array  # [N] steps of each environment's current episode so far
    recent: replay.ReplayBuffer  # the last RECENT_EPISODES ended episodes: {"steps", "success"}


RECENT_EPISODES = 20
"""Ended training episodes kept for the successes-per-hour estimate (the paper's window)."""

def sac_config(cfg: presets.FinetuneConfig) -> sac.SACConfig:
    """The SAC settings of the config's method (residual RL has its own table)."""
    return cfg.residual_sac if get_method(cfg.method).residual else cfg.sac


def pixel_sac_config(conf: sac.SACConfig, env: Env, spec: RolloutSpec) -> sac.SACConfig:
    """`conf` for pi_rl on `env` under `spec`: an image env's pixel layout filled in (the image shape
    of its `view` and where each observation's image starts in s_rl, for pixel SAC's CNN), a vector
    env's config unchanged. The simulated loop (`agent_config`) and the online runtime
    (`arli.runtime.online`) both build their agents' configs here."""
    shape = view_image_shape(env)
    if shape is None:
        return conf
    if spec.rl_features is not None:
        raise ConfigError("rl_obs='varying' selects features of vector observations; use --rl-obs all with an image env")
    return dataclasses.replace(conf, image_shape=shape, image_offsets=spec.obs_offsets(seen_dim(env), env.action_dim))


def agent_config(cfg: presets.FinetuneConfig, env: Env, spec: RolloutSpec) -> sac.SACConfig:
    """The SAC config of a run's agent: `sac_config`, with an image env's pixel layout filled in
    (`pixel_sac_config`)."""
    return pixel_sac_config(sac_config(cfg), env, spec)


def init_state(cfg: presets.FinetuneConfig, env: Env, spec: RolloutSpec, seed: jax.Array) -> TrainState:
    """A fresh agent, empty buffer and fresh episodes, every key derived from `seed` (a host env's
    episodes live in its step clocks, `arli.rollout.host`, and `carries` is None)."""
    root = jax.random.PRNGKey(seed)
    k_agent, k_env, k_run = (jax.random.fold_in(root, i) for i in range(3))
    obs_dim = spec.rl_state_dim(seen_dim(env), env.action_dim)
    w_dim = spec.w_dim(env.action_dim)
    agent = sac.create(k_agent, agent_config(cfg, env, spec), obs_dim, w_dim)
    example = mdp.make_transition(
        obs=jnp.zeros(obs_dim), actions=jnp.zeros(w_dim), rewards=jnp.float32(0), masks=jnp.float32(0),
        discounts=jnp.float32(0), next_obs=jnp.zeros(obs_dim),
    )
    buffer = replay.create(example, cfg.buffer_capacity)
    carries = None if is_host(env) else jax.vmap(lambda k: sim.init_carry(env, spec, k))(jax.random.split(k_env, cfg.num_envs))
    z = jnp.zeros(4, jnp.int32)  # four distinct counters (a donated state may not alias its leaves)
    recent = replay.create({"steps": jnp.int32(0), "success": jnp.bool_(False)}, RECENT_EPISODES)
    return TrainState(agent, buffer, carries, k_run, z[0], z[1], z[2], z[3],
                      jnp.zeros((cfg.num_envs,), jnp.int32), recent)


def collect_keys(ts: TrainState, num_envs: int) -> tuple[jax.Array, jax.Array]:
    """(the run's next rng, one key per environment) of a collection cycle."""
    rng, key = jax.random.split(ts.rng)
    return rng, jax.random.split(key, num_envs)


def collect(env: Env, spec: RolloutSpec, policy: flow.FlowPolicy, act_mode: ActMode, ts: TrainState,
            rtc_scale: jax.Array | float = 1.0):
    """One decision cycle in every environment; the transitions go into the buffer."""
    rng, keys = collect_keys(ts, ts.carries.start.shape[0])
    carries, trans, valid, stats = jax.vmap(
        lambda c, k: sim.run_cycle(env, spec, policy, ts.agent, act_mode, c, k, rtc_scale=rtc_scale)
    )(ts.carries, keys)
    if spec.residual:  # [N, L] per-step transitions -> [N * L]
        trans, valid = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), (trans, valid))
    return absorb(ts.replace(carries=carries, rng=rng), trans, valid, stats), stats


def absorb(ts: TrainState, trans: Transition, valid: jax.Array, stats: dict) -> TrainState:
    """A cycle's transitions (`valid` ones) into the buffer and its per-environment stats ([N]
    env_steps, episodes, successes) into the run's counters and recent-episode window."""
    buffer = replay.add(ts.buffer, trans, valid)
    steps = ts.episode_steps + stats["env_steps"]  # [N]
    recent = replay.add(ts.recent, {"steps": steps, "success": stats["successes"]}, stats["episodes"])
    return ts.replace(
        buffer=buffer, recent=recent,
        episode_steps=jnp.where(stats["episodes"], 0, steps),
        env_steps=ts.env_steps + stats["env_steps"].sum(),
        transitions=ts.transitions + valid.sum(),
        episodes=ts.episodes + stats["episodes"].sum(),
        successes=ts.successes + stats["successes"].sum(),
    )


def learn(ts: TrainState, num_updates: int):
    """`num_updates` SAC gradient steps on the run's buffer -> (state, mean metrics)."""
    rng, key = jax.random.split(ts.rng)
    agent, metrics = sac.update_from_buffer(ts.agent, ts.buffer, key, num_updates)
    return ts.replace(agent=agent, rng=rng), metrics


def train_iteration(env, spec, policy, num_updates: int, ts: TrainState, rtc_scale: jax.Array | float = 1.0):
    """Collect one cycle with pi_rl, then `num_updates` SAC gradient steps (UTD x envs)."""
    ts, _ = collect(env, spec, policy, "policy", ts, rtc_scale)
    return learn(ts, num_updates)


def jitted_programs(env: Env, spec: RolloutSpec, num_updates: int, eval_episodes: int):
    """Jitted programs vmapped over runs (seeds, and methods of equal shapes), each run with its
    RTC scale: warm-up block, training block (-> state, the metrics of its last iteration),
    evaluation."""

    def warm(policy, ts, rtc_scale, n):
        return jax.lax.fori_loop(0, n, lambda _, t: collect(env, spec, policy, "warmup", t, rtc_scale)[0], ts)

    def train(policy, ts, rtc_scale, n):
        step = lambda carry: train_iteration(env, spec, policy, num_updates, carry[0], rtc_scale)
        shapes = jax.eval_shape(step, (ts, None))[1]
        metrics = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
        return jax.lax.fori_loop(0, n, lambda _, carry: step(carry), (ts, metrics))

    def evaluate(policy, agent, key, rtc_scale, mode):
        return sim.evaluate(env, spec, policy, agent, mode, key, eval_episodes, rtc_scale)

    # the number of cycles `n` is an argument, not a constant: a block of any length (the last,
    # shorter one included) runs the same compiled program; the train state is donated, so that
    # XLA updates the replay buffers in place instead of copying them
    warm_j = jax.jit(jax.vmap(warm, in_axes=(None, 0, 0, None)), donate_argnums=1)
    train_j = jax.jit(jax.vmap(train, in_axes=(None, 0, 0, None)), donate_argnums=1)
    # the act mode is an index as well: one evaluation program for the base, pi_rl's mean and its samples
    eval_modes = jax.jit(jax.vmap(evaluate, in_axes=(None, 0, 0, 0, None)))
    eval_j = lambda policy, agent, key, rtc_scale, mode: eval_modes(policy, agent, key, rtc_scale, mdp.mode_index(mode))
    return warm_j, train_j, eval_j


def block_programs(env: Env, spec: RolloutSpec, policy: flow.FlowPolicy | BasePolicy, num_envs: int, num_updates: int,
                   eval_episodes: int, seeds: jax.Array, rtc_scale: jax.Array):
    """The loop's (warm-up, training, evaluation) programs: jitted (`jitted_programs`), or for a host env
    the same three run by the host engine's step clocks (`HostPrograms`)."""
    if is_host(env):
        return HostPrograms(env, spec, policy, num_envs, num_updates, eval_episodes, seeds, rtc_scale).programs()
    return jitted_programs(env, spec, num_updates, eval_episodes)


def evaluate_base(env: Env, spec: RolloutSpec, policy: flow.FlowPolicy | BasePolicy, key: jax.Array, num_episodes: int,
                  act_mode: ActMode = "warmup") -> float:
    """The base policy's success rate alone (no pi_rl: `warmup` or `base` noise) over `num_episodes`
    fresh episodes from `key`: the jitted simulator, or for a host env its step clocks with the
    same episodes and keys."""
    if act_mode in ("policy", "mean"):
        raise ConfigError(f"evaluate_base runs the base policy without pi_rl; act_mode {act_mode!r} needs an agent")
    if is_host(env):
        ev = HostPrograms(env, spec, policy, 1, 1, num_episodes, [0], [1.0]).evaluate
        return float(ev(policy, None, key[None], None, act_mode)[0])
    return float(jax.jit(lambda p, k: sim.evaluate(env, spec, p, None, act_mode, k, num_episodes))(policy, key))


def start_mode(spec: RolloutSpec) -> ActMode:
    """How the base policy acts in the data a run starts from, which is how its base success is
    measured: DSRL/ARLI warm up with `dsrl.sample_warmup_noise` (N(0, sigma^2), clipped into
    pi_rl's support); residual RL starts from the base policy's own noise (`dsrl.sample_base_noise`) with a zero edit."""
    return "base" if spec.residual else "warmup"


def updates_per_cycle(utd: float, transitions: int) -> int:
    """SAC gradient steps after each cycle of `transitions` new transitions: `utd` per transition,
    rounded to the nearest int and at least 1."""
    return max(1, round(utd * transitions))



def host_backend(policy) -> BasePolicy:
    """A base policy as the host engine calls it: a flow policy compiled into a `FlowBackend`, a
    backend (a served VLA, `arli.train.served_base`) as it is."""
    return policy if isinstance(policy, BasePolicy) else FlowBackend(policy)


def _row(tree, i: int):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


class HostPrograms:
    """Warm-up, training and evaluation of a batch of runs (seeds x methods, stacked on the leading
    axis) on a host env; see the module docstring."""

    def __init__(self, env, spec: RolloutSpec, policy: flow.FlowPolicy | BasePolicy, num_envs: int, num_updates: int,
                 eval_episodes: int, seeds, rtc_scale):
        self.env, self.spec, self.N, self.E = env, spec, num_envs, eval_episodes
        self.seeds = np.asarray(seeds)
        self.backend = host_backend(policy)
        scales = np.asarray(rtc_scale, np.float32)
        self.engines = [[Engine(spec, self.backend, None, "warmup", rtc_scale=float(r)) for _ in range(num_envs)]
                        for r in scales]
        self.eval_engines = [Engine(spec, self.backend, None, "base", rtc_scale=float(r)) for r in scales]
        self.clocks: list[list[StepClock]] | None = None
        self._absorb = jax.jit(jax.vmap(absorb), donate_argnums=0)
        self._learn = jax.jit(jax.vmap(lambda ts: learn(ts, num_updates)), donate_argnums=0)
        self._keys = jax.jit(jax.vmap(lambda ts: collect_keys(ts, num_envs)))

    def programs(self):
        """(warm, train, evaluate) with `jitted_programs`' signatures."""
        return self.warm, self.train, self.evaluate

    # ---- episodes --------------------------------------------------------------------------
    def _start(self, ts: TrainState) -> None:
        """Each environment's step clock: its first episode from `init_state`'s environment keys
        (a fresh run), or from keys folded from the run's rng (a resumed one)."""
        fresh = int(np.asarray(ts.env_steps).max()) == 0
        self.clocks = []
        for r, seed in enumerate(self.seeds):
            if fresh:
                keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(int(seed)), 1), self.N)
            else:
                keys = jax.random.split(jax.random.fold_in(ts.rng[r], 17), self.N)
            self.clocks.append([StepClock(self.env, eng, k) for eng, k in zip(self.engines[r], keys)])

    def collect(self, ts: TrainState, act_mode: ActMode) -> TrainState:
        """One decision cycle in every environment of every run (`collect` on the host)."""
        if self.clocks is None:
            self._start(ts)
        rng, keys = self._keys(ts)
        keys = np.asarray(keys)
        R, N, P = len(self.seeds), self.N, self.spec.transitions_per_cycle
        # environment i's transitions at [i * P, (i + 1) * P) (residual RL: one per step; shapes only)
        trans = jax.tree_util.tree_map(lambda x: np.zeros((R, N * P) + x.shape[2:], x.dtype), ts.buffer.data)
        valid = np.zeros((R, N * P), bool)
        stats = {"env_steps": np.zeros((R, N), np.int32), "episodes": np.zeros((R, N), bool),
                 "successes": np.zeros((R, N), bool)}
        for r in range(R):
            agent = _row(ts.agent, r) if act_mode in ("policy", "mean") else None
            for i, clock in enumerate(self.clocks[r]):
                clock.engine.set_policy(agent, act_mode)
                out = clock.cycle(jnp.asarray(keys[r, i]))
                if out.transition is not None:
                    steps = out.transition if isinstance(out.transition, list) else [out.transition]
                    for k, tr in enumerate(steps):
                        for name, v in tr.items():
                            trans[name][r, i * P + k] = v
                        valid[r, i * P + k] = True
                stats["env_steps"][r, i] = len(out.executed)
                stats["episodes"][r, i] = out.episode_over
                stats["successes"][r, i] = out.success
        return self._absorb(ts.replace(rng=rng), trans, valid, stats)

    # ---- the three programs ------------------------------------------------------------------
    def warm(self, policy, ts: TrainState, rtc_scale, n: int) -> TrainState:
        """`n` warm-up cycles (the warm-up noise distribution)."""
        for _ in range(n):
            ts = self.collect(ts, "warmup")
        return ts

    def train(self, policy, ts: TrainState, rtc_scale, n: int):
        """`n` iterations of one cycle with pi_rl sampling, then the runs' SAC updates -> (state,
        the last iteration's metrics `[runs]`), as the jitted block returns them."""
        for _ in range(n):
            ts = self.collect(ts, "policy")
            ts, metrics = self._learn(ts)
        return ts, metrics

    def evaluate(self, policy, agent, keys, rtc_scale, mode: ActMode) -> np.ndarray:
        """Success rate per run over `eval_episodes` fresh episodes (`simulate.evaluate`'s keys and cycle bound)."""
        n_cycles = schedule.episode_cycles(self.spec.timing, self.env.max_steps)
        out = np.zeros(len(self.seeds), np.float32)
        for r, engine in enumerate(self.eval_engines):
            engine.set_policy(_row(agent, r) if mode in ("policy", "mean") else None, mode)
            k_init, k_run = jax.random.split(keys[r])
            starts = jax.random.split(k_init, self.E)
            cycles = np.asarray(jax.vmap(lambda k: jax.random.split(k, self.E))(jax.random.split(k_run, n_cycles)))
            wins = 0
            for e in range(self.E):
                clock = StepClock(self.env, engine, starts[e])
                for i in range(n_cycles):
                    res = clock.cycle(jnp.asarray(cycles[i, e]))
                    if res.success:
                        wins += 1
                    if res.episode_over:
                        break
            out[r] = wins / self.E
        return out
