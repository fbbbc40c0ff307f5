"""The finetuning loop's programs for a host env (MuJoCo; `env.host`), driven by the host engine.

`HostPrograms` has the three programs of `arli.train._block_fns` (warm-up block, training block,
evaluation) with their signatures and semantics, so one driver (`arli.train.finetune_batch`:
checkpoints, metrics, resume, summaries) serves pure-JAX and host envs. Here each environment of
each run is a `StepClock` over the env (the engine asks `arli.schedule` every timing question),
transitions go through the same pure `train.absorb` into the same replay buffers, and the SAC
updates are the jitted, vmapped `train.learn`. The keys follow the simulator's protocol
(`arli.runtime.engine`): collection cycle keys from `train.cycle_keys`, an environment's first
episode from its `init_state` key, evaluation episodes and cycles as `simulate.evaluate` splits
them, so a host run of a pure-JAX env plays what the jitted loop plays.

A host env's episodes are not in the checkpoint: a resumed run starts new episodes (from keys
folded from the run's rng), which the metrics count from there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from arli import train
from arli.policies import flow
from arli.rollout import simulate as sim
from arli.runtime.engine import Engine, StepClock
from arli.runtime.protocol import FlowBackend


def _row(tree, i: int):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


class HostPrograms:
    """Warm-up, training and evaluation of a batch of runs (seeds x methods, stacked on the leading
    axis) on a host env; see the module docstring."""

    def __init__(self, env, spec: sim.RolloutSpec, policy: flow.FlowPolicy, num_envs: int, num_updates: int,
                 eval_episodes: int, seeds, rtc_scale):
        self.env, self.spec, self.N, self.E = env, spec, num_envs, eval_episodes
        self.seeds = np.asarray(seeds)
        self.backend = FlowBackend(policy)
        scales = np.asarray(rtc_scale, np.float32)
        self.engines = [[Engine(spec, self.backend, None, "warmup", rtc_scale=float(r)) for _ in range(num_envs)]
                        for r in scales]
        self.eval_engines = [Engine(spec, self.backend, None, "base", rtc_scale=float(r)) for r in scales]
        self.clocks: list[list[StepClock]] | None = None
        self._absorb = jax.jit(jax.vmap(train.absorb), donate_argnums=0)
        self._learn = jax.jit(jax.vmap(lambda ts: train.learn(ts, num_updates)), donate_argnums=0)
        self._keys = jax.jit(jax.vmap(lambda ts: train.cycle_keys(ts, num_envs)))

    def programs(self):
        """(warm, train, evaluate) with `arli.train._block_fns`'s signatures."""
        return self.warm, self.train, self.evaluate

    # ---- episodes --------------------------------------------------------------------------
    def _start(self, ts: train.TrainState) -> None:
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

    def collect(self, ts: train.TrainState, act_mode: sim.ActMode) -> train.TrainState:
        """One decision cycle in every environment of every run (`train.collect` on the host)."""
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
    def warm(self, policy, ts: train.TrainState, rtc_scale, n: int) -> train.TrainState:
        """`n` warm-up cycles (the warm-up noise distribution)."""
        for _ in range(n):
            ts = self.collect(ts, "warmup")
        return ts

    def train(self, policy, ts: train.TrainState, rtc_scale, n: int):
        """`n` iterations of one cycle with pi_rl sampling, then the runs' SAC updates -> (state,
        the last iteration's metrics `[runs]`), as the jitted block returns them."""
        for _ in range(n):
            ts = self.collect(ts, "policy")
            ts, metrics = self._learn(ts)
        return ts, metrics

    def evaluate(self, policy, agent, keys, rtc_scale, mode: sim.ActMode) -> np.ndarray:
        """Success rate per run over `eval_episodes` fresh episodes (`simulate.evaluate`'s keys)."""
        L = self.spec.timing.cycle_length
        n_cycles = -(-self.env.max_steps // L) + 2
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

