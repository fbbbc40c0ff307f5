"""The simulated asynchronous rollout executes exactly what arli.schedule says."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arli import schedule
from arli.agents.dsrl import NoiseConfig
from arli.config import ConfigError, Timing
from arli import mdp
from arli.policies import rtc
from arli.policies.rtc import RTCConfig
from arli.drivers import simulate as sim
from conftest import TraceEnv, identity_policy


def run_episode(env, spec, n_cycles, seed=0):
    policy = identity_policy(env.obs_dim, env.action_dim, spec.timing.H)
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(seed))
    cycle = jax.jit(lambda p, c, k: sim.run_cycle(env, spec, p, None, "warmup", c, k, auto_reset=False))
    outs, logs = [], []
    for j in range(n_cycles):
        logs.append(np.asarray(carry.env_state.log))
        carry, trans, valid, stats = cycle(policy, carry, jax.random.PRNGKey(100 + j))
        outs.append((jax.tree_util.tree_map(np.asarray, trans), bool(valid), stats))
    return carry, outs


@pytest.mark.parametrize(
    "timing",
    [Timing(8, 4, 4, 1), Timing(8, 4, 2, 1), Timing(8, 4, 3, 0), Timing(16, 8, 5, 5), Timing(8, 4, 4, 1, mode="sync"),
     Timing(8, 3, 2, 1, mode="sync"), Timing(8, 4, 2, 1, first_chunk="zero_latency"),
     Timing(8, 4, 4, 1, first_chunk="zero_latency")],
)
def test_executed_actions_follow_the_schedule(timing):
    env = TraceEnv(max_steps=30, action_dim=2)
    spec = mdp.RolloutSpec(timing=timing, rl_state="full", noise=NoiseConfig("full"))
    n_cycles = 30 // timing.cycle_length + 2
    carry, outs = run_episode(env, spec, n_cycles)
    log = np.asarray(carry.env_state.log)
    H, A, d = timing.H, 2, timing.d
    chunks = [o[0]["actions"].reshape(H, A) for o in outs]  # identity policy: chunk == w
    for t in range(30):
        src = schedule.source_at(timing, t)
        want = np.full(A, -5.0) if src.kind == "hold" else chunks[src.chunk][src.index]
        np.testing.assert_array_equal(log[t], want, err_msg=f"step {t}: expected {src}")
    # s_rl = (s_{S_j}, a_{S_j:S_j+d}, s_{S_j+d-d_rl}) with obs = step index
    for j, (trans, valid, _) in enumerate(outs):
        if schedule.rl_obs_step(timing, j) >= 30:
            break
        s_rl = trans["obs"]
        assert s_rl[0] == schedule.backbone_obs_step(timing, j)
        assert s_rl[-1] == schedule.rl_obs_step(timing, j)
        inter = s_rl[1:-1].reshape(d, A)
        for k, src in enumerate(schedule.intermediate_actions(timing, j)):
            want = np.full(A, -5.0) if src.kind == "hold" else chunks[src.chunk][src.index]
            np.testing.assert_array_equal(inter[k], want)
        # next state of transition j is the state of decision j+1
        if j + 1 < len(outs) and schedule.rl_obs_step(timing, j + 1) < 30:
            np.testing.assert_array_equal(trans["next_obs"], outs[j + 1][0]["obs"])
            assert trans["rewards"] == -1.0 and trans["masks"] == 1.0
            steps = schedule.decision_step(timing, j + 1) - schedule.decision_step(timing, j)
            np.testing.assert_allclose(trans["discounts"], spec.gamma ** steps, rtol=1e-6)


def _record_denoise(monkeypatch) -> list[dict]:
    """Record, at every run of a compiled cycle, what `flow.denoise` is handed (the RTC guidance) and
    what it returns (the chunk), through `jax.debug.callback`; the real sampler still runs."""
    seen: list[dict] = []
    real = sim.flow.denoise

    def recording(policy, context, w, guidance=None):
        chunk = real(policy, context, w, guidance)
        if guidance is None:
            def put(c):
                seen.append(dict(chunk=np.asarray(c), target=None, weights=None, beta=None))
            jax.debug.callback(put, chunk)
        else:
            def put(c, y, wt, beta=guidance.beta):
                seen.append(dict(chunk=np.asarray(c), target=np.asarray(y), weights=np.asarray(wt), beta=beta))
            jax.debug.callback(put, chunk, guidance.target, guidance.weights)
        return chunk

    monkeypatch.setattr(sim.flow, "denoise", recording)
    return seen


@pytest.mark.parametrize(
    "timing", [Timing(8, 4, 4, 1), Timing(8, 4, 2, 1), Timing(8, 4, 2, 1, first_chunk="zero_latency"),
               Timing(16, 8, 5, 5)],  # RTC needs async execution
)
def test_rtc_target_and_weights_follow_the_schedule(timing, monkeypatch):
    """The committed buffer a cycle hands to the next decision is RTC's target (weights: prefix x
    validity x rtc_scale), position by position as `arli.schedule.rtc_target` says, at an episode
    start and in steady state: checked in the carry and in what `flow.denoise` actually receives,
    guided (rtc_scale 1) and unguided (rtc_scale 0, the chunk is then exactly w) by one program."""
    env = TraceEnv(max_steps=40, action_dim=2)
    rtc_cfg = RTCConfig()
    spec = mdp.RolloutSpec(timing=timing, rl_state="full", noise=NoiseConfig("full"), rtc=rtc_cfg)
    policy = identity_policy(env.obs_dim, env.action_dim, timing.H)
    seen = _record_denoise(monkeypatch)
    cycle = jax.jit(lambda p, c, k, s: sim.run_cycle(env, spec, p, None, "warmup", c, k, auto_reset=False, rtc_scale=s))
    prefix = np.asarray(rtc.prefix_weights(timing.H, timing.d, timing.e, rtc_cfg.schedule, rtc_cfg.end))
    assert 0 < prefix.sum() < timing.H
    for scale in (1.0, 0.0):
        carry = sim.init_carry(env, spec, jax.random.PRNGKey(0))
        chunks = []
        for j in range(6):
            target = schedule.rtc_target(timing, j)
            valid = np.asarray([x is not None for x in target])
            np.testing.assert_array_equal(np.asarray(carry.committed_valid), valid,
                                          err_msg=f"chunk {j}: which positions carry a target")
            want = np.zeros((timing.H, 2), np.float32)
            for i, src in enumerate(target):
                if src is not None:
                    want[i] = np.full(2, -5.0) if src.kind == "hold" else chunks[src.chunk][src.index]
                    np.testing.assert_array_equal(np.asarray(carry.committed[i]), want[i], err_msg=f"chunk {j} position {i}")
            n = len(seen)
            carry, trans, _, _ = cycle(policy, carry, jax.random.PRNGKey(10 + j), scale)
            jax.effects_barrier()
            assert len(seen) == n + 1, f"chunk {j}: denoise ran {len(seen) - n} times"
            got = seen[-1]
            assert got["weights"] is not None and got["beta"] == rtc_cfg.beta, f"chunk {j}: denoise got no RTC guidance"
            msg = f"rtc_scale {scale}, chunk {j}"
            np.testing.assert_allclose(got["weights"], prefix * valid * scale, rtol=1e-6, atol=0, err_msg=f"{msg}: weights")
            np.testing.assert_array_equal(got["target"][valid], want[valid], err_msg=f"{msg}: target")
            w = np.asarray(trans["actions"]).reshape(timing.H, 2)
            if scale == 0.0 or not valid.any():  # no correction: the identity policy's chunk is w itself
                np.testing.assert_array_equal(got["chunk"], w, err_msg=f"{msg}: an unguided chunk is w")
            else:  # guided towards the target: the chunk moved off w
                assert not np.allclose(got["chunk"], w), f"{msg}: the guidance changed nothing"
            chunks.append(got["chunk"])


@pytest.mark.parametrize("residual", [False, True])
def test_failure_terminal_absorbs_at_the_value_of_never_succeeding(residual):
    """A terminal that is neither success nor time-out ends the latent MDP (mask 0) with the value
    of -1 forever, -1 / (1 - discount); the transitions before it are -1 with mask 1."""
    timing = Timing(8, 4, 4, 1)
    env = TraceEnv(max_steps=30, action_dim=2, fail_step=13)  # the 13th action fails: step 12, cycle 2
    spec = mdp.RolloutSpec(timing=timing, noise=NoiseConfig("full"), gamma=0.9, residual=residual)
    policy = identity_policy(1, 2, 8)
    agent = None
    if residual:
        from arli.agents import residual as res, sac

        cfg = dataclasses.replace(res.PAPER_KINETIX_RESIDUAL_SAC, hidden=8, depth=1, num_critics=2)
        agent = sac.create(jax.random.PRNGKey(0), cfg, spec.rl_state_dim(1, 2), spec.w_dim(2))
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(1))
    cyc = jax.jit(lambda c, k: sim.run_cycle(env, spec, policy, agent, "warmup", c, k))
    rows = []
    for j in range(3):
        carry, trans, valid, stats = cyc(carry, jax.random.PRNGKey(10 + j))
        rows.append((jax.tree_util.tree_map(np.asarray, trans), np.asarray(valid), stats))
    if not residual:  # one chunk transition per cycle, discounted by gamma^4
        (t0, _, s0), (t1, _, s1), (t2, _, s2) = rows
        assert t0["rewards"] == t1["rewards"] == -1.0 and t0["masks"] == t1["masks"] == 1.0
        np.testing.assert_allclose(t2["rewards"], -1.0 / (1.0 - 0.9**4), rtol=1e-6)
        assert t2["masks"] == 0.0 and bool(s2["episodes"]) and not bool(s2["successes"])
    else:  # one transition per step, discounted by gamma; the failing step (8) is the cycle's 2nd
        trans, valid, stats = rows[2]
        assert valid.tolist() == [True, True, False, False]  # the env is frozen after the terminal
        np.testing.assert_allclose(trans["rewards"][:2], [-1.0, -1.0 / (1.0 - 0.9)], rtol=1e-6)
        assert trans["masks"][:2].tolist() == [1.0, 0.0]
    assert bool(carry.start)  # reset: the next episode starts with its prologue


def test_an_episode_that_ends_mid_cycle_restarts_with_the_hold_prologue():
    """Episode boundaries: an episode ends inside a cycle (success at its 6th action), the env is
    frozen for the rest of the cycle, and the next episode holds for d - d_rl steps first."""
    timing = Timing(8, 4, 4, 1)
    env = TraceEnv(max_steps=30, action_dim=2, success_step=6)
    spec = mdp.RolloutSpec(timing=timing, noise=NoiseConfig("full"))
    policy = identity_policy(1, 2, 8)
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(1))
    cyc = jax.jit(lambda c, k, r: sim.run_cycle(env, spec, policy, None, "warmup", c, k, auto_reset=r), static_argnums=2)
    carry, trans0, _, s0 = cyc(carry, jax.random.PRNGKey(2), True)  # steps 0..6, success after step 5
    assert int(s0["env_steps"]) == 6 and bool(s0["successes"]) and bool(s0["episodes"])
    assert trans0["rewards"] == 0.0 and trans0["masks"] == 0.0
    assert bool(carry.start) and int(carry.env_state.t) == 0  # reset on the cycle boundary
    np.testing.assert_array_equal(np.asarray(carry.committed[:4]), np.full((4, 2), -5.0))
    carry, trans, _, s1 = cyc(carry, jax.random.PRNGKey(3), False)  # the next episode, kept to read its log
    log = np.asarray(carry.env_state.log)
    np.testing.assert_array_equal(log[:3], np.full((3, 2), -5.0))  # the hold prologue again
    np.testing.assert_array_equal(log[3], -5.0)  # step 3 still plays the committed hold
    np.testing.assert_array_equal(log[4:6], np.asarray(trans["actions"]).reshape(8, 2)[4:6])  # then A_0[4:]
    np.testing.assert_array_equal(trans["obs"][0], 0.0)  # its backbone saw s_0 of the new episode
    assert int(s1["env_steps"]) == 6 and bool(carry.finished)


def test_rl_state_variants_have_documented_sizes():
    t = Timing(8, 4, 4, 1)
    sizes = {v: mdp.RolloutSpec(timing=t, rl_state=v).rl_state_dim(10, 3) for v in ("naive", "actions", "state", "full")}
    assert sizes == {"naive": 10, "actions": 22, "state": 20, "full": 32}


def test_success_transition_absorbs_and_episode_restarts_with_hold():
    env = TraceEnv(max_steps=50, action_dim=1, success_step=9)
    timing = Timing(8, 4, 4, 1)
    spec = mdp.RolloutSpec(timing=timing, rl_state="full", noise=NoiseConfig("full"))
    policy = identity_policy(1, 1, 8)
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(0))
    cycle = jax.jit(lambda p, c, k: sim.run_cycle(env, spec, p, None, "warmup", c, k))
    # decisions at steps 3 and 7; step 9 (the 9th step) falls inside cycle 1 -> success there
    carry, tr0, v0, _ = cycle(policy, carry, jax.random.PRNGKey(1))
    carry, tr1, v1, st1 = cycle(policy, carry, jax.random.PRNGKey(2))
    assert bool(v0) and bool(v1)
    assert float(tr0["rewards"]) == -1.0 and float(tr0["masks"]) == 1.0
    assert float(tr1["rewards"]) == 0.0 and float(tr1["masks"]) == 0.0
    assert bool(st1["episodes"]) and bool(st1["successes"])
    # the env was reset: a new episode whose prologue is pending
    assert bool(carry.start) and int(carry.env_state.t) == 0
    carry, tr2, _, _ = cycle(policy, carry, jax.random.PRNGKey(3))
    log = np.asarray(carry.env_state.log)
    np.testing.assert_array_equal(log[:4, 0], [-5.0] * 4)  # holds again while A0 is computed
    assert tr2["obs"][0] == 0.0 and tr2["obs"][-1] == 3.0


def test_timeout_bootstraps():
    env = TraceEnv(max_steps=10, action_dim=1)
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 4, 1), noise=NoiseConfig("full"))
    _, outs = run_episode(env, spec, 3)
    last = outs[1][0]  # decision at 7, cycle covers steps 7..10 -> time-out at step 10
    assert outs[1][2]["episodes"] and last["masks"] == 1.0 and last["rewards"] == -1.0
    assert int(outs[0][2]["env_steps"]) == 7 and int(outs[1][2]["env_steps"]) == 3


def test_rtc_guidance_pulls_chunk_prefix_to_target():
    from arli.policies import flow
    from flax import nnx

    cfg = flow.FlowPolicyConfig(obs_dim=4, action_dim=1, H=8, hidden=32, depth=2, context_dim=8)
    policy = flow.FlowPolicy(cfg, rngs=nnx.Rngs(3))
    ctx = policy.encode(jnp.zeros(4))
    w = jax.random.normal(jax.random.PRNGKey(5), (8, 1))
    Y = jnp.linspace(-1, 1, 8)[:, None]
    from arli.policies import rtc as rtc_mod

    W = rtc_mod.prefix_weights(8, 2, 4, "exp")
    guided = flow.denoise(policy, ctx, w, rtc_mod.Guidance(Y, W, 5.0))
    plain = flow.denoise(policy, ctx, w)
    assert float(jnp.sum((guided[:2] - Y[:2]) ** 2)) < 0.5 * float(jnp.sum((plain[:2] - Y[:2]) ** 2))


def test_invalid_specs_raise():
    with pytest.raises(ConfigError, match="RTC"):
        mdp.RolloutSpec(timing=Timing(8, 4, 4, 1, mode="sync"), rtc=RTCConfig())
    with pytest.raises(ConfigError, match="rl_state"):
        mdp.RolloutSpec(rl_state="bogus")


def test_evaluate_counts_each_episode_once():
    env = TraceEnv(max_steps=12, action_dim=1, success_step=6)
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 4, 1), noise=NoiseConfig("full"))
    policy = identity_policy(1, 1, 8)
    rate = jax.jit(lambda p, k: sim.evaluate(env, spec, p, None, "base", k, 5))(policy, jax.random.PRNGKey(0))
    assert float(rate) == 1.0
    env = TraceEnv(max_steps=12, action_dim=1)
    rate = jax.jit(lambda p, k: sim.evaluate(env, spec, p, None, "base", k, 5))(policy, jax.random.PRNGKey(0))
    assert float(rate) == 0.0


@pytest.mark.parametrize(
    "timing", [Timing(8, 4, 4, 1), Timing(8, 4, 3, 0), Timing(8, 4, 2, 1, first_chunk="zero_latency"),
               Timing(8, 3, 2, 1, mode="sync")],
)
def test_a_cycle_whose_start_is_known_at_trace_time_equals_the_dynamic_cycle(timing):
    """`starting=True` on a fresh episode and `starting=False` on one past its first cycle give the
    same carry, transition and stats as reading `carry.start` (the evaluation's two plans)."""
    env = TraceEnv(max_steps=40, action_dim=2)
    spec = mdp.RolloutSpec(timing=timing, rl_state="full", noise=NoiseConfig("full"))
    policy = identity_policy(env.obs_dim, env.action_dim, timing.H)
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(0))
    for j, starting in enumerate([True, False, False]):
        key = jax.random.PRNGKey(100 + j)
        ref = sim.run_cycle(env, spec, policy, None, "warmup", carry, key, auto_reset=False)
        got = sim.run_cycle(env, spec, policy, None, "warmup", carry, key, auto_reset=False, starting=starting)
        for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"cycle {j}")
        carry = ref[0]


def test_rl_features_prune_what_pi_rl_sees_but_not_the_base_policy():
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class PaddedTrace(TraceEnv):
        """obs = [7, t, 3, 2t]: two constant slots around the trace."""

        obs_dim: int = 4

        def _pad(self, o):
            return jnp.stack([jnp.float32(7), o[0], jnp.float32(3), 2 * o[0]])

        def reset(self, key):
            s, o = super().reset(key)
            return s, self._pad(o)

        def step(self, s, a, k):
            s, o, r, done, info = super().step(s, a, k)
            return s, self._pad(o), r, done, info

    timing = Timing(8, 4, 4, 1)
    env = PaddedTrace(max_steps=30)
    spec = mdp.RolloutSpec(timing=timing, rl_state="full", noise=NoiseConfig("full"), rl_features=(1, 3))
    assert spec.rl_state_dim(4, 2) == 2 + 4 * 2 + 2
    _, outs = run_episode(env, spec, 5)
    for j, (trans, _, _) in enumerate(outs[:4]):
        s_rl = trans["obs"]
        b, r = schedule.backbone_obs_step(timing, j), schedule.rl_obs_step(timing, j)
        assert s_rl.shape == (12,)
        np.testing.assert_array_equal(s_rl[:2], [b, 2 * b])
        np.testing.assert_array_equal(s_rl[-2:], [r, 2 * r])
    with pytest.raises(ConfigError, match="rl_features"):
        mdp.RolloutSpec(rl_features=(0, 4)).rl_state_dim(4, 2)
    assert mdp.RolloutSpec(residual=True, rl_features=(1,)).rl_state_dim(4, 2) == 3
