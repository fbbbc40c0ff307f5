"""The noise-steering ceiling: an oracle that picks every chunk's noise by search against the true simulator.

A noise-space method (DSRL, ARLI) can only choose the noise `w` a frozen base policy denoises; at
d > 0 without RTC that chunk is denoised from a d-step-old observation and plays after the
committed actions. How high can any choice of `w` get? For pure-JAX envs (Kinetix states are
pytrees), the oracle answers by search: at every decision it draws `K` candidate noises from the
distribution a finetuning run's warm-up draws (N(0, 1) clipped into pi_rl's support, in the run's
repeated or full parametrisation), branches the episode `K` times, plays each candidate's cycle
and then `horizon` more cycles with the base policy's own warm-up noise, scores each branch by
its summed env reward (the scoring env may add the level's dense shaping) plus `success_bonus`
for a success within the lookahead, and plays the best candidate's noise for the real cycle.
Every branch shares one draw of the lookahead's keys (common random numbers), drawn apart from the
real cycle's: the env action noise the committed cycle meets is not known to the search, as it is
not known to a noise policy.

With `K = 1` the oracle is the base policy itself. Its success is achievable by noise steering
(a lower bound on the best noise policy's, since the search is finite and myopic), so an oracle
far above a learner's plateau says the plateau is the learner's, not the base policy's.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from arli import mdp
from arli.drivers import simulate as sim
from arli.envs.base import Env
from arli.mdp import RolloutSpec
from arli.policies import flow


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """How the oracle searches at each decision."""

    candidates: int = 16
    """K: candidate noises per decision (1: the base policy alone)."""
    horizon: int = 3
    """Lookahead cycles played with the base's own noise after a candidate's cycle."""
    success_bonus: float = 10.0
    """Added to a branch's score when its episode succeeds within the lookahead."""

    def __post_init__(self):
        if self.candidates < 1 or self.horizon < 0:
            raise ValueError(f"OracleConfig needs candidates >= 1 and horizon >= 0, got {self.candidates}, {self.horizon}")


def decide(env: Env, spec: RolloutSpec, policy: flow.FlowPolicy, cfg: OracleConfig, carry: sim.Carry,
           key: jax.Array, starting: bool, rtc_scale: float = 1.0, score_env: Env | None = None):
    """One oracle decision for one episode -> (carry after the real cycle, its stats, the K scores).

    `score_env` (default `env`) plays the branches and the committed cycle; it must share `env`'s
    dynamics (a Kinetix level with its dense shaping on, for instance): only its reward differs."""
    score_env = env if score_env is None else score_env
    k_cand, k_cycle, k_branch, k_look = jax.random.split(key, 4)
    A = env.action_dim
    ws = jax.vmap(lambda k: mdp.choose_w(spec, None, "warmup", None, A, k))(jax.random.split(k_cand, cfg.candidates))
    look_keys = jax.random.split(k_look, cfg.horizon)

    def branch(w):
        c, _, _, st = sim.run_cycle(score_env, spec, policy, None, "warmup", carry, k_branch, auto_reset=False,
                                    rtc_scale=rtc_scale, starting=starting, w=w)

        def look(c2, k):
            c2, _, _, s2 = sim.run_cycle(score_env, spec, policy, None, "warmup", c2, k, auto_reset=False,
                                         rtc_scale=rtc_scale, starting=False)
            return c2, (s2["reward"], s2["successes"])

        _, (r, s) = jax.lax.scan(look, c, look_keys)
        score = st["reward"] + r.sum() + cfg.success_bonus * (st["successes"] | s.any())
        return score

    scores = jax.vmap(branch)(ws)
    carry, _, _, stats = sim.run_cycle(score_env, spec, policy, None, "warmup", carry, k_cycle, auto_reset=False,
                                       rtc_scale=rtc_scale, starting=starting, w=ws[jnp.argmax(scores)])
    return carry, stats, scores


def evaluate(env: Env, spec: RolloutSpec, policy: flow.FlowPolicy, cfg: OracleConfig, key: jax.Array,
             num_episodes: int, rtc_scale: float = 1.0, score_env: Env | None = None) -> jax.Array:
    """The oracle's success over `num_episodes` fresh episodes -> [num_episodes] bool (one jitted
    program; cycles run until every episode has ended, `arli.drivers.simulate.run_episodes`)."""

    def play(carry, k, starting):
        carry, stats, _ = decide(env, spec, policy, cfg, carry, k, starting, rtc_scale, score_env)
        return carry, stats

    return sim.run_episodes(env, spec, key, num_episodes, play)
