"""Learning dynamics of pi_rl's noise steering (paper appendix "Learning Dynamics of ARLI Noise
Steering"): `arli analyze RUN_DIR`.

A finetuning run trained with `--keep-checkpoints` keeps pi_rl's actor after every evaluation
(`<run_dir>/checkpoints/<iteration>.msgpack`). The analysis

1. rolls out held-out episodes with the final pi_rl (sampled noise, keys no training or evaluation
   used) through the host engine's step clock, and keeps the first successes and failures with the
   RL state s_rl of every inference step;
2. replays those states through every kept checkpoint and records, per inference step and latent
   dimension, the mean and variance of the pre-tanh Gaussian pi_rl predicts (the noise distribution
   before squashing and denoising);
3. writes per episode: step x checkpoint heatmaps of the mean and the variance (each averaged over
   latent dimensions), the standard deviation across checkpoints per step and latent dimension, and
   the symmetric KL between the first and final checkpoints' Gaussians per latent dimension,
   averaged over steps (KL(p||q) + KL(q||p)).

From that KL distribution over latent dimensions (`p_i = KL_i / sum KL`): the effective number of
dimensions is `exp(-sum p_i log p_i)` (the perplexity: n for KL spread evenly over n dimensions, 1
for KL in one), and the top-three share is the part of the total KL in its three largest
dimensions. The paper reports 22.7-26.7 effective dimensions of 32 and top-three shares of 19-25%.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from arli import checkpoint
from arli.agents import sac
from arli.config import ConfigError

def noise_stats(config: sac.SACConfig, actor: sac.Actor, states: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance `[n, W]` of the pre-tanh Gaussian pi_rl predicts at `states` `[n, R]`."""
    mean, log_std = sac._dist(config, actor, jnp.asarray(states))
    return np.asarray(mean), np.asarray(jnp.exp(2.0 * log_std))


def symmetric_kl(m1: np.ndarray, v1: np.ndarray, m2: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """KL(N(m1, v1) || N(m2, v2)) + KL(N(m2, v2) || N(m1, v1)), elementwise."""
    return 0.5 * (v1 / v2 + v2 / v1 + (m1 - m2) ** 2 * (1.0 / v1 + 1.0 / v2) - 2.0)


def effective_dimensions(kl: np.ndarray) -> float:
    """exp of the entropy of the KL distribution over dimensions (module docstring)."""
    p = np.asarray(kl, np.float64)
    p = p / p.sum()
    p = p[p > 0]
    return float(np.exp(-(p * np.log(p)).sum()))


def top_share(kl: np.ndarray, k: int = 3) -> float:
    """Share of the total in the k largest entries."""
    kl = np.sort(np.asarray(kl, np.float64))[::-1]
    return float(kl[:k].sum() / kl.sum())


def episode_dynamics(config: sac.SACConfig, actors: list[sac.Actor], states: np.ndarray) -> dict:
    """Every checkpoint's noise distribution along one episode and its summaries (module docstring)."""
    stats = [noise_stats(config, a, states) for a in actors]
    mean = np.stack([m for m, _ in stats])  # [C, n, W]
    var = np.stack([v for _, v in stats])
    kl = symmetric_kl(mean[0], var[0], mean[-1], var[-1]).mean(0)  # [W]: first vs final, mean over steps
    return {
        "steps": int(states.shape[0]),
        "mean_heatmap": mean.mean(-1).tolist(),  # [C, n]: averaged over latent dimensions
        "var_heatmap": var.mean(-1).tolist(),
        "mean_std_across_checkpoints": mean.std(0).tolist(),  # [n, W]
        "var_std_across_checkpoints": var.std(0).tolist(),
        "kl_per_dimension": kl.tolist(),
        "effective_dimensions": effective_dimensions(kl),
        "top3_share": top_share(kl, 3),
    }


def held_out_episodes(env, spec, policy, agent: sac.SACAgent, seed: int, per_kind: int, max_episodes: int
                      ) -> list[dict]:
    """Up to `per_kind` successful and `per_kind` failed episodes of the final pi_rl (sampled noise),
    each with its inference steps' RL states, from keys of their own."""
    from arli.drivers.host import Engine, cycles
    from arli.loop import host_backend

    key = jax.random.fold_in(jax.random.PRNGKey(seed), 0xA11A)  # no training or evaluation key derives from this
    found: dict[bool, list[dict]] = {True: [], False: []}
    states, ep = [], 0
    for out in cycles(env, Engine(spec, host_backend(policy), agent, act_mode="policy"), key):
        if out.transition is not None:
            states.append(np.asarray(out.transition["obs"]))
        if out.episode_over:
            if states and len(found[out.success]) < per_kind:
                found[out.success].append({"episode": ep, "success": bool(out.success), "states": np.stack(states)})
            states, ep = [], ep + 1
            if ep >= max_episodes or min(len(found[True]), len(found[False])) >= per_kind:
                break
    return found[True] + found[False]


def analyze(run_dir: str | Path, seed_index: int = 0, per_kind: int = 2, max_episodes: int = 64,
            out_dir: str | Path | None = None, command: str | None = None) -> dict:
    """The analysis of one seed of a run (module docstring); writes `analysis.json` and one PNG per
    episode to `out_dir` (default `<run_dir>/analysis`)."""
    from arli import loop, train

    run_dir = Path(run_dir)
    cfg = train.run_config(run_dir)
    paths = checkpoint.kept_checkpoints(run_dir)
    if len(paths) < 2:
        raise ConfigError(f"{run_dir} kept {len(paths)} checkpoint(s); the analysis needs two or more: finetune with "
                          "--keep-checkpoints")
    if not 0 <= seed_index < len(cfg.seeds):
        raise ConfigError(f"--seed-index must be in [0, {len(cfg.seeds)}), the run has seeds {list(cfg.seeds)}")
    env, spec, policy, _, _ = train.setup_batch([cfg])
    template = loop.init_state(cfg, env, spec, jnp.asarray(cfg.seeds[seed_index])).agent
    batched = jax.tree_util.tree_map(lambda x: jnp.stack([x] * len(cfg.seeds)), template.actor)
    actors, iterations, env_steps = [], [], []
    for p in paths:
        tree, m = checkpoint.load(p, batched)
        actors.append(jax.tree_util.tree_map(lambda x: x[seed_index], tree))
        iterations.append(m["iteration"])
        env_steps.append(m["env_steps"][seed_index])
    final = template.replace(actor=actors[-1])
    conf = loop.sac_config(cfg)
    eps = held_out_episodes(env, spec, policy, final, cfg.seeds[seed_index], per_kind, max_episodes)
    if not eps:
        raise ConfigError(f"no episode ended within {max_episodes} held-out episodes; raise --max-episodes")
    result = {
        "run_dir": str(run_dir), "method": cfg.method, "env": cfg.env, "seed": cfg.seeds[seed_index],
        "rl_state": spec.rl_state, "latent_dimensions": spec.w_dim(env.action_dim),
        "checkpoint_iterations": iterations, "checkpoint_env_steps": env_steps, "command": command,
        "machine": checkpoint.machine(),
        "episodes": [{"episode": e["episode"], "success": e["success"], **episode_dynamics(conf, actors, e["states"])}
                     for e in eps],
    }
    out = Path(out_dir) if out_dir else run_dir / "analysis"
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json(out / "analysis.json", result)
    for k, e in enumerate(result["episodes"]):
        plot_episode(e, env_steps, out / f"episode{k}_{'success' if e['success'] else 'failure'}.png",
                     f"{cfg.method} on {cfg.env}, seed {result['seed']}: held-out episode {e['episode']} "
                     f"({'success' if e['success'] else 'failure'})")
    return result


def plot_episode(e: dict, env_steps: list[int], path: Path, title: str) -> None:
    """Mean and variance heatmaps (step x checkpoint), the across-checkpoint std of the mean (step x
    latent dimension) and the first-vs-final symmetric KL per latent dimension."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    labels = [f"{s / 1000:.0f}k" for s in env_steps]
    for ax, key, name in ((axes[0], "mean_heatmap", "noise mean (avg over dims)"),
                          (axes[1], "var_heatmap", "noise variance (avg over dims)")):
        z = np.asarray(e[key])
        lim = {"vmin": -np.abs(z).max(), "vmax": np.abs(z).max(), "cmap": "coolwarm"} if key == "mean_heatmap" else {"cmap": "viridis"}
        im = ax.imshow(z, aspect="auto", **lim)
        ax.set(xlabel="inference step", ylabel="checkpoint (env steps)", title=name)
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        fig.colorbar(im, ax=ax)
    im = axes[2].imshow(np.asarray(e["mean_std_across_checkpoints"]).T, aspect="auto", cmap="magma")
    axes[2].set(xlabel="inference step", ylabel="latent dimension", title="std of the mean across checkpoints")
    fig.colorbar(im, ax=axes[2])
    kl = np.asarray(e["kl_per_dimension"])
    axes[3].bar(np.arange(kl.size), kl)
    axes[3].set(xlabel="latent dimension", ylabel="symmetric KL (first vs final)",
                title=f"eff. dims {e['effective_dimensions']:.1f} of {kl.size}, top 3 {100 * e['top3_share']:.0f}%")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
