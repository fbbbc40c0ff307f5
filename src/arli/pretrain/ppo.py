"""A plain PPO expert for pure-JAX envs (PureJaxRL style), used to make Kinetix demonstrations.

One jitted `iteration(runner) -> (runner, metrics)`: a `lax.scan` over `num_steps` of `num_envs`
vmapped envs (auto-reset inside the scan), GAE, then `update_epochs` x `num_minibatches` clipped
PPO steps (Schulman et al. 2017; PureJaxRL `ppo_continuous_action.py`). A Python loop around it
logs every iteration. docs/design.md section 9: 2x256 tanh MLPs, 256 envs x 64 steps, gamma 0.995,
GAE 0.9, the package's dense distance reward on (`KinetixConfig(dense_reward=True)`) solves
`l/mjc_swimmer` in ~3M steps on 2 CPU cores.

Policy: Gaussian with state-independent learned log-std; the sampled (unclipped) action is what
the log-probability is of, the env receives it clipped to `[env.action_low, env.action_high]`
(default `[-1, 1]`). Time-outs are bootstrapped: the value target of a truncated step uses
`V(s_T)` of the real last observation (evaluated before the auto-reset), not the reset one.

If `jax.device_count() > 1` (e.g. `XLA_FLAGS=--xla_force_host_platform_device_count=2` on a
2-core CPU, ~2x faster there, docs/design.md section 9) the env batch is sharded over the devices. A
run is reproducible for a seed at the device count it ran on; sharding changes the order of the
reductions over the env batch, so one and two devices give different experts; the number of CPU
cores the process may use does not change it (`benchmarks/ppo_device_probe.py`).

    python -m arli.pretrain.ppo --env.level l/mjc_swimmer --out runs/experts/mjc_swimmer.msgpack
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any, Callable, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from arli.envs.kinetix import KinetixConfig
from arli.nn import MLP

FORMAT = "arli-ppo-expert"
VERSION = 1


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (docs/design.md section 9 defaults)."""

    total_timesteps: int = 6_291_456
    """Env steps to train for (rounded down to whole iterations of num_envs * num_steps; the default
    is 384 iterations, the 6.3M steps of docs/design.md section 9)."""
    num_envs: int = 256
    """Parallel (vmapped) envs."""
    num_steps: int = 64
    """Rollout length per env per iteration."""
    gamma: float = 0.995
    """Discount."""
    gae_lambda: float = 0.9
    """GAE lambda."""
    lr: float = 3e-4
    """Adam learning rate (start value if annealed)."""
    anneal_lr: bool = True
    """Anneal the learning rate linearly to 0 over training."""
    clip: float = 0.2
    """PPO ratio clip (also the value clip)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient norm clip."""
    update_epochs: int = 4
    """Passes over each rollout batch."""
    num_minibatches: int = 8
    """Minibatches per pass."""
    hidden: int = 256
    """Width of the actor's and the critic's hidden layers."""
    depth: int = 2
    """Hidden layers of the actor and of the critic (separate networks)."""
    init_log_std: float = 0.0
    """Initial log-std of the Gaussian policy (state-independent, learned)."""

    def __post_init__(self):
        if self.num_envs * self.num_steps % self.num_minibatches:
            raise ValueError(
                f"PPOConfig: num_envs * num_steps = {self.num_envs * self.num_steps} must be divisible by "
                f"num_minibatches = {self.num_minibatches}"
            )
        if self.total_timesteps < self.batch_size:
            raise ValueError(
                f"PPOConfig: total_timesteps = {self.total_timesteps} is less than one iteration "
                f"(num_envs * num_steps = {self.batch_size}); raise it"
            )

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        return self.total_timesteps // self.batch_size


class ActorCritic(nnx.Module):
    """Separate tanh MLP actor (Gaussian mean) and critic, plus a learned state-independent log-std."""

    def __init__(self, obs_dim: int, action_dim: int, config: PPOConfig, *, rngs: nnx.Rngs):
        h, d = config.hidden, config.depth
        self.actor = MLP(obs_dim, h, d, action_dim, rngs=rngs, activation=jnp.tanh, zero_last=True)
        self.critic = MLP(obs_dim, h, d, 1, rngs=rngs, activation=jnp.tanh)
        self.log_std = nnx.Param(jnp.full((action_dim,), config.init_log_std, jnp.float32))

    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """obs [..., O] -> (mean [..., A], log_std [A], value [...])."""
        return self.actor(obs), self.log_std[...], self.critic(obs)[..., 0]

    def value(self, obs: jax.Array) -> jax.Array:
        return self.critic(obs)[..., 0]

    def mean_action(self, obs: jax.Array, low: float = -1.0, high: float = 1.0) -> jax.Array:
        """The deterministic action (the mean, clipped to the action range)."""
        return jnp.clip(self.actor(obs), low, high)


def _log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    return jnp.sum(-0.5 * jnp.square((x - mean) / jnp.exp(log_std)) - log_std - 0.5 * math.log(2 * math.pi), -1)


def gae(rewards, values, next_values, terminals, dones, gamma: float, lam: float):
    """Generalised advantage estimation over time-major [T, N] arrays -> (advantages, returns).

    `next_values[t]` is V of the real next observation of step t; `terminals` cut the bootstrap
    (goal / hazard), `dones` (terminal or time-out) cut the GAE trace.
    """

    def body(adv, x):
        r, v, nv, term, d = x
        delta = r + gamma * jnp.where(term > 0, 0.0, nv) - v  # where, not *: V(s_T) may be NaN
        adv = delta + gamma * lam * (1.0 - d) * adv
        return adv, adv

    xs = (rewards, values, next_values, terminals.astype(jnp.float32), dones.astype(jnp.float32))
    _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), xs, reverse=True)
    return adv, adv + values


class Runner(NamedTuple):
    """Everything one iteration carries (a pytree)."""

    params: Any  # nnx.State of ActorCritic
    opt_state: Any
    env_state: Any  # [N, ...]
    obs: jax.Array  # [N, O]
    ep_return: jax.Array  # [N] running return of the current episode
    ep_length: jax.Array  # [N] int32
    rng: jax.Array


def make_iteration(env, config: PPOConfig, graphdef, tx) -> Callable[[Runner], tuple[Runner, dict]]:
    """The pure PPO iteration (rollout + GAE + update) for `env`; jit it."""
    low, high = float(getattr(env, "action_low", -1.0)), float(getattr(env, "action_high", 1.0))
    N, T = config.num_envs, config.num_steps

    def rollout_step(carry, _):
        params, env_state, obs, ep_ret, ep_len, rng = carry
        model = nnx.merge(graphdef, params)
        rng, k_act, k_step, k_reset = jax.random.split(rng, 4)
        mean, log_std, value = model(obs)  # [N, A], [A], [N]
        raw = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
        logp = _log_prob(raw, mean, log_std)
        action = jnp.clip(raw, low, high)
        env_state, next_obs, reward, done, info = jax.vmap(env.step)(env_state, action, jax.random.split(k_step, N))
        next_value = model.value(next_obs)  # real next observation (before the reset)
        ep_ret = ep_ret + reward
        ep_len = ep_len + 1
        reset_state, reset_obs = jax.vmap(env.reset)(jax.random.split(k_reset, N))
        sel = lambda a, b: jax.vmap(jnp.where)(done, a, b)
        env_state = jax.tree_util.tree_map(sel, reset_state, env_state)
        out = dict(
            obs=obs, raw=raw, logp=logp, value=value, reward=reward, next_value=next_value, done=done,
            terminal=done & ~info["truncated"], success=info["success"], ep_return=ep_ret, ep_length=ep_len,
        )
        obs = sel(reset_obs, next_obs)
        carry = (params, env_state, obs, jnp.where(done, 0.0, ep_ret), jnp.where(done, 0, ep_len), rng)
        return carry, out

    def loss_fn(params, mb):
        model = nnx.merge(graphdef, params)
        mean, log_std, value = model(mb["obs"])
        logp = _log_prob(mb["raw"], mean, log_std)
        log_ratio = logp - mb["logp"]
        ratio = jnp.exp(log_ratio)
        adv = (mb["adv"] - mb["adv"].mean()) / (mb["adv"].std() + 1e-8)
        pg_loss = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - config.clip, 1 + config.clip) * adv).mean()
        v_clipped = mb["value"] + jnp.clip(value - mb["value"], -config.clip, config.clip)
        v_loss = 0.5 * jnp.maximum(jnp.square(value - mb["ret"]), jnp.square(v_clipped - mb["ret"])).mean()
        entropy = jnp.sum(log_std + 0.5 * math.log(2 * math.pi * math.e))
        loss = pg_loss + config.vf_coef * v_loss - config.ent_coef * entropy
        stats = {
            "train/policy_loss": pg_loss, "train/value_loss": v_loss, "train/entropy": entropy,
            "train/approx_kl": ((ratio - 1) - log_ratio).mean(),
            "train/clip_frac": (jnp.abs(ratio - 1) > config.clip).mean(),
        }
        return loss, stats

    def sgd_step(carry, mb):
        params, opt_state = carry
        grads, stats = jax.grad(loss_fn, has_aux=True)(params, mb)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return (params, opt_state), stats

    def epoch(carry, key):
        params, opt_state, batch = carry
        perm = jax.random.permutation(key, config.batch_size)
        mbs = jax.tree_util.tree_map(
            lambda x: x[perm].reshape((config.num_minibatches, config.minibatch_size) + x.shape[1:]), batch
        )
        (params, opt_state), stats = jax.lax.scan(sgd_step, (params, opt_state), mbs)
        return (params, opt_state, batch), stats

    def iteration(runner: Runner) -> tuple[Runner, dict]:
        carry = (runner.params, runner.env_state, runner.obs, runner.ep_return, runner.ep_length, runner.rng)
        carry, traj = jax.lax.scan(rollout_step, carry, None, length=T)  # traj leaves [T, N, ...]
        params, env_state, obs, ep_ret, ep_len, rng = carry
        adv, ret = gae(
            traj["reward"], traj["value"], traj["next_value"], traj["terminal"], traj["done"],
            config.gamma, config.gae_lambda,
        )
        batch = {k: traj[k] for k in ("obs", "raw", "logp", "value")} | {"adv": adv, "ret": ret}
        batch = jax.tree_util.tree_map(lambda x: x.reshape((T * N,) + x.shape[2:]), batch)
        rng, k_upd = jax.random.split(rng)
        (params, opt_state, _), stats = jax.lax.scan(
            epoch, (params, runner.opt_state, batch), jax.random.split(k_upd, config.update_epochs)
        )
        done = traj["done"].astype(jnp.float32)
        n_done = done.sum()
        nan = jnp.float32(jnp.nan)
        metrics = {k: v.mean() for k, v in stats.items()} | {
            "train/episodes": n_done,
            "train/episode_return": jnp.where(n_done > 0, (done * traj["ep_return"]).sum() / n_done, nan),
            "train/episode_length": jnp.where(n_done > 0, (done * traj["ep_length"]).sum() / n_done, nan),
            "train/solve_rate": jnp.where(n_done > 0, (done * traj["success"]).sum() / n_done, nan),
            "train/reward_per_step": traj["reward"].mean(),
            "train/std": jnp.exp(nnx.merge(graphdef, params).log_std[...]).mean(),
        }
        return Runner(params, opt_state, env_state, obs, ep_ret, ep_len, rng), metrics

    return iteration


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Adam (eps 1e-5) after global-norm clipping; optional linear anneal to 0."""
    updates = config.num_iterations * config.update_epochs * config.num_minibatches
    lr = optax.linear_schedule(config.lr, 0.0, updates) if config.anneal_lr else config.lr
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr, eps=1e-5))


def _shard_envs(runner: Runner, num_envs: int) -> Runner:
    """Shard the env axis over all devices (params and optimizer replicated), if more than one."""
    devices = jax.devices()
    if len(devices) == 1 or num_envs % len(devices):
        return runner
    mesh = jax.sharding.Mesh(np.array(devices), ("envs",))
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    env_axis = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("envs"))
    put = lambda tree, s: jax.tree_util.tree_map(lambda x: jax.device_put(x, s), tree)
    return Runner(
        put(runner.params, rep), put(runner.opt_state, rep), put(runner.env_state, env_axis),
        put(runner.obs, env_axis), put(runner.ep_return, env_axis), put(runner.ep_length, env_axis),
        put(runner.rng, rep),
    )


def train_ppo(
    env, config: PPOConfig = PPOConfig(), seed: int = 0, log_fn: Callable[[dict], None] | None = None,
    progress: bool = True, checkpoint_path: str | os.PathLike | None = None, checkpoint_every: int = 16,
    init: ActorCritic | None = None,
) -> tuple[ActorCritic, dict[str, list[float]]]:
    """Train a PPO expert on `env` -> (ActorCritic, history: one entry per iteration in every list).

    history keys: `iteration`, `env_steps`, `time/iteration_s`, `train/steps_per_s` (compile
    excluded: the iteration is compiled ahead of time), `train/episode_return` and
    `train/solve_rate` (over episodes completed in that iteration; NaN when none completed),
    `train/episodes`, losses. `log_fn(row)` is called after every iteration (e.g. `jsonl_logger`).

    With `checkpoint_path` the whole runner (parameters, optimizer, environments, keys) and the
    history are saved there atomically every `checkpoint_every` iterations and at the end; a call
    that finds the file continues from it (same config and seed required) and replays the saved
    history rows to `log_fn` first, so an interrupted expert loses at most `checkpoint_every`
    iterations and ends with the same numbers as an uninterrupted one.

    `init` starts from another expert's parameters (log-std included) instead of a fresh
    initialisation, with a fresh optimizer and learning-rate schedule: an expert trained longer, or
    on with other coefficients. Its architecture must match `config`'s.
    """
    from arli import checkpoint
    from arli.progress import track

    rng = jax.random.PRNGKey(seed)
    model = ActorCritic(env.obs_dim, env.action_dim, config, rngs=nnx.Rngs(jax.random.fold_in(rng, 0)))
    if init is not None:
        want, got = nnx.state(model), nnx.state(init)
        shapes = lambda st: jax.tree_util.tree_map(np.shape, nnx.to_pure_dict(st))
        if shapes(want) != shapes(got):
            raise ValueError(f"PPO init: the expert's parameter shapes {shapes(got)} do not match this config's "
                             f"{shapes(want)} (obs {env.obs_dim}, action {env.action_dim}, hidden {config.hidden}, "
                             f"depth {config.depth})")
        nnx.update(model, jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), got))  # the loop donates its buffers
    graphdef, params = nnx.split(model)
    tx = make_optimizer(config)
    env_state, obs = jax.vmap(env.reset)(jax.random.split(jax.random.fold_in(rng, 1), config.num_envs))
    runner = Runner(
        params, tx.init(params), env_state, obs, jnp.zeros(config.num_envs, jnp.float32),
        jnp.zeros(config.num_envs, jnp.int32), jax.random.fold_in(rng, 2),
    )
    history: dict[str, list[float]] = {}
    start = 0
    # the init's parameters enter the record as a checksum, so a resumed run starts from the same ones
    run = {"ppo": config, "seed": seed}
    if init is not None:
        run["init"] = float(sum(jnp.abs(x).sum() for x in jax.tree_util.tree_leaves(params)))
    record = _Record(json.dumps(run, default=str))
    if checkpoint_path is not None and os.path.exists(checkpoint_path):
        runner, meta = checkpoint.load(checkpoint_path, runner, config=record)
        start, history = meta["iteration"], meta["history"]
        for i in range(start):
            if log_fn is not None:
                log_fn({k: v[i] for k, v in history.items()})

    def save(runner, it):
        if checkpoint_path is not None:
            host = jax.device_get(runner)
            checkpoint.save(checkpoint_path, host, {"iteration": it, "history": history, "devices": jax.device_count()}, config=record)

    runner = _shard_envs(runner, config.num_envs)
    t0 = time.perf_counter()
    iteration = jax.jit(make_iteration(env, config, graphdef, tx), donate_argnums=0).lower(runner).compile()
    compile_s = time.perf_counter() - t0
    with track("ppo", config.num_iterations, completed=start, enabled=progress) as bar:
        bar.update(info=f"compiled in {compile_s:.0f}s")
        for it in range(start, config.num_iterations):
            t = time.perf_counter()
            runner, metrics = iteration(runner)
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t
            row = {"iteration": it, "env_steps": (it + 1) * config.batch_size, "time/iteration_s": dt,
                   "time/compile_s": compile_s, "train/steps_per_s": config.batch_size / dt}
            row |= {k: float(v) for k, v in metrics.items()}
            for k, v in row.items():
                history.setdefault(k, []).append(v)
            if log_fn is not None:
                log_fn(row)
            bar.update(advance=1, info=(
                f"steps {row['env_steps'] / 1e6:.2f}M  solve {row['train/solve_rate']:.2f}  "
                f"ret {row['train/episode_return']:.3f}  {row['train/steps_per_s']:.0f} st/s"
            ))
            if (it + 1) % checkpoint_every == 0 or it + 1 == config.num_iterations:
                save(runner, it + 1)
    params = jax.tree_util.tree_map(jnp.asarray, jax.device_get(runner.params))  # one device, uncommitted
    return nnx.merge(graphdef, params), history


@dataclasses.dataclass(frozen=True)
class _Record:
    """What a PPO checkpoint must match to be resumed (the config and seed, as JSON)."""

    run: str


def jsonl_logger(path: str | os.PathLike) -> Callable[[dict], None]:
    """A `log_fn` writing one JSON line per iteration to a fresh file (NaN written as null)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    open(path, "w").close()

    def log(row: dict) -> None:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
        with open(path, "a") as f:
            f.write(json.dumps(clean) + "\n")

    return log


def save_expert(path: str | os.PathLike, model: ActorCritic, config: PPOConfig, meta: dict | None = None) -> None:
    """Write the expert's config, `meta` (e.g. env config, final solve rate) and parameters to one
    flax-msgpack file, atomically (tmp + os.replace)."""
    from arli.checkpoint import atomic_write_bytes

    pure = nnx.to_pure_dict(nnx.state(model))
    conv = lambda t: {str(k): conv(v) for k, v in t.items()} if isinstance(t, dict) else np.asarray(t)
    payload = {
        "format": FORMAT, "version": VERSION, "config": json.dumps(dataclasses.asdict(config)),
        "obs_dim": int(model.actor.hidden_layers[0].in_features),
        "action_dim": int(model.log_std[...].shape[0]), "meta": json.dumps(meta or {}), "params": conv(pure),
    }
    atomic_write_bytes(path, flax.serialization.msgpack_serialize(payload))


def load_expert(path: str | os.PathLike) -> tuple[ActorCritic, PPOConfig, dict]:
    """Inverse of `save_expert` -> (model, config, meta)."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"no PPO expert at {path!r}; train one with `python -m arli.pretrain.ppo --out {path}`")
    with open(path, "rb") as f:
        payload = flax.serialization.msgpack_restore(f.read())
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or payload.get("version") != VERSION:
        raise ValueError(f"{path!r} is not an {FORMAT} v{VERSION} file (written by save_expert)")
    config = PPOConfig(**json.loads(payload["config"]))
    model = ActorCritic(int(payload["obs_dim"]), int(payload["action_dim"]), config, rngs=nnx.Rngs(0))
    state = nnx.state(model)
    abstract = nnx.to_pure_dict(state)
    flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    leaves = []
    for kp, ref in flat:
        node = payload["params"]
        for k in kp:
            node = node[str(k.key)]
        if np.shape(node) != np.shape(ref):
            raise ValueError(
                f"{path!r}: parameter {jax.tree_util.keystr(kp)} has shape {np.shape(node)}, expected {np.shape(ref)}"
            )
        leaves.append(jnp.asarray(node, dtype=ref.dtype))
    nnx.replace_by_pure_dict(state, jax.tree_util.tree_unflatten(treedef, leaves))
    nnx.update(model, state)
    return model, config, json.loads(payload["meta"])


def evaluate(env, model: ActorCritic, num_envs: int = 256, seed: int = 0) -> dict:
    """Solve rate and mean return of one episode (max_steps) in each of `num_envs` envs, with the
    deterministic (mean) and the stochastic policy; both in one compiled program."""
    low, high = float(getattr(env, "action_low", -1.0)), float(getattr(env, "action_high", 1.0))

    def episodes(model, key, stochastic):
        k0, key = jax.random.split(key)
        state, obs = jax.vmap(env.reset)(jax.random.split(k0, num_envs))

        def body(c, k):
            state, obs, alive, ret, solved = c
            ka, ks = jax.random.split(k)
            mean, log_std, _ = model(obs)
            a = mean + stochastic * jnp.exp(log_std) * jax.random.normal(ka, mean.shape)
            a = jnp.clip(a, low, high)
            state, obs, r, done, info = jax.vmap(env.step)(state, a, jax.random.split(ks, num_envs))
            ret = ret + alive * r
            solved = solved | (alive & info["success"])
            return (state, obs, alive & ~done, ret, solved), None

        init = (state, obs, jnp.ones(num_envs, bool), jnp.zeros(num_envs), jnp.zeros(num_envs, bool))
        (_, _, _, ret, solved), _ = jax.lax.scan(body, init, jax.random.split(key, env.max_steps))
        return ret.mean(), solved.mean()

    run = jax.jit(jax.vmap(episodes, in_axes=(None, 0, 0)))
    ret, solved = jax.device_get(run(model, jax.random.split(jax.random.PRNGKey(seed), 2), jnp.array([0.0, 1.0])))
    return {"eval/return": float(ret[0]), "eval/solve_rate": float(solved[0]),
            "eval/return_stochastic": float(ret[1]), "eval/solve_rate_stochastic": float(solved[1]),
            "eval/episodes": num_envs}


@dataclasses.dataclass(frozen=True)
class TrainExpertArgs:
    """Train a PPO expert on a Kinetix level (dense reward on), evaluate it, save it."""

    out: str
    """Where to write the expert (.msgpack); `<out>.jsonl` gets the per-iteration log."""
    env: KinetixConfig = KinetixConfig(dense_reward=True)
    """The level (the expert trains with the dense distance reward on)."""
    ppo: PPOConfig = PPOConfig()
    """PPO hyperparameters."""
    seed: int = 0
    """Seed of the network init, env keys and minibatch order."""
    eval_envs: int = 256
    """Envs of the final evaluation (one episode each, sparse reward)."""


def _main() -> None:
    import tyro

    from arli.envs.kinetix import make_kinetix

    args = tyro.cli(TrainExpertArgs)
    env = make_kinetix(args.env)
    print(f"level {args.env.level}: obs {env.obs_dim}, action {env.action_dim}, {jax.device_count()} device(s), "
          f"{args.ppo.num_iterations} iterations of {args.ppo.batch_size} steps")
    model, history = train_ppo(env, args.ppo, args.seed, log_fn=jsonl_logger(args.out + ".jsonl"))
    eval_env = make_kinetix(dataclasses.replace(args.env, dense_reward=False))
    result = evaluate(eval_env, model, args.eval_envs, seed=args.seed + 1)
    meta = {"env": dataclasses.asdict(args.env), "seed": args.seed, "env_steps": history["env_steps"][-1],
            "train/solve_rate": history["train/solve_rate"][-1], **result}
    save_expert(args.out, model, args.ppo, meta)
    print(json.dumps(meta, indent=2))


if __name__ == "__main__":
    _main()
