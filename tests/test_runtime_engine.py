"""The host engine's step clock reproduces the jitted simulator (docs/design.md section 5): same keys,
same executed actions, same latent transitions, on TraceEnv and on a Kinetix level."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx, struct

from arli import presets, schedule, train
from arli.agents import sac
from arli.agents.dsrl import NoiseConfig
from arli.config import ConfigError, Timing
from arli.envs import registry
from arli.envs.base import Env, Wrapper
from arli.policies import flow
from arli import mdp
from arli.policies.rtc import RTCConfig
from arli.drivers import simulate as sim
from arli.drivers import host as E
from arli.policies.protocol import FlowBackend
from conftest import TraceEnv, identity_policy


@struct.dataclass
class LogState:
    inner: Any
    log: jax.Array  # [n, A] commanded actions of the episode, NaN where none yet
    t: jax.Array


@dataclasses.dataclass(frozen=True)
class Logged(Wrapper):
    """Records every commanded action of an episode in its state (read back from the simulator)."""

    env: Env
    n: int = 64

    def reset(self, key):
        s, o = self.env.reset(key)
        return LogState(s, jnp.full((self.n, self.env.action_dim), jnp.nan), jnp.int32(0)), o

    def step(self, s, action, key):
        inner, o, r, done, info = self.env.step(s.inner, action, key)
        return LogState(inner, s.log.at[s.t].set(action), s.t + 1), o, r, done, info

    def hold_action(self, s):
        return self.env.hold_action(s.inner)


@functools.lru_cache(maxsize=None)
def _cycle_program(env, spec, act_mode):
    """run_cycle jitted once per (env, spec, act mode); the RTC scale is an argument."""
    return jax.jit(lambda p, a, c, k, scale, r: sim.run_cycle(env, spec, p, a, act_mode, c, k, auto_reset=r, rtc_scale=scale),
                   static_argnums=5)


def compare(env, spec, policy, n_cycles, *, sim_spec=None, rtc_scale=1.0, agent=None, act_mode="warmup", tol=1e-5):
    """Run `n_cycles` through run_cycle and the step clock with the same keys; assert equal
    transitions, validity, episode ends and executed actions. Returns the step clock's outputs."""
    sim_spec = spec if sim_spec is None else sim_spec
    k0 = jax.random.PRNGKey(0)
    carry = sim.init_carry(env, sim_spec, k0)
    cyc = _cycle_program(env, sim_spec, act_mode)
    clock = E.StepClock(env, E.Engine(spec, FlowBackend(policy), agent, act_mode), k0)
    keys = jax.random.split(jax.random.PRNGKey(7), n_cycles)
    episode, outs = [], []
    for c in range(n_cycles):
        before = carry
        carry, tr, valid, stats = cyc(policy, agent, carry, keys[c], rtc_scale, True)
        if bool(stats["episodes"]):  # reset: this episode so far is in the cycle's env state without the auto-reset
            log = np.asarray(cyc(policy, agent, before, keys[c], rtc_scale, False)[0].env_state.log)
        else:  # not reset (run_cycle's carry is then the same with or without it): the one the simulator goes on with
            log = np.asarray(carry.env_state.log)
        out = clock.cycle(keys[c])
        outs.append(out)
        assert (out.transition is not None) == bool(valid), f"cycle {c}: the simulator's transition valid={bool(valid)}"
        if out.transition is not None:
            for k, v in tr.items():
                np.testing.assert_allclose(out.transition[k], np.asarray(v), rtol=tol, atol=tol, err_msg=f"cycle {c}: {k}")
        episode += [p.action for p in out.executed]
        n = int(np.sum(~np.isnan(log[:, 0])))
        assert n == len(episode), f"cycle {c}: the simulator executed {n} steps of this episode, the engine {len(episode)}"
        np.testing.assert_allclose(np.asarray(episode).reshape(n, -1), log[:n], rtol=tol, atol=tol, err_msg=f"cycle {c}")
        assert out.episode_over == bool(stats["episodes"]), f"cycle {c}: episode end"
        if out.episode_over:
            episode = []
    return outs


def small_policy(obs_dim, action_dim, H, seed=1):
    cfg = flow.FlowPolicyConfig(obs_dim=obs_dim, action_dim=action_dim, H=H, hidden=16, depth=1, context_dim=4)
    return flow.FlowPolicy(cfg, rngs=nnx.Rngs(seed))


TIMEOUT, SUCCESS, FAIL_EARLY = TraceEnv(max_steps=17), TraceEnv(max_steps=30, success_step=9), TraceEnv(max_steps=30, fail_step=2)
CASES = [  # (timing, env, noise): every timing crosses an episode boundary; FAIL_EARLY ends in the hold prologue
    (Timing(8, 4, 4, 1), TIMEOUT, "full"), (Timing(8, 4, 4, 1), FAIL_EARLY, "repeated"), (Timing(8, 4, 2, 1), SUCCESS, "full"),
    (Timing(8, 4, 3, 0), FAIL_EARLY, "full"), (Timing(8, 4, 4, 4), SUCCESS, "repeated"),
    (Timing(8, 4, 4, 1, mode="sync"), SUCCESS, "full"), (Timing(8, 3, 2, 1, mode="sync"), FAIL_EARLY, "full"),
    (Timing(8, 4, 2, 1, first_chunk="zero_latency"), SUCCESS, "full"),
    (Timing(8, 4, 4, 1, first_chunk="zero_latency"), TIMEOUT, "repeated"),
]


@pytest.mark.parametrize("timing,env,noise", CASES, ids=lambda x: str(x) if isinstance(x, Timing) else None)
def test_step_clock_matches_simulator_on_trace_env(timing, env, noise):
    """Same keys, same transitions and executed actions, with RTC on and off (async), across a
    time-out, a success mid-cycle or a failure inside the hold prologue."""
    policy = small_policy(1, 2, timing.H)
    spec = mdp.RolloutSpec(timing=timing, noise=NoiseConfig(noise), gamma=0.9)
    variants = [(spec, spec, 1.0)]
    if timing.mode == "async":  # one simulator program with RTC: guided (scale 1) and plain (scale 0)
        guided = dataclasses.replace(spec, rtc=RTCConfig())
        variants = [(guided, guided, 1.0), (spec, guided, 0.0)]
    for engine_spec, sim_spec, scale in variants:
        outs = compare(env, engine_spec, policy, 10, sim_spec=sim_spec, rtc_scale=scale)
        assert any(o.episode_over for o in outs), "the run should cross an episode boundary"
        if env is FAIL_EARLY and timing.first_chunk == "hold" and timing.rl_offset >= 2:
            assert any(o.transition is None for o in outs), "an episode that ends in the prologue has no transition"


def test_step_clock_matches_simulator_with_a_sac_agent_and_summed_reward():
    """pi_rl sampling from a (random) SAC agent, reward summed over the chunk, rl_state 'actions'."""
    timing = Timing(8, 4, 3, 1)
    env = TraceEnv(max_steps=25, success_step=14)
    spec = mdp.RolloutSpec(timing=timing, rl_state="actions", rtc=RTCConfig(), reward="sum")
    agent = sac.create(jax.random.PRNGKey(3), sac.SACConfig(hidden=16, depth=1, num_critics=2), spec.rl_state_dim(1, 2),
                       spec.w_dim(2))
    outs = compare(env, spec, small_policy(1, 2, 8), 8, agent=agent, act_mode="policy")
    assert sum(float(o.transition["rewards"]) for o in outs if o.transition) > 0  # the success reward is counted


class RecordingBackend(FlowBackend):
    """The flow backend, keeping every chunk its `denoise` returned (in call order)."""

    def __init__(self, policy):
        super().__init__(policy)
        self.chunks: list[np.ndarray] = []

    def denoise(self, context, w, guidance=None):
        chunk = super().denoise(context, w, guidance)
        self.chunks.append(np.array(chunk))
        return chunk


def test_step_clock_plays_what_the_schedule_says():
    """Each tick's source is `schedule.source_at`, with the hold prologue and A_j[d : d+e] in steady
    state, and the action played is that source's value: the hold, or entry `index` of the chunk
    `denoise` returned for decision `chunk`."""
    timing = Timing(8, 4, 4, 1)
    env = TraceEnv(max_steps=40)
    backend = RecordingBackend(identity_policy(1, 2, 8))
    spec = mdp.RolloutSpec(timing=timing, noise=NoiseConfig("full"))  # full noise: every chunk entry differs
    clock = E.StepClock(env, E.Engine(spec, backend), jax.random.PRNGKey(0))
    played = [p for k in range(4) for p in clock.cycle(jax.random.PRNGKey(k)).executed]
    assert [str(p.source) for p in played] == schedule.table(timing, len(played))
    assert [str(p.source) for p in played[:9]] == ["hold"] * 4 + ["A0[4]", "A0[5]", "A0[6]", "A0[7]", "A1[4]"]
    assert all(p.how == "committed" for p in played)
    # one episode (40 steps), one denoise per decision: chunk j is the j-th chunk returned
    chunks = backend.chunks
    assert len(chunks) == 4 and all(np.all(np.abs(c) < 5) for c in chunks)  # none equals the hold (-5)
    assert len({row.tobytes() for c in chunks for row in c}) == 4 * 8  # distinct entries: a wrong chunk or index shows
    for p in played:
        src = p.source
        want = np.full(2, -5.0, np.float32) if src.kind == "hold" else chunks[src.chunk][src.index]
        np.testing.assert_array_equal(p.action, want, err_msg=f"step {p.t}: expected {src}")
    # what the env executed is what was played
    log = np.asarray(clock.state.log)
    np.testing.assert_array_equal(log[: len(played)], np.stack([p.action for p in played]))


def test_engine_refuses_what_it_cannot_run():
    be = FlowBackend(identity_policy(1, 2, 8))
    with pytest.raises(ConfigError, match="H=8"):
        E.Engine(mdp.RolloutSpec(timing=Timing(16, 8, 4, 1)), be)
    with pytest.raises(ConfigError, match="trained agent"):
        E.Engine(mdp.RolloutSpec(), be, act_mode="policy")


@pytest.mark.slow
def test_step_clock_matches_simulator_on_kinetix_with_the_shipped_policy():
    """kinetix/l/mjc_swimmer with the env's action noise 0.1 (per-step keys matter), the shipped base
    policy, ARLI's full s_rl; hold and zero-latency first chunk, with and without RTC."""
    cfg = dataclasses.replace(presets.get_preset("paper_kinetix"), method="arli_rtc")
    base = registry.make_env(cfg.env, cfg.env_action_noise)
    env = Logged(base, n=64)
    policy, meta = train.load_base_policy(cfg, base)
    spec = train.rollout_spec(cfg, meta)
    assert spec.rtc is not None and spec.rl_state == "full"
    # each first-chunk rule once, one with RTC and one without (every pairing runs on TraceEnv above)
    compare(env, spec, policy, 4, tol=1e-4)
    zero = dataclasses.replace(spec, timing=dataclasses.replace(spec.timing, first_chunk="zero_latency"))
    compare(env, dataclasses.replace(zero, rtc=None), policy, 4, sim_spec=zero, rtc_scale=0.0, tol=1e-4)
