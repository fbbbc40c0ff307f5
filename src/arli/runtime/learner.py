"""The online learner: noise-space SAC updates on the episodes the actor records (docs/design.md
sections 6 and 7).

The recorded episodes (`arli.runtime.episodes`, one atomic file each) are the source of truth; the
learner's replay buffer is a cache of them. It polls `<run_dir>/episodes/`, adds every episode it
has not seen to the buffer (in index order), and trains in three phases:

1. warm-up: fewer than `warmup_transitions` transitions; no updates (the actor plays warm-up noise);
2. offline: `offline_steps` gradient steps on what was collected (the paper's real-world recipe:
   1,200 transitions, then 24,000 steps), then pi_rl is published;
3. online: `utd` gradient steps per transition recorded since the online phase began, run in
   blocks of `block_steps` (one compiled program); pi_rl's parameters are published after each block.

The learner trains on s_rl of the size the actor gives it, and for an image env with the pixel
layout the actor derived from its env and delays (`pixel_layout`, from `arli.loop.pixel_sac_config`):
pixel SAC's CNN reads the images where they sit in s_rl. Its replay rows hold those images as
float32, which sizes `buffer_capacity` (`buffer_bytes`).

The checkpoint (`<run_dir>/learner/checkpoint.msgpack`, atomic) holds the agent, the filled rows of
the buffer, the key and the names of the episodes in the buffer; its metadata the sizes of s_rl and
w and the pixel layout, which shape the agent it restores into. It is written when the online phase
begins, every `checkpoint_every_s` and when the learner stops. A learner killed at any moment
(SIGKILL) restarts from it and adds the episodes recorded after it: no transition is lost or added
twice. Transitions past `buffer_capacity` overwrite the oldest, as in any ring buffer.

A publication is a message dict: `session` (changes when a learner starts), `version` (its count of
publications, kept across restarts), `params` (pi_rl's actor leaves as numpy, None before the online
phase), `phase`, `gradient_steps`, `transitions`, `episodes`. Actors take the newest one.

`Learner` is the process-independent shell; `arli.runtime.handles` runs it in a local process
(`local_learner_main`) or as a Ray actor (`RayLearner` here, made remote only when a Ray address is
given).
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from arli import checkpoint, mdp
from arli.agents import dsrl, sac
from arli.config import ConfigError
from arli.data import replay
from arli.runtime import episodes

PHASES = ("warmup", "offline", "online")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """How the online learner trains pi_rl (defaults: the paper's real-world table, docs/design.md section 9)."""

    sac: sac.SACConfig = dsrl.PAPER_REAL_SAC
    """Noise-space SAC hyperparameters (real world: 3 x 128, 10 critics, UTD 20, b_w 0.5)."""
    warmup_transitions: int = 1200
    """Transitions recorded with warm-up noise before any gradient step (real world: 1,200)."""
    offline_steps: int = 24_000
    """Gradient steps on the warm-up data before pi_rl is published (real world: 24,000)."""
    buffer_capacity: int = 100_000
    """Replay capacity in latent transitions (older ones are overwritten beyond it); it takes
    capacity x (2 dim(s_rl) + dim(w) + 3) x 4 bytes of memory (`buffer_bytes`; an image env's s_rl
    holds two 64x64x3 images as floats, ~200 kB a transition), and the checkpoint its filled rows."""
    block_steps: int = 20
    """Gradient steps per compiled call; parameters are published after each block."""
    checkpoint_every_s: float = 60.0
    """Seconds between checkpoints (also written when the online phase begins and at the end)."""
    poll_s: float = 0.05
    """Seconds between looks at the episode directory while there is nothing to train on."""
    log_every_s: float = 5.0
    """Seconds between rows of learner/metrics.jsonl."""
    seed: int = 0
    """Seed of the agent's initialisation and of the minibatch keys."""
    nice: int = 10
    """Niceness added to the learner's own process: on a machine it shares with the robot loop,
    the loop gets the CPU first (0: equal priority)."""
    cores: tuple[int, ...] | None = None
    """CPU cores a local learner process runs on (None: those of the process that starts it)."""

    def __post_init__(self):
        if self.warmup_transitions < 1:
            raise ConfigError(f"warmup_transitions must be >= 1 (updates sample the buffer), got {self.warmup_transitions}")
        if self.offline_steps < 0 or self.block_steps < 1:
            raise ConfigError(f"need offline_steps >= 0 and block_steps >= 1, got {self.offline_steps}, {self.block_steps}")
        if self.buffer_capacity < self.warmup_transitions:
            raise ConfigError("buffer_capacity is below warmup_transitions; raise --learner.buffer-capacity")
        if min(self.checkpoint_every_s, self.poll_s, self.log_every_s) <= 0:
            raise ConfigError("checkpoint_every_s, poll_s and log_every_s must be > 0")


RESUMABLE_CHANGES = ("block_steps", "checkpoint_every_s", "poll_s", "log_every_s", "nice", "cores")
"""Learner fields a resumed run may change; the rest must match its checkpoint."""


@dataclasses.dataclass
class Progress:
    """The learner's counters (saved in the checkpoint's meta)."""

    episodes: list[str] = dataclasses.field(default_factory=list)
    """Names of the episode files in the buffer, in the order they were added."""
    transitions: int = 0
    """Transitions added to the buffer."""
    gradient_steps: int = 0
    """SAC gradient steps taken (offline and online)."""
    offline_steps: int = 0
    """Gradient steps of the offline phase taken."""
    online_start: int | None = None
    """Transitions in the buffer when the online phase began (None: not yet)."""
    online_steps: int = 0
    """Gradient steps of the online phase taken."""
    version: int = 0
    """Publications of pi_rl so far."""


def due(cfg: LearnerConfig, p: Progress) -> tuple[str, int]:
    """The phase and the gradient steps owed now (module docstring): 0 in warm-up, the rest of
    `offline_steps` offline, `utd * (transitions - online_start) - online_steps` online."""
    if p.online_start is None:
        if p.transitions < cfg.warmup_transitions:
            return "warmup", 0
        if p.offline_steps < cfg.offline_steps:
            return "offline", cfg.offline_steps - p.offline_steps
        return "online", 0  # the offline phase is over: the online phase begins now
    return "online", max(0, int(cfg.sac.utd * (p.transitions - p.online_start)) - p.online_steps)


ADD_ROWS = 64
"""Transitions per buffer insert: an episode is added in blocks of this many rows (the last one
padded and masked), so one compiled program serves every episode length."""

_add_in_place = jax.jit(replay.add, donate_argnums=0)
"""`replay.add` that updates the buffer in place (its input is donated) instead of copying it."""


def blocks(n: int) -> list[tuple[int, int]]:
    """(start, rows) of the `ADD_ROWS`-row inserts that add n transitions."""
    return [(i, min(ADD_ROWS, n - i)) for i in range(0, n, ADD_ROWS)]


def pixel_layout(conf: sac.SACConfig) -> dict | None:
    """Where pixel SAC finds its images in s_rl, as JSON (`image_shape`, `image_offsets`); None for
    an MLP on the flat state. What the actor hands its learner beside the sizes of s_rl and w."""
    if not conf.pixels:
        return None
    return {"image_shape": [int(x) for x in conf.image_shape], "image_offsets": [int(x) for x in conf.image_offsets]}


def with_pixels(conf: sac.SACConfig, pixels: dict | None) -> sac.SACConfig:
    """`conf` with a `pixel_layout` filled in (None: `conf` as it is)."""
    if pixels is None:
        return conf
    return dataclasses.replace(conf, image_shape=tuple(pixels["image_shape"]), image_offsets=tuple(pixels["image_offsets"]))


def buffer_bytes(capacity: int, obs_dim: int, w_dim: int) -> int:
    """Memory of a replay buffer of `capacity` latent transitions (float32 s_rl, w, r, mask, discount, s_rl')."""
    return int(capacity) * (2 * int(obs_dim) + int(w_dim) + 3) * 4


def check_buffer_fits(cfg: LearnerConfig, obs_dim: int, w_dim: int, memory: int | None = None) -> None:
    """A ConfigError when the replay buffer would take more than half of this machine's memory
    (`memory` bytes; default: the physical memory), which an image env's s_rl reaches quickly."""
    if memory is None:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    need = buffer_bytes(cfg.buffer_capacity, obs_dim, w_dim)
    if need > memory // 2:
        rows = max(1, (memory // 2) // buffer_bytes(1, obs_dim, w_dim))
        raise ConfigError(f"a replay buffer of {cfg.buffer_capacity} transitions with s_rl of size {obs_dim} takes "
                          f"{need / 2**30:.1f} GiB, more than half of this machine's {memory / 2**30:.1f} GiB; lower "
                          f"--learner.buffer-capacity (at most {rows} here)")


def example_transition(obs_dim: int, w_dim: int) -> dict:
    """One zero transition of the latent MDP (the buffer's row layout)."""
    z = lambda *s: jnp.zeros(s, jnp.float32)
    return mdp.make_transition(z(obs_dim), z(w_dim), z(), z(), z(), z(obs_dim))


def actor_leaves(agent: sac.SACAgent) -> list[np.ndarray]:
    """pi_rl's actor parameters as numpy leaves (what is published)."""
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(agent.actor)]


def with_actor_leaves(agent: sac.SACAgent, leaves: list[np.ndarray]) -> sac.SACAgent:
    """`agent` acting with published actor leaves (shapes checked)."""
    old, treedef = jax.tree_util.tree_flatten(agent.actor)
    if len(old) != len(leaves) or any(np.shape(a) != np.shape(b) for a, b in zip(old, leaves)):
        raise ValueError("published pi_rl parameters do not fit this actor's network; were actor and learner "
                         "started with the same --learner.sac and delays?")
    return agent.replace(actor=jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves]))


def checkpoint_template(cfg: LearnerConfig, meta: dict) -> dict:
    """The pytree a learner checkpoint with this metadata restores into: the agent (its s_rl, w and
    pixel layout), the buffer's filled rows (`buffer_rows`) and the key."""
    obs_dim, w_dim, rows = int(meta["obs_dim"]), int(meta["w_dim"]), int(meta.get("buffer_rows", 0))
    buffer = replay.create(example_transition(obs_dim, w_dim), max(rows, 1))
    buffer = buffer.replace(data=jax.tree_util.tree_map(lambda x: x[:rows], buffer.data))
    agent = sac.create(jax.random.PRNGKey(0), with_pixels(cfg.sac, meta.get("pixels")), obs_dim, w_dim)
    return {"agent": agent, "buffer": buffer, "rng": jax.random.PRNGKey(0)}


def load_agent(cfg: LearnerConfig, run_dir: str | Path) -> sac.SACAgent:
    """pi_rl (actor and critics) as the learner of `run_dir` last checkpointed it."""
    ckpt = Path(run_dir) / "learner" / "checkpoint.msgpack"
    if not ckpt.exists():
        raise ConfigError(f"no learner checkpoint at {ckpt}: pass the directory of an `arli online` run whose learner "
                          "has saved (it does every checkpoint_every_s and at the end of a session)")
    tree, _ = checkpoint.load(ckpt, lambda meta: checkpoint_template(cfg, meta), config=cfg,
                              may_differ=RESUMABLE_CHANGES, from_meta=True)
    return tree["agent"]


def params_digest(leaves: list[np.ndarray] | None) -> float | None:
    """A float that changes with the parameters (sum of |x| over all leaves)."""
    return None if leaves is None else float(sum(np.abs(np.asarray(x, np.float64)).sum() for x in leaves))


class Learner:
    """The learner's state and its loop (module docstring); `pixels` is the actor's `pixel_layout`
    of s_rl (None: vector observations)."""

    def __init__(self, cfg: LearnerConfig, run_dir: str | Path, obs_dim: int, w_dim: int, pixels: dict | None = None):
        self.cfg, self.run_dir, self.obs_dim, self.w_dim = cfg, Path(run_dir), int(obs_dim), int(w_dim)
        self.sac = with_pixels(cfg.sac, pixels)
        self.dir = self.run_dir / "learner"
        self.ckpt = self.dir / "checkpoint.msgpack"
        self.metrics_path = self.dir / "metrics.jsonl"
        check_buffer_fits(cfg, self.obs_dim, self.w_dim)
        root = jax.random.PRNGKey(cfg.seed)
        self.agent = sac.create(jax.random.fold_in(root, 0), self.sac, self.obs_dim, self.w_dim)
        self.buffer = replay.create(example_transition(self.obs_dim, self.w_dim), cfg.buffer_capacity)
        self.rng = jax.random.fold_in(root, 1)
        self.progress = Progress()
        self.session = uuid.uuid4().hex[:12]
        self.restored: dict | None = None  # meta of the checkpoint this learner started from
        self.last_metrics: dict[str, float] = {}
        self._seen: set[str] = set()
        self._t_ckpt = self._t_log = time.monotonic()
        self._t0, self._steps0 = time.monotonic(), 0

    # ---- state -------------------------------------------------------------------------------
    def _tree(self) -> dict:
        return {"agent": self.agent, "buffer": self.buffer, "rng": self.rng}

    def save(self) -> None:
        """Atomically checkpoint the agent, the buffer's filled rows, the key and the progress."""
        rows = int(self.buffer.size)
        data = jax.tree_util.tree_map(lambda x: x[:rows], self.buffer.data)
        tree = {"agent": self.agent, "buffer": self.buffer.replace(data=data), "rng": self.rng}
        meta = {"progress": dataclasses.asdict(self.progress), "buffer_rows": rows, "obs_dim": self.obs_dim,
                "w_dim": self.w_dim, "pixels": pixel_layout(self.sac), "session": self.session, "saved_at": time.time()}
        checkpoint.save(self.ckpt, tree, meta, config=self.cfg)
        self._t_ckpt = time.monotonic()

    def open(self) -> bool:
        """Restore the checkpoint if there is one (True) and check it fits this run."""
        if not self.ckpt.exists():
            return False
        meta = checkpoint.read_meta(self.ckpt)
        if (meta.get("obs_dim"), meta.get("w_dim")) != (self.obs_dim, self.w_dim):
            raise ConfigError(
                f"{self.ckpt} holds pi_rl for s_rl of size {meta.get('obs_dim')} and w of size {meta.get('w_dim')}, this "
                f"run has {self.obs_dim} and {self.w_dim}: resume with the delays (d) and method it was recorded with "
                "(see timing.json beside it) or start a new run directory")
        if meta.get("pixels") != pixel_layout(self.sac):
            raise ConfigError(
                f"{self.ckpt} holds pi_rl reading images at {meta.get('pixels')} of s_rl, this run at "
                f"{pixel_layout(self.sac)}: resume on the env and with the delays it was recorded with, or start a "
                "new run directory")
        rows = int(meta.get("buffer_rows", 0))
        full = self._tree()
        trimmed = {**full, "buffer": self.buffer.replace(data=jax.tree_util.tree_map(lambda x: x[:rows], self.buffer.data))}
        tree, meta = checkpoint.load(self.ckpt, trimmed, config=self.cfg, may_differ=RESUMABLE_CHANGES)
        data = jax.tree_util.tree_map(lambda z, x: z.at[:rows].set(x), self.buffer.data, tree["buffer"].data)
        self.agent, self.rng = tree["agent"], tree["rng"]
        self.buffer = tree["buffer"].replace(data=data)
        self.progress = Progress(**{**meta["progress"], "episodes": list(meta["progress"]["episodes"])})
        self._seen = set(self.progress.episodes)
        self.restored = meta
        self._t0, self._steps0 = time.monotonic(), self.progress.gradient_steps  # the rate counts this session's steps
        return True

    # ---- data ----------------------------------------------------------------------------------
    def _add(self, trans: dict[str, np.ndarray]) -> None:
        for start, k in blocks(int(trans["rewards"].shape[0])):
            part = {key: np.zeros((ADD_ROWS,) + v.shape[1:], np.float32) for key, v in trans.items()}
            for key, v in trans.items():
                part[key][:k] = v[start:start + k]
            self.buffer = _add_in_place(self.buffer, part, np.arange(ADD_ROWS) < k)

    def ingest(self) -> int:
        """Add every recorded episode not yet in the buffer, by index; returns the transitions added."""
        added = 0
        for path in episodes.list_episodes(self.run_dir):
            if path.name in self._seen:
                continue
            ep = episodes.read(path)
            t = ep.transitions()
            if t["obs"].shape[1:] != (self.obs_dim,) or t["actions"].shape[1:] != (self.w_dim,):
                raise ConfigError(
                    f"{path} has s_rl of size {t['obs'].shape[1:]} and w of size {t['actions'].shape[1:]}, the learner "
                    f"trains on ({self.obs_dim},) and ({self.w_dim},): it was recorded with other delays or another "
                    "method; keep one configuration per run directory")
            if ep.num_transitions:
                self._add(t)
            self._seen.add(path.name)
            self.progress.episodes.append(path.name)
            self.progress.transitions += ep.num_transitions
            added += ep.num_transitions
        return added

    # ---- training ------------------------------------------------------------------------------
    def warm(self) -> None:
        """Compile the update block (and a buffer insert) before the actor starts; nothing changes."""
        jax.block_until_ready(sac.update_from_buffer(self.agent, self.buffer, self.rng, self.cfg.block_steps))
        z = {k: np.zeros((ADD_ROWS,) + np.shape(v), np.float32)
             for k, v in example_transition(self.obs_dim, self.w_dim).items()}
        self.buffer = jax.block_until_ready(_add_in_place(self.buffer, z, np.zeros(ADD_ROWS, bool)))  # adds nothing

    def train_block(self, phase: str) -> dict[str, float]:
        """One compiled block of `block_steps` gradient steps, counted in `phase`."""
        self.rng, key = jax.random.split(self.rng)
        self.agent, metrics = sac.update_from_buffer(self.agent, self.buffer, key, self.cfg.block_steps)
        n = self.cfg.block_steps
        p = self.progress
        p.gradient_steps += n
        if phase == "offline":
            p.offline_steps += n
        else:
            p.online_steps += n
        self.last_metrics = {f"learner/{k}": float(v) for k, v in metrics.items()}
        return self.last_metrics

    def step(self) -> tuple[str, bool]:
        """Whatever is due now: start the online phase, or one block of updates; (phase, published)."""
        phase, owed = due(self.cfg, self.progress)
        p = self.progress
        if phase == "online" and p.online_start is None:  # warm-up and offline steps are done
            p.online_start = p.transitions
            p.version += 1
            self.save()
            return phase, True
        if owed <= 0:
            return phase, False
        self.train_block(phase)
        if phase == "online":
            p.version += 1
            return phase, True
        return phase, False

    def message(self) -> dict[str, Any]:
        """The current publication (module docstring)."""
        p = self.progress
        online = p.online_start is not None
        return {"session": self.session, "version": p.version, "params": actor_leaves(self.agent) if online else None,
                "phase": due(self.cfg, p)[0], "gradient_steps": p.gradient_steps, "transitions": p.transitions,
                "episodes": len(p.episodes), "restored_episodes": len((self.restored or {}).get("progress", {}).get("episodes", [])),
                "pid": os.getpid(), "cores": sorted(os.sched_getaffinity(0))}

    def log(self, phase: str) -> None:
        """Append one row to learner/metrics.jsonl."""
        now = time.monotonic()
        p = self.progress
        rate = (p.gradient_steps - self._steps0) / max(now - self._t0, 1e-9)
        rec = {"time": time.time(), "learner/phase": phase, "learner/gradient_steps": p.gradient_steps,
               "learner/transitions": p.transitions, "learner/episodes": len(p.episodes), "learner/version": p.version,
               "learner/buffer_size": int(self.buffer.size), "learner/updates_per_s": rate, **self.last_metrics}
        self.dir.mkdir(parents=True, exist_ok=True)
        checkpoint.append_jsonl(self.metrics_path, rec)
        self._t_log = now

    def run(self, stop: Callable[[], bool], publish: Callable[[dict | None], None]) -> dict:
        """Ingest, train and publish until `stop()`; then add what was recorded, checkpoint and
        return the progress. `publish(None)` retries a publication the actor has not taken yet."""
        phase = due(self.cfg, self.progress)[0]
        while not stop():
            new = self.ingest()
            phase, published = self.step()
            if published or new:
                publish(self.message())
            else:
                publish(None)
            now = time.monotonic()
            if now - self._t_log >= self.cfg.log_every_s:
                self.log(phase)
            if now - self._t_ckpt >= self.cfg.checkpoint_every_s:
                self.save()
            if not published and due(self.cfg, self.progress)[1] <= 0:
                time.sleep(self.cfg.poll_s)
        self.ingest()
        self.save()
        self.log(due(self.cfg, self.progress)[0])
        return dataclasses.asdict(self.progress)


def yield_cpu(cfg: LearnerConfig) -> None:
    """Lower this (learner) process's priority by `cfg.nice` and move it to `cfg.cores`."""
    if cfg.nice:
        os.nice(cfg.nice)
    if cfg.cores:
        os.sched_setaffinity(0, set(cfg.cores))


class RayLearner:
    """The learner as a Ray actor (made remote by `arli.runtime.online`): `run` trains in one thread
    while `latest`, `put_episode` and `stop` are served in others (max_concurrency >= 3)."""

    def __init__(self, cfg: LearnerConfig, run_dir: str, obs_dim: int, w_dim: int, pixels: dict | None = None):
        yield_cpu(cfg)
        self.learner = Learner(cfg, run_dir, obs_dim, w_dim, pixels)
        self.learner.open()
        self.learner.ingest()
        self.learner.warm()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._msg = self.learner.message()

    def _publish(self, msg: dict | None) -> None:
        if msg is not None:
            with self._lock:
                self._msg = msg

    def run(self) -> dict:
        """Train until `stop`; returns the progress."""
        return self.learner.run(self._stop.is_set, self._publish)

    def latest(self, have: tuple[str, int] | None = None) -> dict | None:
        """The newest publication, or None if it is `have` (session, version)."""
        with self._lock:
            msg = self._msg
        return None if have == (msg["session"], msg["version"]) else msg

    def put_episode(self, name: str, data: bytes) -> bool:
        """Store an episode the actor sent (its run directory may be on another machine)."""
        return episodes.put(self.learner.run_dir, name, data)

    def stop(self) -> None:
        """Finish: the running `run` adds what was recorded, checkpoints and returns."""
        self._stop.set()
