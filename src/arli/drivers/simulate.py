"""The jitted simulator: the latent MDP's decision cycles for pure-JAX environments (docs/design.md section 5).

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

import jax
import jax.numpy as jnp
from flax import struct

from arli import mdp, schedule
from arli.agents import dsrl, sac
from arli.envs.base import Env, EnvState
from arli.mdp import ActMode, RolloutSpec, Transition
from arli.policies import flow, rtc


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


def init_carry(env: Env, spec: RolloutSpec, key: jax.Array) -> Carry:
    """A fresh episode about to play its prologue."""
    env_state, obs = env.reset(key)
    committed, valid = mdp.initial_committed(spec.timing, env.hold_action(env_state), env.action_dim)
    f = jnp.asarray(False)
    return Carry(env_state, obs, jnp.copy(obs), committed, valid, jnp.asarray(True), f)  # no aliased leaves (donation)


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


def _play_residual(env, spec, agent, act_mode, env_state, obs, alive, base_actions, next_actions, active, keys):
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
        x = mdp.residual_state(spec, o, a)
        a_res = mdp.residual_edit(agent, act_mode, x, k_act, A, b_w)
        s2, o2, r, done, info = env.step(s, a + a_res, k_env)
        s = jax.tree_util.tree_map(lambda new, old: jnp.where(alive, new, old), s2, s)
        o_next = jnp.where(alive, o2, o)
        success, truncated = alive & info["success"], alive & info["truncated"]
        terminal = alive & done & ~truncated
        reward = mdp.residual_reward(spec, success, terminal)
        trans = mdp.make_transition(
            obs=x, actions=a_res, rewards=jnp.float32(reward), masks=jnp.where(terminal, 0.0, 1.0),
            discounts=jnp.float32(spec.gamma), next_obs=mdp.residual_state(spec, o_next, a_next),
        )
        out = dict(reward=jnp.where(alive, r, 0.0), success=success, truncated=truncated,
                   done=alive & done, stepped=alive, obs=o_next)
        return (s, o_next, alive_in & ~(alive & done)), (out, trans, alive)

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
    w: jax.Array | None = None,
) -> tuple[Carry, Transition, jax.Array, dict[str, jax.Array]]:
    """One decision cycle for one environment -> (carry, transition, transition_valid, stats).

    `rtc_scale` multiplies the RTC prefix weights (with `spec.rtc` set): 1 guides, 0 denoises
    exactly as without guidance (the correction is then 0), so runs with and without RTC can share
    one compiled program with a per-run value.
    `starting` states `carry.start` when it is known at trace time (True: a fresh episode; False: an
    episode past its first cycle): the program then holds one cycle plan, and without a prologue to
    play it steps no env for one (under `vmap` a dynamic `carry.start` steps it in every cycle).
    `w` [w_dim], if given, is the decision's noise instead of `act_mode`'s (an oracle's search).
    Stats: env steps, an episode's end and success, and the summed env `reward` of the cycle.
    """
    T = spec.timing
    H, d, L = T.H, T.d, T.cycle_length
    A = env.action_dim
    w_given = w
    # where each action of this cycle comes from: arli.schedule's plans, as constants at trace time
    first, steady = schedule.cycle_plan(T, first=True), schedule.cycle_plan(T, first=False)
    n_pro = len(first.prologue) if starting is not False else 0
    pro_keys, k_w, step_keys, k_reset = mdp.cycle_keys(key, n_pro, L)
    if starting is None:
        pick = lambda name: jnp.where(carry.start, jnp.asarray(getattr(first, name)), jnp.asarray(getattr(steady, name)))
    else:
        pick = lambda name: jnp.asarray(getattr(first if starting else steady, name))
    kind, index, active, target = pick("kind"), pick("index"), pick("active"), pick("next_target")

    def decide(obs_rl, cur_committed, cur_valid):
        """pi_rl chooses w from s_rl; the base policy denoises encode(s_{S_j}) from it."""
        s_rl = mdp.rl_state(spec, carry.obs_b, cur_committed[:d], obs_rl)  # intermediate actions [d, A]
        w = mdp.choose_w(spec, agent, "base" if spec.residual else act_mode, s_rl, A, k_w) if w_given is None else w_given
        guidance = None
        if spec.rtc is not None:
            prefix = rtc.prefix_weights(H, d, T.e, spec.rtc.schedule, spec.rtc.end)
            guidance = rtc.Guidance(target=cur_committed, weights=prefix * cur_valid * rtc_scale, beta=spec.rtc.beta)
        context = policy.encode(carry.obs_b)
        return s_rl, w, flow.denoise(policy, context, dsrl.to_chunk_noise(w, spec.noise, H, A), guidance)

    # 1. prologue: a new episode plays what is committed before its first decision (the hold)
    alive0 = ~carry.finished
    if n_pro:
        env_state, obs, alive, pro = _play(
            env, carry.env_state, carry.obs, alive0 & carry.start,
            carry.committed[jnp.asarray(first.prologue)], pro_keys,
        )
        alive = jnp.where(carry.start, alive, alive0)
    else:
        env_state, obs, alive = carry.env_state, carry.obs, alive0
        pro = dict(done=jnp.zeros((1,), bool), success=jnp.zeros((1,), bool), stepped=jnp.zeros((1,), bool),
                   reward=jnp.zeros((1,), jnp.float32))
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
            env, spec, agent, act_mode, env_state, obs, alive, actions, nxt, active, step_keys
        )
    else:
        env_state, obs_end, alive_end, out = _play(env, env_state, obs, alive, actions, step_keys, active)

    obs_seq = jnp.concatenate([obs[None], out["obs"]], axis=0)  # [L+1, O]
    obs_b_next = obs_seq[pick("next_backbone")]  # s_{S_{j+1}}
    s_rl_next = mdp.rl_state(spec, obs_b_next, committed[:d], obs_end)

    success = out["success"].any()
    ended = out["done"].any()
    truncated = out["truncated"].any()
    discount = jnp.asarray(spec.gamma ** pick("steps"), jnp.float32)
    reward, mask = mdp.latent_reward(spec, discount, success, ended, truncated, out["reward"].sum())
    transition = mdp.make_transition(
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
        reward=pro["reward"].sum() + out["reward"].sum(),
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
    def play(carry, k, starting):
        carry, _, _, stats = run_cycle(env, spec, policy, agent, act_mode, carry, k, auto_reset=False,
                                       rtc_scale=rtc_scale, starting=starting)
        return carry, stats

    return run_episodes(env, spec, key, num_episodes, play).mean()


def run_episodes(env: Env, spec: RolloutSpec, key: jax.Array, num_episodes: int, play) -> jax.Array:
    """Which of `num_episodes` fresh episodes from `key` succeed -> `[num_episodes]` bool: every
    cycle is `play(carry, key, starting) -> (carry, stats)` of one episode (vmapped over them, an
    ended episode frozen), run until every episode has ended, at most the cycles `env.max_steps`
    needs. Every episode starts in the first cycle and none after it: two plans known at trace time."""
    n_cycles = schedule.episode_cycles(spec.timing, env.max_steps)
    k_init, k_run = jax.random.split(key)
    carries = jax.vmap(lambda k: init_carry(env, spec, k))(jax.random.split(k_init, num_episodes))
    keys = jax.random.split(k_run, n_cycles)

    def cycle(c, starting: bool):
        i, carries, successes = c
        carries, stats = jax.vmap(lambda c, k: play(c, k, starting))(carries, jax.random.split(keys[i], num_episodes))
        return i + 1, carries, successes | stats["successes"]

    def running(c):
        i, carries, _ = c
        return (i < n_cycles) & ~carries.finished.all()

    first = cycle((jnp.int32(0), carries, jnp.zeros((num_episodes,), bool)), starting=True)
    _, _, successes = jax.lax.while_loop(running, lambda c: cycle(c, starting=False), first)
    return successes
