"""The host engine: the latent MDP's decision cycles driven tick by tick (docs/design.md section 5).

`Engine` keeps one episode's chunks and what is committed for each absolute step, and asks
`arli.schedule` every timing question: what plays at tick t (`source_at`), when the backbone
starts (`backbone_obs_step`), when pi_rl is called (`rl_obs_step`), which steps are committed when a
chunk is decided (from `chunk_ready_step` through the next chunk's `intermediate_steps`), what the
intermediate actions are and what RTC inpaints (`rtc_target`). It has no timing logic of its own,
so the same code runs under two clocks:

- `StepClock` (here): each tick is one step of an arli `Env` (JAX or not), inference is instantaneous
  in steps, and with the simulator's keys it reproduces `arli.drivers.simulate.run_cycle`'s latent
  transitions (tests/test_runtime_engine.py);
- the wall clock (`arli.runtime.realtime`): a control loop plays what is committed while a worker
  thread runs encode / pi_rl / denoise; a late chunk leaves steps uncommitted, which `action` fills
  with the newest chunk's remainder by absolute time and then the hold action, counting the miss.

Keys follow the latent MDP's protocol (`arli.mdp.cycle_keys`), so a step-clock run driven with
the simulator's cycle keys plays what the simulator plays.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from collections import defaultdict
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from arli import mdp, schedule
from arli.agents import dsrl, sac
from arli.config import ConfigError
from arli.envs.base import Env, env_programs
from arli.mdp import ActMode, RolloutSpec
from arli.policies import rtc
from arli.policies.protocol import BasePolicy

STAGES = ("encode", "pi_rl", "denoise")


@dataclasses.dataclass(frozen=True)
class Played:
    """What was executed at one tick and where it came from."""

    t: int
    """Absolute step of the episode."""
    action: np.ndarray
    """The executed action `[A]`."""
    source: schedule.Source
    """What the schedule says plays at t."""
    how: str
    """`committed` (as scheduled), `fallback` (the newest chunk's remainder: the scheduled chunk is
    late) or `hold` (late and nothing left to play)."""


def make_pi_rl(spec: RolloutSpec, act_mode: ActMode, action_dim: int, noise_dim: int | None = None
               ) -> tuple[Callable, Callable | None]:
    """Jitted `pi(agent, s_rl, key) -> w` for an act mode (the simulator's `choose_w`), and for
    residual RL (whose chunks come from the base policy's own noise) the per-step
    `edit(agent, x, key) -> a_res` on x = (s_t, a_t) (the simulator's `residual_edit`). `noise_dim`:
    one step of the base policy's noise, where it is not `action_dim` (a VLA's padded noise)."""
    if act_mode not in mdp.ACT_MODES:
        raise ConfigError(f"act_mode must be one of {'|'.join(mdp.ACT_MODES)}, got {act_mode!r}")
    N = noise_dim or action_dim
    if not spec.residual:
        return jax.jit(lambda agent, s_rl, key: mdp.choose_w(spec, agent, act_mode, s_rl, N, key)), None
    b_w = spec.b_w
    decide = jax.jit(lambda agent, s_rl, key: mdp.choose_w(spec, agent, "base", s_rl, N, key))
    edit = jax.jit(lambda agent, x, key: mdp.residual_edit(agent, act_mode, x, key, action_dim,
                                                           agent.config.b_w if agent is not None else b_w))
    return decide, edit


class Engine:
    """One episode of asynchronous chunked execution: chunks, commitments, decisions (module docstring).

    Thread-safe: the wall clock's control loop (`action`) and inference worker (`prepare`,
    `commit`) share it; the numerics (`encode`, `choose_w`, `denoise`) run outside the lock.
    """

    def __init__(self, spec: RolloutSpec, backend: BasePolicy, agent: sac.SACAgent | None = None,
                 act_mode: ActMode = "base", rtc_scale: float = 1.0):
        m = backend.metadata
        if m.H != spec.timing.H or len(m.noise_shape) != 2 or m.noise_shape[0] != m.H:
            raise ConfigError(
                f"base policy has H={m.H}, noise {m.noise_shape} but the rollout spec has H={spec.timing.H}; "
                f"set --timing.H {m.H}"
            )
        if spec.residual and m.noise_shape[1] != m.action_dim:
            raise ConfigError(f"residual RL edits the base policy's actions; this base's noise {m.noise_shape} is not "
                              f"its chunk ({m.H}, {m.action_dim}), so its own noise cannot be drawn here; use a noise-space method")
        if act_mode in ("policy", "mean") and agent is None:
            raise ConfigError(f"act_mode={act_mode!r} needs a trained agent; use 'base' or 'warmup' without one")
        self.spec, self.timing, self.backend, self.agent = spec, spec.timing, backend, agent
        self.A, self.N = m.action_dim, m.noise_shape[1]
        self.w_dim = spec.w_dim(self.A, self.N)
        """Size of pi_rl's output: its noise latent (or a residual edit)."""
        self.act_mode = act_mode
        self._pis = {act_mode: make_pi_rl(spec, act_mode, self.A, self.N)}
        self._pi, self._edit = self._pis[act_mode]
        self._rl_state = jax.jit(functools.partial(mdp.rl_state, spec))
        self._residual_state = jax.jit(functools.partial(mdp.residual_state, spec))
        self._chunk_noise = jax.jit(lambda w: dsrl.to_chunk_noise(w, spec.noise, spec.timing.H, self.N))
        T = self.timing
        self._prefix = None
        if spec.rtc is not None:
            self._prefix = np.asarray(rtc.prefix_weights(T.H, T.d, T.e, spec.rtc.schedule, spec.rtc.end), np.float32)
            self._prefix = self._prefix * np.float32(rtc_scale)
        self.latency_ms: dict[str, list[float]] = defaultdict(list)
        self.counts = {"deadline_misses": 0, "fallback_ticks": 0, "hold_ticks": 0, "refused_chunks": 0}  # all episodes
        self.episode = -1
        self._lock = threading.RLock()
        self.start_episode(np.zeros(self.A, np.float32))

    def set_policy(self, agent: sac.SACAgent | None, act_mode: ActMode) -> None:
        """Swap pi_rl's parameters and act mode between decisions (an online actor after a sync);
        each act mode's program is built once."""
        if act_mode in ("policy", "mean") and agent is None:
            raise ConfigError(f"act_mode={act_mode!r} needs a trained agent; use 'base' or 'warmup' without one")
        if act_mode not in self._pis:
            self._pis[act_mode] = make_pi_rl(self.spec, act_mode, self.A, self.N)
        self.agent, self.act_mode = agent, act_mode
        self._pi, self._edit = self._pis[act_mode]

    # ---- episode state ---------------------------------------------------------------------
    def start_episode(self, hold: np.ndarray) -> None:
        """A new episode at step 0: commit what plays before the first chunk (the hold, if any)."""
        with self._lock:
            self.episode += 1
            self.chunks: dict[int, np.ndarray] = {}
            self.committed: dict[int, np.ndarray] = {}
            self.misses: set[int] = set()
            self.played_to = -1  # the last step whose action was handed out
            hold = np.asarray(hold, np.float32)
            for t in schedule.intermediate_steps(self.timing, 0):
                self._commit_step(t, hold)

    def _commit_step(self, t: int, hold: np.ndarray) -> None:
        src = schedule.source_at(self.timing, t)
        if t in self.committed or t <= self.played_to:
            return  # what is committed stays committed; the past is not rewritten
        if src.kind == "hold":
            self.committed[t] = hold
        elif src.chunk in self.chunks:
            self.committed[t] = self.chunks[src.chunk][src.index]

    def commit(self, j: int, chunk: np.ndarray, hold: np.ndarray, episode: int | None = None) -> bool:
        """Chunk j is decided: commit the steps from its first executed one through the next chunk's
        intermediate steps (holds are taken at this moment). Steps already played are left alone; a
        chunk of another `episode` than the current one is dropped (returns False), and so is a chunk
        holding NaN or inf, whatever the backend (counted as `refused_chunks`: what is committed
        plays, then the hold)."""
        chunk = np.asarray(chunk, np.float32)
        assert chunk.shape == (self.timing.H, self.A), chunk.shape
        if not np.isfinite(chunk).all():
            with self._lock:
                self.counts["refused_chunks"] += 1
            return False
        with self._lock:
            if episode is not None and episode != self.episode:
                return False
            self.chunks[j] = chunk
            stop = schedule.intermediate_steps(self.timing, j + 1).stop
            hold = np.asarray(hold, np.float32)
            for t in range(schedule.chunk_ready_step(self.timing, j), stop):
                self._commit_step(t, hold)
            return True

    def _fallback(self, t: int, hold: np.ndarray) -> tuple[np.ndarray, str]:
        """An uncommitted step: the newest chunk's action for absolute step t if it reaches that far,
        else the hold action."""
        for c in sorted(self.chunks, reverse=True):
            i = t - schedule.chunk_step(self.timing, c, 0)
            if 0 <= i < self.timing.H:
                return self.chunks[c][i], "fallback"
        return np.asarray(hold, np.float32), "hold"

    def action(self, t: int, hold: np.ndarray) -> Played:
        """The action of tick t: what is committed, else (a late chunk) the fallback; the miss is
        counted once per late chunk."""
        src = schedule.source_at(self.timing, t)
        with self._lock:
            if t in self.committed:
                a, how = self.committed[t], "committed"
            else:
                a, how = self._fallback(t, hold)
                if src.kind == "chunk" and src.chunk not in self.misses:
                    self.misses.add(src.chunk)
                    self.counts["deadline_misses"] += 1
                self.counts["fallback_ticks" if how == "fallback" else "hold_ticks"] += 1
                self.committed[t] = a
            self.played_to = max(self.played_to, t)
            return Played(t, a, src, how)

    def prepare(self, j: int, hold: np.ndarray) -> tuple[np.ndarray, rtc.Guidance | None]:
        """At chunk j's inference: its intermediate actions `[d, A]` (zeros where none exist, as before
        a zero-latency first chunk) and its RTC guidance. Intermediate steps left uncommitted by a
        late chunk are committed now to their fallback, so s_rl says what will really play."""
        T = self.timing
        with self._lock:
            inter = np.zeros((T.d, self.A), np.float32)
            for k, t in enumerate(schedule.intermediate_steps(T, j)):
                if t not in self.committed:
                    self.committed[t] = self._fallback(t, hold)[0]
                inter[k] = self.committed[t]
            if self._prefix is None:
                return inter, None
            target = np.zeros((T.H, self.A), np.float32)
            valid = np.zeros(T.H, np.float32)
            for i, src in enumerate(schedule.rtc_target(T, j)):
                t = schedule.chunk_step(T, j, i)
                if src is None:
                    continue
                if t in self.committed:
                    target[i], valid[i] = self.committed[t], 1.0
                elif src.kind == "chunk" and src.chunk in self.chunks:
                    target[i], valid[i] = self.chunks[src.chunk][src.index], 1.0
            return inter, rtc.Guidance(target=target, weights=self._prefix * valid, beta=self.spec.rtc.beta)

    # ---- numerics (outside the lock) -------------------------------------------------------
    def _timed(self, stage: str, fn, *args):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        self.latency_ms[stage].append((time.perf_counter() - t0) * 1000.0)
        return out

    def encode(self, obs: Any) -> Any:
        """Backbone context of `s_{S_j}` (timed as `encode`)."""
        return self._timed("encode", self.backend.encode, obs)

    def rl_state(self, obs_b: Any, intermediate: np.ndarray, obs_rl: Any) -> jax.Array:
        """s_rl = (s_{S_j}, a_{S_j:S_j+d}, s_rl_obs) in the spec's variant (the simulator's function)."""
        return self._rl_state(jnp.asarray(obs_b), jnp.asarray(intermediate), jnp.asarray(obs_rl))

    def choose_w(self, s_rl: jax.Array, key: jax.Array) -> jax.Array:
        """pi_rl's noise w `[w_dim]` (timed as `pi_rl`)."""
        return self._timed("pi_rl", self._pi, self.agent, s_rl, key)

    def residual_input(self, obs: Any, base_action: np.ndarray) -> jax.Array:
        """Residual RL's x = (s_t, a_t) (the simulator's `residual_state`)."""
        return self._residual_state(jnp.asarray(obs), jnp.asarray(base_action, jnp.float32))

    def residual(self, x: jax.Array, key: jax.Array) -> np.ndarray:
        """Residual RL's edit a_res `[A]` of one step (timed as `pi_rl`)."""
        return np.asarray(self._timed("pi_rl", self._edit, self.agent, x, key), np.float32)

    def denoise(self, context: Any, w: jax.Array, guidance: rtc.Guidance | None) -> np.ndarray:
        """The chunk `[H, A]` from w (expanded to the policy's `[H, N]` noise), RTC-guided if given (timed as `denoise`)."""
        noise = np.asarray(self._chunk_noise(jnp.asarray(w)), np.float32)
        return self._timed("denoise", self.backend.denoise, context, noise, guidance)


@dataclasses.dataclass
class CycleOut:
    """What one step-clock cycle produced."""

    transition: dict | list[dict] | None
    """The latent transition (s_rl, w, r, mask, discount, s_rl'), or None if the episode ended
    before its decision; residual RL: the list of its steps' transitions."""
    executed: list[Played]
    """Every tick of the cycle (the prologue's included)."""
    episode_over: bool
    """The episode ended in this cycle (the env was reset)."""
    success: bool
    """The task was solved in this cycle."""


class StepClock:
    """The engine against an arli `Env`, one tick per env step (module docstring). Each `cycle(key)`
    runs from one decision to the next with the simulator's key protocol."""

    def __init__(self, env: Env, engine: Engine, key: jax.Array, on_step: Callable[[Any], None] | None = None):
        self.env, self.engine, self.T = env, engine, engine.timing
        self._step, self._reset, self._hold = env_programs(env)
        self._view = getattr(env, "view", None)
        self.on_step = on_step
        """Called with the env state after the reset and after every step (e.g. to draw a video)."""
        self._new_episode(key)

    def _new_episode(self, key: jax.Array) -> None:
        self.state, obs = self._reset(key)
        self.t, self.j = 0, 0  # episode step; next decision
        self.obs: dict[int, Any] = {0: obs}  # s_t of the steps observed so far
        self.views: dict[int, Any] = {}  # what the policies saw of them (a host env renders only these)
        self.contexts: dict[int, Any] = {}
        self.engine.start_episode(np.asarray(self._hold(self.state)))
        if self.on_step is not None:
            self.on_step(self.state)

    def seen(self, t: int) -> Any:
        """The policies' input for step t's observation: the observation itself, or for an env with
        `view(obs)` (an image env that renders on demand) that vector, made once."""
        if self._view is None:
            return self.obs[t]
        if t not in self.views:
            self.views[t] = self._view(self.obs[t])
        return self.views[t]

    def _tick(self, key: jax.Array, residual: bool = False) -> tuple[Played, dict]:
        """Encode if the schedule says the backbone starts now, then execute tick t; with `residual`
        (residual RL's steps after a decision) pi_rl edits the base action a_t first, with the first
        half of the step's key, and the env steps with the second (the simulator's protocol)."""
        T, t = self.T, self.t
        nxt = len(self.contexts)
        if schedule.backbone_obs_step(T, nxt) == t:
            self.contexts[nxt] = self.engine.encode(self.seen(t))
        played = self.engine.action(t, np.asarray(self._hold(self.state)))
        assert played.how == "committed", f"step clock: step {t} has nothing committed ({played.source})"
        extra = {}
        if residual:
            k_act, key = jax.random.split(key)
            x = self.engine.residual_input(self.seen(t), played.action)
            a_res = self.engine.residual(x, k_act)
            extra = dict(x=x, a_res=a_res)
            played = dataclasses.replace(played, action=played.action + a_res)
        self.state, obs, r, done, info = self._step(self.state, jnp.asarray(played.action), key)
        self.t += 1
        self.obs[self.t] = obs
        if self.on_step is not None:
            self.on_step(self.state)
        return played, dict(reward=r, done=bool(done), success=bool(info["success"]), truncated=bool(info["truncated"]), **extra)

    def _residual_transition(self, out: dict) -> dict:
        """Residual RL's transition of the step just played: ((s_t, a_t), a_res, r, mask, gamma,
        (s_{t+1}, a_{t+1})), a_{t+1} the base action committed for the next step."""
        eng = self.engine
        terminal = out["done"] and not out["truncated"]
        a_next = eng.committed.get(self.t, np.zeros(eng.A, np.float32))
        reward = mdp.residual_reward(eng.spec, out["success"], terminal)
        return mdp.make_transition(obs=np.asarray(out["x"]), actions=out["a_res"], rewards=np.float32(reward),
                                   masks=np.float32(0.0 if terminal else 1.0), discounts=np.float32(self.spec_gamma),
                                   next_obs=np.asarray(eng.residual_input(self.seen(self.t), a_next)))

    def _s_rl(self, j: int, hold: np.ndarray) -> jax.Array:
        """Chunk j's RL state at the episode's current step (s_{t-d} is the last one seen if the
        episode ended before chunk j's backbone step)."""
        b = schedule.backbone_obs_step(self.T, j)
        inter, _ = self.engine.prepare(j, hold)
        return self.engine.rl_state(self.seen(b if b in self.obs else self.t), inter, self.seen(self.t))

    def cycle(self, key: jax.Array) -> CycleOut:
        """One decision cycle (with the prologue first at an episode start)."""
        T, eng = self.T, self.engine
        d0 = schedule.decision_step(T, self.j)
        pro_keys, k_w, step_keys, k_reset = mdp.cycle_keys(key, d0 - self.t if self.j == 0 else 0, T.cycle_length)
        executed, ended = [], False
        k = 0
        while self.j == 0 and self.t < d0:  # the prologue: committed holds before the first decision
            played, out = self._tick(pro_keys[k])
            executed.append(played)
            k += 1
            if out["done"]:
                self._new_episode(k_reset)
                return CycleOut(None, executed, True, out["success"])
        j = self.j
        if schedule.backbone_obs_step(T, j) == self.t and j not in self.contexts:
            self.contexts[j] = eng.encode(self.seen(self.t))
        assert schedule.rl_obs_step(T, j) == self.t, (j, self.t)
        hold = np.asarray(self._hold(self.state))
        inter, guidance = eng.prepare(j, hold)
        s_rl = eng.rl_state(self.seen(schedule.backbone_obs_step(T, j)), inter, self.seen(self.t))
        w = eng.choose_w(s_rl, k_w)
        eng.commit(j, eng.denoise(self.contexts[j], w, guidance), hold)
        self.j += 1
        stop = schedule.decision_step(T, j + 1)
        steps = stop - self.t
        rewards, success, truncated, per_step = [], False, False, []
        for k in range(steps):
            played, out = self._tick(step_keys[k], residual=eng.spec.residual)
            if eng.spec.residual:
                per_step.append(self._residual_transition(out))
            executed.append(played)
            rewards.append(out["reward"])
            success |= out["success"]
            truncated |= out["truncated"]
            if out["done"]:
                ended = True
                break
        if eng.spec.residual:
            trans = per_step
        else:
            s_rl_next = self._s_rl(j + 1, hold)  # frozen final observation where the episode ended
            discount = np.float32(self.spec_gamma ** steps)
            reward, mask = mdp.latent_reward(eng.spec, discount, success, ended, truncated,
                                             np.sum(np.asarray(rewards, np.float32), dtype=np.float32), xp=np)
            trans = mdp.make_transition(obs=np.asarray(s_rl), actions=np.asarray(w), rewards=np.float32(reward),
                                        masks=np.float32(mask), discounts=discount, next_obs=np.asarray(s_rl_next))
        if ended:
            self._new_episode(k_reset)
        return CycleOut(trans, executed, ended, success)

    @property
    def spec_gamma(self) -> float:
        return self.engine.spec.gamma


def cycles(env: Env, engine: Engine, key: jax.Array, on_step: Callable[[Any], None] | None = None):
    """Endless decision cycles of one step clock over `env`, episodes reset as they end: yields each
    cycle's `CycleOut`. The first episode starts from `fold_in(key, 0)` and cycle i (from 1) uses
    `fold_in(key, i)` (held-out episodes and videos: keys no training or evaluation uses)."""
    clock = StepClock(env, engine, jax.random.fold_in(key, 0), on_step=on_step)
    i = 0
    while True:
        i += 1
        yield clock.cycle(jax.random.fold_in(key, i))
