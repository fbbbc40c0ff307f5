"""Wall-clock execution: the host engine under a real clock against a robot (docs/design.md section 7).

Two threads share one `Engine`:

- the control loop ticks at a fixed rate (50 Hz default; 60 and others supported): it reads the
  robot's latest observation `s_t`, plays the engine's action for tick t (what is committed, else the
  newest chunk's remainder by absolute time, else the hold action: a late chunk never stalls the
  robot) and signals the tick;
- the inference worker waits for the tick at which `arli.schedule` starts chunk j's backbone
  (`backbone_obs_step`), encodes `s_{S_j}`, waits for `rl_obs_step` (the last moment that still
  meets the deadline: `d_rl` ticks before the chunk is played), calls pi_rl on the freshest
  observation, denoises (RTC-guided when enabled) and commits the chunk. A worker that falls behind
  skips to the newest chunk whose backbone should already have started; every chunk not ready at
  its first tick is a deadline miss.

Nothing non-finite reaches the robot: a chunk with NaN or inf is refused (never committed; what is
committed plays, then the hold) and counted, and any non-finite action at the robot is replaced by
the hold and counted. A policy server that drops is reported on stderr; the robot holds while the
worker reconnects with backoff, and the outage is in the report.

`d` and `d_rl` are measured, not assumed (`calibrate`): after a warm-up that compiles every program,
the worker runs the stages, with the pi_rl network that will act, while the control loop ticks, and
counts the control ticks each consumes (a result that arrives after tick k was played is first used
at tick k + 1). `d_rl` is a percentile of the ticks pi_rl + denoise consume plus a margin, `d` the
same for encode + pi_rl + denoise.

The report (`run(...)`) holds tick jitter, deadline misses, per-stage latency percentiles, the
delays used, the ticks consumed, and the largest action change between consecutive ticks at chunk
boundaries versus within a chunk. A zero-latency first chunk does not exist on a real clock: the
wall clock runs `first_chunk="hold"`.
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
import math
import sys
import threading
import time
from typing import Any, Callable

import jax
import numpy as np

from arli import mdp, schedule
from arli.agents import sac
from arli.config import ConfigError, Timing
from arli.drivers.host import STAGES, Engine
from arli.policies.protocol import BackendError, BasePolicy
from arli.runtime.robot import Observation, Robot


COUNTERS = ("robot/steps", "robot/stale_steps", "robot/dropped_commands", "robot/overruns")


@dataclasses.dataclass(frozen=True)
class RealtimeConfig:
    """How the wall-clock runtime runs and measures its delays."""

    rate_hz: float = 50.0
    """Control rate in Hz (50 default, 60 supported)."""
    duration_s: float = 10.0
    """Wall-clock length of the run after calibration, in seconds."""
    d: int | None = None
    """Inference delay in control ticks; None measures it (`calibrate`). Set it to the d a trained
    pi_rl expects; a measurement above it is reported as a warning."""
    d_rl: int | None = None
    """Ticks between calling pi_rl and the chunk being played; None measures it."""
    calibration_calls: int = 100
    """Inference calls timed (after the warm-up) to derive d and d_rl (enough that the 99th
    percentile is not simply the largest of a few)."""
    warmup_calls: int = 3
    """Calls run at the wall clock before timing starts (first-call effects beyond compilation)."""
    percentile: float = 99.0
    """Percentile of the ticks consumed that d and d_rl cover."""
    margin_ticks: int = 1
    """Ticks added to the measured percentiles."""
    seed: int = 0
    """Seed of pi_rl's sampling keys."""
    switch_interval_ms: float = 1.0
    """Python's thread switch interval during the run (its default 5 ms delays the control loop
    whenever the worker holds the interpreter); restored afterwards."""
    spin_ms: float = 0.5
    """The control loop sleeps until this long before a tick, then waits on the clock (an OS
    sleep wakes up late by up to a scheduler slice when the machine is busy)."""

    def __post_init__(self):
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise ConfigError(f"rate_hz must be in [1, 1000], got {self.rate_hz}")
        if self.duration_s <= 0 or self.calibration_calls < 1 or self.margin_ticks < 0 or self.warmup_calls < 0:
            raise ConfigError("need duration_s > 0, calibration_calls >= 1, warmup_calls >= 0 and margin_ticks >= 0")
        if not 0 < self.percentile <= 100:
            raise ConfigError(f"percentile must be in (0, 100], got {self.percentile}")
        if (self.d is None) != (self.d_rl is None):
            raise ConfigError("set both d and d_rl, or neither (both measured)")

    @property
    def period_s(self) -> float:
        """Control period in seconds."""
        return 1.0 / self.rate_hz


def ticks_consumed(last_tick_at_start: int, last_tick_at_end: int) -> int:
    """Control ticks a computation consumes: started after tick k0 was played and finished after
    tick k1 was played, its result is first used at tick k1 + 1, so k1 + 1 - k0 ticks."""
    return last_tick_at_end + 1 - last_tick_at_start


def derive_delays(total_ticks, rl_ticks, percentile: float, margin: int) -> tuple[int, int]:
    """(d, d_rl) from the ticks consumed by encode + pi_rl + denoise and by pi_rl + denoise: each a
    percentile of what was observed plus `margin` ticks, d >= d_rl."""
    p = lambda x: int(np.percentile(np.asarray(x), percentile, method="higher"))
    d_rl = p(rl_ticks) + margin
    return max(d_rl, p(total_ticks) + margin), d_rl


def realtime_timing(base: Timing, d: int, d_rl: int, rate_hz: float) -> Timing:
    """The base timing with measured delays, or a ConfigError that says what to change."""
    if base.first_chunk != "hold":
        raise ConfigError("the wall clock has no zero-latency first chunk (a chunk takes real time); use first_chunk='hold'")
    try:
        return dataclasses.replace(base, d=d, d_rl=d_rl)
    except ConfigError as err:
        raise ConfigError(f"measured d={d}, d_rl={d_rl} at {rate_hz:g} Hz do not fit H={base.H}, e={base.e}: {err}. "
                          "Lower the control rate, raise e (and H), speed up inference or lower margin_ticks") from err


def percentiles(x, qs=(50, 95, 99)) -> dict[str, float]:
    """{"p50": ..., ...} of a sample (NaN when empty)."""
    a = np.asarray(x, float)
    return {f"p{q:g}": (float(np.percentile(a, q)) if a.size else float("nan")) for q in qs}


class TickClock:
    """The control loop's progress, which the worker waits on."""

    def __init__(self):
        self._cv = threading.Condition()
        self.g = -1  # ticks played in the run
        self.t = -1  # the episode step played last
        self.episode = 0
        self.stop = False

    def advance(self, episode: int, t: int) -> None:
        with self._cv:
            self.g, self.t, self.episode = self.g + 1, t, episode
            self._cv.notify_all()

    def halt(self) -> None:
        with self._cv:
            self.stop = True
            self._cv.notify_all()

    def wait_for(self, episode: int, t: int) -> int | None:
        """Wait until step t of `episode` was played; returns the step of that episode played last
        (read with the episode, at once), or None if the episode changed or the run stops."""
        with self._cv:
            while not self.stop and self.episode == episode and self.t < t:
                self._cv.wait(0.5)
            return self.t if not self.stop and self.episode == episode else None

    def wait_next(self) -> int:
        """Wait for the next tick; returns the run's tick count then."""
        with self._cv:
            g = self.g
            while not self.stop and self.g == g:
                self._cv.wait(0.5)
            return self.g


@dataclasses.dataclass(frozen=True)
class Hooks:
    """What a session adds to the wall-clock runtime (an online actor: `arli.runtime.online`); each
    is optional and called with the `Runtime`."""

    on_start: Callable[[Runtime], None] | None = None
    """Once the delays are known and the runtime exists, before the first episode starts (an online
    actor starts its learner and compiles pi_rl here)."""
    before_decision: Callable[[Runtime], None] | None = None
    """On the inference worker before each decision, never during one (an online actor takes the
    learner's newest pi_rl parameters here, setting `runtime.param_version`)."""
    on_episode: Callable[[Runtime, dict, Observation, bool], None] | None = None
    """On the control loop after an episode's transitions are built: `(runtime, episode, last
    observation, finished)`, `finished` False for the episode cut by the run's end (an online actor
    records it)."""


RECONNECT_BACKOFF_S = (0.25, 0.5, 1.0, 2.0, 4.0)
"""Waits between tries to reach a policy server that dropped (the last repeats)."""


class Runtime:
    """The control loop and the inference worker of one run (module docstring).

    Episode hand-over is safe by construction: every observation is stored under `(episode, step)`
    and never replaced, the worker reads the step it waited for together with its episode
    (`TickClock.wait_for`), and a chunk of an episode that has ended is dropped by the engine. So a
    worker that stalls across an episode's end finds its own episode's observations, or none, never
    another's.
    """

    def __init__(self, robot: Robot, engine: Engine, config: RealtimeConfig, hooks: Hooks = Hooks()):
        self.robot, self.engine, self.config, self.T = robot, engine, config, engine.timing
        self.hooks = hooks
        self._keep = self.T.H + self.T.d + 2 * self.T.cycle_length  # observations the worker may still ask for
        self.clock = TickClock()
        self.history: dict[tuple[int, int], np.ndarray] = {}  # (episode, step) -> observation
        self.rewards: dict[int, float] = {}  # the episode's summed env reward at each tick (control loop only)
        self.played: list[tuple[int, int, Any]] = []  # (episode, tick, Played)
        self.jitter_ms: list[float] = []
        self.act_ms: list[float] = []  # tick -> robot.act returned
        self.stale_obs = 0
        self.decisions: list[dict] = []
        self.skipped = 0
        self.blocked_actions = 0  # non-finite actions replaced by the hold at the robot
        self.outages: list[dict] = []  # the policy server lost and found again
        self.backend_errors: list[str] = []  # calls the backend answered with an error (their chunks lost)
        self.episodes: list[dict] = []
        self.worker_error: BaseException | None = None
        self._root = jax.random.PRNGKey(config.seed)
        self._n_decisions = 0
        self._lock = threading.Lock()
        self._t0 = time.perf_counter()
        self.calibration_obs: np.ndarray | None = None
        self.param_version = 0  # which pi_rl parameters decide (an online actor's `before_decision` hook sets it)

    # ---- inference worker ----------------------------------------------------------------------
    def _worker(self) -> None:
        try:
            self._work()
        except BaseException as err:  # the control loop holds the robot and the run reports it
            self.worker_error = err
            self.clock.halt()

    def _work(self) -> None:
        while not self.clock.stop:
            try:
                self._decide_until_stop()
            except ConnectionError as err:  # the policy server is gone: hold, reconnect, go on
                if not self._reconnect(err):
                    return

    def _reconnect(self, err: ConnectionError) -> bool:
        """After a lost connection to the policy server: say so, try again with backoff while the run
        lasts; True once reconnected (the outage recorded), False if the run ended first."""
        reconnect = getattr(self.engine.backend, "reconnect", None)
        if reconnect is None:
            raise err
        outage = {"lost_at_s": time.perf_counter() - self._t0, "error": str(err), "restored_at_s": None, "tries": 0}
        self.outages.append(outage)
        print(f"[arli runtime] {err}; the robot holds while reconnecting", file=sys.stderr, flush=True)
        for i in itertools.count():
            if self.clock.stop:
                return False
            time.sleep(RECONNECT_BACKOFF_S[min(i, len(RECONNECT_BACKOFF_S) - 1)])
            outage["tries"] += 1
            try:
                reconnect(timeout_s=1.0)
            except ConnectionError:
                continue
            outage["restored_at_s"] = time.perf_counter() - self._t0
            print(f"[arli runtime] reconnected after {outage['restored_at_s'] - outage['lost_at_s']:.1f} s",
                  file=sys.stderr, flush=True)
            return True

    def _decide_until_stop(self) -> None:
        T, eng, clock = self.T, self.engine, self.clock
        episode, j = -1, 0
        while not clock.stop:
            if self.hooks.before_decision is not None:
                self.hooks.before_decision(self)
            if clock.episode != episode:
                episode, j = clock.episode, 0
            t_now = clock.wait_for(episode, schedule.backbone_obs_step(T, j))
            if t_now is None:
                continue
            while schedule.backbone_obs_step(T, j + 1) <= t_now:  # behind: take the newest due chunk
                j, self.skipped = j + 1, self.skipped + 1
            s_b = schedule.backbone_obs_step(T, j)
            obs_b = self.history.get((episode, s_b))
            if obs_b is None:  # that episode is over
                continue
            try:
                ctx = eng.encode(obs_b)
                t_rl = clock.wait_for(episode, schedule.rl_obs_step(T, j))
                obs_rl = None if t_rl is None else self.history.get((episode, t_rl))
                if obs_rl is None:
                    continue
                self._decide(episode, j, s_b, obs_b, ctx, t_rl, obs_rl)
            except BackendError as err:  # this chunk is lost (what is committed plays, then the hold); go on
                self.backend_errors.append(f"chunk {j} of episode {episode}: {err}")
            j += 1

    def _decide(self, episode: int, j: int, s_b: int, obs_b, ctx, t_rl: int, obs_rl) -> None:
        """Chunk j's decision: s_rl from what is committed and the two observations, pi_rl's w, the
        expert's chunk, committed (unless refused) and recorded with everything its transition needs."""
        eng = self.engine
        inter, guidance = eng.prepare(j, self.robot.hold())
        s_rl = eng.rl_state(obs_b, inter, obs_rl)
        self._n_decisions += 1
        w = eng.choose_w(s_rl, jax.random.fold_in(self._root, self._n_decisions))
        chunk = eng.denoise(ctx, w, guidance)
        if eng.commit(j, chunk, self.robot.hold(), episode=episode):  # refused if non-finite
            ready = self.clock.t + 1
            with self._lock:
                self.decisions.append(dict(episode=episode, j=j, backbone_step=s_b, rl_step=t_rl, ready_step=ready,
                                           due_step=schedule.chunk_ready_step(self.T, j), s_rl=np.asarray(s_rl),
                                           w=np.asarray(w), obs_b=np.asarray(obs_b), intermediate=inter,
                                           obs_rl=np.asarray(obs_rl), param_version=self.param_version,
                                           latency_ms={s: eng.latency_ms[s][-1] for s in STAGES},
                                           wall_time=time.time()))

    # ---- control loop --------------------------------------------------------------------------
    def _new_episode(self, episode: int) -> Observation:
        o = self.robot.reset()
        self.engine.start_episode(self.robot.hold())
        self.rewards = {}
        for key in [k for k in self.history if k[0] < episode - 1]:  # keep the episode before for late readers
            del self.history[key]
        return o

    def _act(self, action: np.ndarray, target: float) -> None:
        """Send an action to the robot, the hold instead of anything non-finite."""
        if not np.isfinite(action).all():
            self.blocked_actions += 1
            action = self.robot.hold()
        self.robot.act(action)
        self.act_ms.append((time.perf_counter() - target) * 1000.0)

    def _control(self, origin: float, g_start: int, n_ticks: int, play_engine: bool = True) -> int:
        """Ticks `g_start .. g_start + n_ticks - 1` of the robot's clock (tick g at origin + g P);
        returns the next tick. Without `play_engine` the robot holds (calibration)."""
        P, spin = self.config.period_s, self.config.spin_ms / 1000.0
        t, episode, prev_step = 0, self.clock.episode, 0
        for g in range(g_start, g_start + n_ticks):
            target = origin + g * P
            delay = target - time.perf_counter() - spin
            if delay > 0:
                time.sleep(delay)
            while time.perf_counter() < target:
                pass
            self.jitter_ms.append((time.perf_counter() - target) * 1000.0)
            o = self.robot.observe()
            if self.worker_error is not None:  # no more chunks will come: hold until the end
                self._act(self.robot.hold(), target)
                continue
            if not play_engine:
                self._act(self.robot.hold(), target)
                self.calibration_obs = o.obs
                self.clock.advance(episode, 0)
                continue
            episode, t, prev_step = self._tick(episode, t, o, prev_step, target)
        if play_engine:
            self._close_episode(episode, self.robot.observe(), finished=False)
        return g_start + n_ticks

    def _tick(self, episode: int, t: int, o: Observation, prev_step: int, target: float) -> tuple[int, int, int]:
        """One control tick on observation `o`: close an ended episode and start the next, keep the
        observation, play the engine's action for step t and signal the tick; returns the episode,
        the next step and the robot's step."""
        if o.done:
            self._close_episode(episode, o)
            episode += 1
            o, t = self._new_episode(episode), 0
        if t > 0 and o.step != prev_step + 1:  # the robot did not step exactly once since the last tick
            self.stale_obs += 1
        self.history[(episode, t)], self.rewards[t] = o.obs, o.reward
        self.history.pop((episode, t - self._keep), None)
        played = self.engine.action(t, self.robot.hold())
        self._act(played.action, target)
        self.played.append((episode, t, played))
        self.clock.advance(episode, t)
        return episode, t + 1, o.step

    def run_lockstep(self, n_ticks: int) -> dict:
        """The control loop and the worker in this one thread, with no clock: every chunk's backbone
        runs at its `backbone_obs_step`, its decision right after tick `rl_obs_step` was played, and
        it is ready for the next tick (inference taking exactly its scheduled ticks). With a
        `LockstepRobot` the run is deterministic; the ticks, decisions and transitions are built by
        the same code as a wall-clock run's. Returns the report."""
        T, eng = self.T, self.engine
        self.clock.episode = eng.episode
        episode, t, prev_step, j, ctx = eng.episode, 0, 0, 0, None
        self._t0 = time.perf_counter()
        for _ in range(n_ticks):
            o = self.robot.observe()
            before = episode
            episode, t, prev_step = self._tick(episode, t, o, prev_step, time.perf_counter())
            if episode != before:
                j = 0
            played = t - 1
            if schedule.backbone_obs_step(T, j) == played:
                ctx = eng.encode(self.history[(episode, played)])
            if schedule.rl_obs_step(T, j) == played:
                s_b = schedule.backbone_obs_step(T, j)
                self._decide(episode, j, s_b, self.history[(episode, s_b)], ctx, played, self.history[(episode, played)])
                j += 1
        self._close_episode(episode, self.robot.observe(), finished=False)
        return self.report()



    def _close_episode(self, episode: int, last: Observation, finished: bool = True) -> None:
        """Latent transitions of an episode from its decisions (docs/design.md section 3): each decision to
        the next, discounted over the steps between them (more than a cycle where chunks were
        skipped), and the chunk in which the episode ended, whose s_rl' holds the final observation
        (as the simulator's frozen one)."""
        spec, T = self.engine.spec, self.T
        with self._lock:
            ds = [d for d in self.decisions if d["episode"] == episode]
        gained = lambda a, b: np.float32(self.rewards.get(b, last.reward) - self.rewards.get(a, 0.0))
        trans = []
        for a, b in zip(ds, ds[1:]):
            disc = np.float32(spec.gamma ** (b["rl_step"] - a["rl_step"]))
            r, m = mdp.latent_reward(spec, disc, False, False, False, gained(a["rl_step"], b["rl_step"]), xp=np)
            trans.append(mdp.make_transition(a["s_rl"], a["w"], np.float32(r), np.float32(m), disc, b["s_rl"]))
        if ds and finished:
            a = ds[-1]
            disc = np.float32(spec.gamma ** (schedule.decision_step(T, a["j"] + 1) - a["rl_step"]))
            inter, _ = self.engine.prepare(a["j"] + 1, self.robot.hold())
            obs_b = self.history.get((episode, schedule.backbone_obs_step(T, a["j"] + 1)), last.obs)
            s_next = np.asarray(self.engine.rl_state(obs_b, inter, last.obs))
            r, m = mdp.latent_reward(spec, disc, last.success, True, last.truncated, gained(a["rl_step"], None), xp=np)
            trans.append(mdp.make_transition(a["s_rl"], a["w"], np.float32(r), np.float32(m), disc, s_next))
        self.episodes.append(dict(episode=episode, steps=last.step, done=last.done, success=last.success, transitions=trans,
                                  num_transitions=len(trans), decisions=ds))
        if self.hooks.on_episode is not None:
            self.hooks.on_episode(self, self.episodes[-1], last, finished)

    # ---- phases --------------------------------------------------------------------------------
    def calibrate(self, calls: int, origin: float, g_start: int) -> tuple[dict[str, list[int]], int]:
        """Ticks consumed by encode + pi_rl + denoise and by pi_rl + denoise while the control loop
        ticks (the robot holding); returns them and the next tick."""
        eng, clock = self.engine, self.clock
        total, rl = [], []

        def stages(ctx):
            obs = self.calibration_obs
            inter, guidance = eng.prepare(0, self.robot.hold())
            return eng.denoise(ctx, eng.choose_w(eng.rl_state(obs, inter, obs), self._root), guidance)

        def measure():
            try:
                for _ in range(self.config.warmup_calls):
                    clock.wait_next()
                    stages(eng.encode(self.calibration_obs))
                eng.latency_ms.clear()
                for _ in range(calls):
                    k0 = clock.wait_next()
                    stages(eng.encode(self.calibration_obs))
                    total.append(ticks_consumed(k0, clock.g))
                    ctx = eng.encode(self.calibration_obs)
                    k0 = clock.wait_next()
                    stages(ctx)
                    rl.append(ticks_consumed(k0, clock.g))
            finally:
                clock.halt()

        self.calibration_obs = self.robot.observe().obs
        worker = threading.Thread(target=measure, name="arli-calibrate", daemon=True)
        worker.start()
        g = g_start
        while worker.is_alive():  # hold while measuring, a second at a time
            g = self._control(origin, g, max(1, int(self.config.rate_hz)), play_engine=False)
        worker.join()
        return {"total": total, "rl": rl}, g

    def run(self, origin: float, g_start: int, n_ticks: int) -> dict:
        """The control loop (this thread) and the worker for `n_ticks` ticks; returns the report
        (a failed worker raises a RuntimeError that carries the report as `.report`)."""
        self.clock.episode = self.engine.episode
        self._t0 = time.perf_counter()
        worker = threading.Thread(target=self._worker, name="arli-inference", daemon=True)
        worker.start()
        try:
            self._control(origin, g_start, n_ticks)
        finally:
            self.clock.halt()
            worker.join(timeout=10.0)
        if self.worker_error is not None:
            err = RuntimeError(f"the inference worker failed: {self.worker_error!r}")
            err.report = self.report()
            raise err from self.worker_error
        return self.report()

    # ---- report --------------------------------------------------------------------------------
    def action_jumps(self) -> dict[str, list[float]]:
        """max |a_t - a_{t-1}| for consecutive ticks of an episode: at a chunk boundary (the source
        chunk changes, or hold <-> chunk) or within one chunk."""
        out = {"boundary": [], "within_chunk": []}
        for (e0, t0, p0), (e1, t1, p1) in zip(self.played, self.played[1:]):
            if e0 != e1 or t1 != t0 + 1:
                continue
            jump = float(np.max(np.abs(p1.action - p0.action)))
            same = p0.source.kind == p1.source.kind == "chunk" and p0.source.chunk == p1.source.chunk and p0.how == p1.how
            out["within_chunk" if same else "boundary"].append(jump)
        return out

    def worst_tick(self) -> dict:
        """The latest tick of the run: its index, lateness and the episode step it played (0: the
        tick that also closed an episode and reset the robot)."""
        if not self.jitter_ms or len(self.played) != len(self.jitter_ms):
            return {}
        i = int(np.argmax(self.jitter_ms))
        return {"tick": i, "late_ms": float(self.jitter_ms[i]), "episode_step": int(self.played[i][1]),
                "ticks_over_one_period": int(np.sum(np.asarray(self.jitter_ms) > 1000.0 * self.config.period_s))}

    def report(self) -> dict:
        """The run's metrics (module docstring)."""
        eng, jit = self.engine, np.asarray(self.jitter_ms or [np.nan])
        late = [d for d in self.decisions if d["ready_step"] > d["due_step"]]
        jumps = self.action_jumps()
        return {
            "rate_hz": self.config.rate_hz,
            "steps": len(self.played),
            "episodes": len(self.episodes),
            "successes": sum(e["success"] for e in self.episodes),
            # wake-up lateness of each tick, and the tick -> robot.act latency (observe, engine, act)
            "jitter_ms": {"p50": float(np.percentile(jit, 50)), "p99": float(np.percentile(jit, 99)), "max": float(np.max(jit))},
            "act_latency_ms": percentiles(self.act_ms, (50, 99, 100)),
            "worst_tick": self.worst_tick(),
            # per chunk start the robot reached: nothing committed at its first tick (late or never decided)
            "deadline_misses": eng.counts["deadline_misses"],
            "fallback_ticks": eng.counts["fallback_ticks"],
            "hold_ticks": eng.counts["hold_ticks"],
            "chunks": len(self.decisions),
            # per decided chunk: ready after its due step (a different population from deadline_misses)
            "late_decisions": len(late),
            "skipped_chunks": self.skipped,
            "refused_chunks": eng.counts["refused_chunks"],
            "blocked_actions": self.blocked_actions,
            "server_outages": [dict(o) for o in self.outages],
            "backend_errors": len(self.backend_errors), "backend_error_examples": self.backend_errors[:3],
            "server_lost_at_end": bool(self.outages and self.outages[-1]["restored_at_s"] is None),
            "stale_observations": self.stale_obs,
            "latency_ms": {s: percentiles(eng.latency_ms.get(s, [])) for s in STAGES},
            "d": self.T.d,
            "d_rl": self.T.d_rl,
            "H": self.T.H,
            "e": self.T.e,
            "max_action_jump": {k: (max(v) if v else 0.0) for k, v in jumps.items()},
            "transitions": sum(e["num_transitions"] for e in self.episodes),
        }


def _warm(engine: Engine, obs: np.ndarray) -> None:
    """Run one whole decision on this engine's shapes (s_rl, pi_rl, the noise expansion, the
    backend's encode and denoise, guided when RTC is on), so that no first-call cost lands on the
    first chunk; the latencies are then forgotten."""
    inter, guidance = engine.prepare(0, np.zeros(engine.A, np.float32))
    s_rl = engine.rl_state(obs, inter, obs)
    engine.denoise(engine.encode(obs), engine.choose_w(s_rl, jax.random.PRNGKey(0)), guidance)
    engine.start_episode(np.zeros(engine.A, np.float32))  # prepare may have committed fallbacks
    engine.latency_ms.clear()


def run(robot: Robot, backend: BasePolicy, spec: mdp.RolloutSpec, config: RealtimeConfig = RealtimeConfig(),
        agent: sac.SACAgent | None = None, act_mode: mdp.ActMode = "base", hooks: Hooks = Hooks(),
        acting: sac.SACConfig | Callable[[mdp.RolloutSpec], sac.SACConfig] | None = None) -> tuple[dict, Runtime]:
    """Warm up, measure d and d_rl (unless given), then run at the wall clock for
    `config.duration_s`; returns the report (the calibration's ticks consumed and latencies under
    "calibration") and the runtime (played ticks, decisions, episodes with their transitions).
    `hooks` are what a session adds (`Hooks`; `on_start` runs once the runtime with the delays used
    exists, before the first episode starts). `acting` is the SAC config of a pi_rl that acts later
    (an online actor's, whose learner publishes it), or its function of the spec (an image env's
    pixel layout depends on the delays, `arli.loop.pixel_sac_config`): without an `agent`, the
    calibration then times a network of that architecture sampling its noise, not the `act_mode` it
    starts with."""
    if spec.residual:
        raise ConfigError("the wall-clock runtime runs noise-space methods (DSRL/ARLI): residual RL edits every "
                          "tick, which its control loop does not call pi_rl for; run residual RL on a step clock")
    backend.warmup(spec.rtc.beta if spec.rtc is not None else None)
    obs0 = robot.observe().obs
    probe = None
    if config.d is None:  # built and compiled before the robot's clock starts, so calibration starts on time
        probe_spec = dataclasses.replace(spec, timing=dataclasses.replace(spec.timing, d=spec.timing.d_rl))
        probe_agent, probe_mode = agent, act_mode
        if agent is None and acting is not None:  # time the network that will act
            m = backend.metadata
            conf = acting(probe_spec) if callable(acting) else acting
            probe_agent = sac.create(jax.random.PRNGKey(0), conf, probe_spec.rl_state_dim(int(np.size(obs0)), m.action_dim),
                                     probe_spec.w_dim(m.action_dim, m.noise_shape[-1]))
            probe_mode = "policy"
        probe = Engine(probe_spec, backend, probe_agent, probe_mode)
        _warm(probe, obs0)
    switch, threshold = sys.getswitchinterval(), gc.get_threshold()
    sys.setswitchinterval(config.switch_interval_ms / 1000.0)
    P = config.period_s
    origin = time.perf_counter() + 0.05
    robot.start(origin, P)
    g, calibration = 0, {}
    try:
        if probe is not None:
            ticks, g = Runtime(robot, probe, config).calibrate(config.calibration_calls, origin, g)
            d, d_rl = derive_delays(ticks["total"], ticks["rl"], config.percentile, config.margin_ticks)
            calibration = {"ticks_consumed": {k: percentiles(v, (50, 99, 100)) for k, v in ticks.items()},
                           "latency_ms": {s: percentiles(probe.latency_ms.get(s, [])) for s in STAGES},
                           "calls": len(ticks["total"]), "pi_rl": probe.act_mode}
        else:
            d, d_rl = config.d, config.d_rl
        engine = Engine(dataclasses.replace(spec, timing=realtime_timing(spec.timing, d, d_rl, config.rate_hz)),
                        backend, agent, act_mode)
        _warm(engine, obs0)
        rt = Runtime(robot, engine, config, hooks)
        if hooks.on_start is not None:
            hooks.on_start(rt)
        robot.reset()
        engine.start_episode(robot.hold())
        gc.collect()
        gc.freeze()  # what exists now (compiled programs, params) is never scanned again: shorter collector pauses
        gc.set_threshold(threshold[0], threshold[1], 2**30)  # no full collection (100s of ms) while the robot runs
        g = max(g, math.ceil((time.perf_counter() + 0.01 - origin) / P))
        before = robot.stats() if hasattr(robot, "stats") else {}
        out = rt.run(origin, g, int(round(config.duration_s * config.rate_hz)))
    finally:
        gc.set_threshold(*threshold)
        gc.unfreeze()
        robot.stop()
        sys.setswitchinterval(switch)
    out.update(duration_s=config.duration_s, calibration=calibration, margin_ticks=config.margin_ticks,
               percentile=config.percentile)
    if hasattr(robot, "stats"):  # counters over the run only
        out.update({k: (v - before.get(k, 0) if k in COUNTERS else v) for k, v in robot.stats().items()})
    return out, rt
