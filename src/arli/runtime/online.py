"""Online RL at the wall clock: the robot loop as actor, SAC in a learner process (docs/design.md section 7).

The actor is `arli.runtime.realtime` against a robot (here `SimulatedRobot`, behind a success
`LabeledRobot`): its inference worker chooses every chunk's noise `w` with warm-up noise until the
learner publishes pi_rl, then with pi_rl. Between two decisions, never during one, it takes the
learner's newest publication (`OnlineActor.before_decision`, a hook of the runtime), so each chunk is decided by one
set of parameters, recorded as the decision's `param_version`. Every episode is written atomically
to `<run_dir>/episodes/` (`arli.runtime.episodes`) by a writer thread, off the control loop.

On an image env (`aloha/transfer_cube`) the robot observes the env's `view` (its camera image, then
the joint state) and pi_rl is pixel SAC, configured from the env and the delays by the simulated
loop's own function (`arli.loop.pixel_sac_config`): the actor builds its pi_rl with it, hands the
pixel layout to the learner beside the sizes of s_rl and w, and the learner's checkpoint records it.

The learner (`arli.runtime.learner`) runs in its own process (`arli.runtime.handles`): by default a
local one (multiprocessing, spawn context; publications come back on a pipe, the run directory is
shared), restarted from its checkpoint if it dies; with `ray_address` a Ray actor (it may run on
another machine: the actor also sends it each episode file). The learner starts once the delays
are known (measured or given), and the robot's first episode starts once the learner is ready.

Run directory (`runs/online/<name>` by default; `arli online --resume` continues it):
    config.json         the resolved `OnlineConfig`, package version, git commit
    timing.json         H, e, d, d_rl, mode, rate the run was recorded with (a resume keeps them)
    episodes/           one `<index>.npz` per episode: the source of truth
    learner/            checkpoint.msgpack (agent + buffer), metrics.jsonl
    actor/sessions.jsonl one report per session (timing, syncs, deadline misses)
    summary.json        success per episode, successes per hour of the last 20, learner progress
"""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Callable, Literal

import jax
import jax.numpy as jnp

from arli import checkpoint, loop, presets
from arli.agents import dsrl, sac
from arli.agents.dsrl import NoiseConfig
from arli.config import ConfigError, Timing
from arli.envs.base import Env, view_image_shape
from arli.methods import get_method
from arli import mdp
from arli.policies.rtc import RTCConfig
from arli.runtime import episodes, learner as L, realtime
from arli.runtime import session as session_
from arli.runtime.handles import LocalLearner, RayLearnerHandle
from arli.runtime.labels import LabeledRobot, make_labeler
from arli.runtime.robot import Observation


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """One online run on a robot (defaults: the paper's real-world learner table, docs/design.md section 9)."""

    env: str = "kinetix/l/mjc_swimmer"
    """Task the simulated robot runs."""
    env_action_noise: float = 0.0
    """Gaussian action noise of a Kinetix level (RTC's benchmark: 0.1)."""
    robot: str | None = None
    """`module:factory` of a LeRobot robot (`arli.runtime.lerobot`) run instead of the simulated
    --env (which then only names the shipped base policy); label episodes by key or callback."""
    base_policy: str | None = None
    """A flow policy file (default: the one shipped for --env); unused with --server."""
    server: str | None = None
    """`host:port` of an `arli serve` that holds the base policy (a VLA on a GPU box); default: in this process."""
    server_timeout_s: float = 10.0
    """Seconds a reply of --server may take before the connection counts as lost (then reconnects)."""
    api_key: str | None = None
    """API key --server expects (`Authorization: Api-Key <key>`)."""
    backbone_latency_ms: float = 0.0
    """Added to every encode (on this side of --server too): emulates a VLA backbone (80 ms at 50 Hz is d = 4)."""
    method: Literal["sync", "dsrl", "dsrl_rtc", "arli_actions", "arli_actions_rtc", "arli_state", "arli_state_rtc", "arli",
                    "arli_rtc"] = "arli"
    """How pi_rl acts (arli.methods): sync DSRL, async DSRL (+RTC), ARLI and its ablations."""
    rl_obs: Literal["all", "varying"] = "all"
    """Observation features pi_rl and the critic see: all, or only those that vary over the base
    policy's demonstrations (recorded in its file; the CPU pruning of docs/design.md section 9)."""
    e: int = 4
    """Execute horizon (actions used per chunk); H comes from the base policy."""
    d: int | None = None
    """Inference delay in control ticks (None: measured on the first session, then kept)."""
    d_rl: int | None = None
    """Ticks between pi_rl and the chunk being played (None: measured)."""
    rate_hz: float = 50.0
    """Control rate in Hz."""
    duration_s: float = 600.0
    """Wall-clock length of this session after calibration, in seconds."""
    margin_ticks: int = 1
    """Ticks added to the measured delays."""
    calibration_calls: int = 100
    """Inference calls timed to measure d and d_rl."""
    noise: NoiseConfig = dsrl.PAPER_REAL_NOISE
    """Noise parametrisation and warm-up noise (real world: N(0, 1) clipped to +-0.5)."""
    rtc: RTCConfig = RTCConfig("exp", 10.0)
    """RTC guidance of the *_rtc methods (real world: beta 10)."""
    reward: Literal["dsrl", "sum"] = "dsrl"
    """Latent-MDP reward: dsrl (-1 per chunk, 0 at success) or the summed env reward."""
    gamma: float = 0.999
    """Per-step discount (a chunk transition is discounted by gamma ** steps)."""
    learner: L.LearnerConfig = L.LearnerConfig()
    """SAC, warm-up and offline steps, buffer and checkpoints of the learner."""
    labeler: Literal["env", "key", "callback"] = "env"
    """Success from the env, a key press (s / f on stdin) or a Python callable (`run_online(success_fn=)`)."""
    max_episode_s: float | None = None
    """End an episode as a time-out after this many seconds (None: when the robot says so)."""
    ray_address: str | None = None
    """Run the learner as a Ray actor ("local", "auto", "ray://host:port"); None: a local process."""
    learner_num_gpus: float = 0.0
    """GPUs the Ray learner asks for."""
    split_cores: bool = False
    """The actor keeps the first CPU core this process may use and a local learner gets the others
    (needs two or more): on a machine both share, the robot loop never waits for the learner's threads."""
    learner_restarts: int = 3
    """Times a learner that dies is restarted from its checkpoint during a session."""
    startup_timeout_s: float = 600.0
    """Seconds to wait for the learner to be ready (its compilation included)."""
    verbose: bool = True
    """Print a line per episode."""
    seed: int = 0
    """Seed of the robot's env and of the actor's noise (each session draws its own from it)."""

    def __post_init__(self):
        if get_method(self.method).residual:
            raise ConfigError("the online runtime steers noise (DSRL/ARLI); residual RL runs in the simulator only")
        if (self.d is None) != (self.d_rl is None):
            raise ConfigError("set both d and d_rl, or neither (both measured)")
        if self.duration_s <= 0 or self.e < 1:
            raise ConfigError(f"need duration_s > 0 and e >= 1, got {self.duration_s}, {self.e}")
        if self.robot is not None and self.labeler == "env":
            raise ConfigError("a LeRobot robot has no success signal of its own: pass --labeler key (s / f on stdin) "
                              "or callback")
        if self.server is not None and self.rl_obs != "all":
            raise ConfigError("rl_obs='varying' reads the base policy file, which stays on the server with --server; "
                              "use --rl-obs all")
        if self.max_episode_s is not None and self.max_episode_s <= 0:
            raise ConfigError(f"max_episode_s must be > 0 or None, got {self.max_episode_s}")


RESUMABLE_CHANGES = ("duration_s", "labeler", "server", "server_timeout_s", "api_key", "max_episode_s", "ray_address", "learner_num_gpus", "learner_restarts",
                     "split_cores",
                     "startup_timeout_s", "verbose", "calibration_calls", "margin_ticks",
                     *(f"learner.{k}" for k in L.RESUMABLE_CHANGES))
"""Fields a resumed run may change (`learner.*` as dotted names); everything else must match."""

_DEBUG_SAC = sac.SACConfig(hidden=32, depth=2, num_critics=2, batch_size=32, utd=2, b_w=0.5)

PRESETS: dict[str, OnlineConfig] = {
    # The paper's real-world table: H 50 / e 20, d 10 / d_rl 7, RTC beta 10, 3 x 128 nets, UTD 20,
    # b_w 0.5, warm-up 1,200 transitions of N(0, 1) clipped to 0.5, 24,000 offline steps. Needs a
    # base policy with H = 50 (pass --base-policy); the delays are measured unless given.
    "paper_real": OnlineConfig(e=20, learner=L.LearnerConfig()),
    # The same learner recipe on the simulated Kinetix swimmer (shipped policy, H 8, e 4) with the
    # env's action noise 0.1 and an emulated 40 ms backbone (d = 4 measured at 50 Hz); the benchmark's setting.
    "kinetix_real": OnlineConfig(env="kinetix/l/mjc_swimmer", env_action_noise=0.1, backbone_latency_ms=40.0, e=4,
                                 rtc=RTCConfig("exp", 5.0)),
    # kinetix_real sized for a 2-core CPU (docs/design.md section 9): 2 critics and UTD 4 (12.5
    # transitions/s need 50 gradient steps/s), 600 warm-up transitions and 2,400 offline steps (the
    # real-world table's 20 steps per warm-up transition cut to UTD 4); the actor on one core, the
    # learner on the other.
    "kinetix_real_cpu": OnlineConfig(env="kinetix/l/mjc_swimmer", env_action_noise=0.1, backbone_latency_ms=40.0, e=4,
                                     rtc=RTCConfig("exp", 5.0), split_cores=True,
                                     learner=L.LearnerConfig(sac=dataclasses.replace(dsrl.PAPER_REAL_SAC, num_critics=2, utd=4),
                                                             warmup_transitions=600, offline_steps=2400)),
    # AlohaTransferCube (pixel SAC on the 64x64 top image and the joint state) sized for a 2-core
    # CPU: the simulator's cpu_aloha networks (3 x 128, a CNN of 4 x 16 filters whose first two
    # convolutions have stride 2, 2 critics, batch 128, b_w 2), noise (repeated, warm-up N(0, 0.3)),
    # RTC beta 1 and timing (H 50 from the shipped policy, e 25, d 20 / d_rl 10 given). UTD 1, not 2:
    # a gradient step takes ~0.5 s on a core shared with another job, and at 50 Hz and e 25 the
    # robot records 2 transitions/s; 400 warm-up transitions, then 400 offline steps. Blocks of 4
    # steps: a pixel block is unrolled (`sac.PIXEL_UNROLL`), and 4 compile in ~40 s there, the
    # default 20 in ~140 s. Each replay row holds four images as floats (s_rl and s_rl', ~200 kB):
    # 4,000 rows take 0.8 GB, and the checkpoint, written every 5 minutes, its filled rows. The
    # actor and the robot's renderer on one core, the learner on the other.
    "aloha_real_cpu": OnlineConfig(env="aloha/transfer_cube", e=25, d=20, d_rl=10, noise=dsrl.PAPER_ALOHA_NOISE,
                                   rtc=RTCConfig("exp", 1.0), split_cores=True,
                                   learner=L.LearnerConfig(sac=dataclasses.replace(presets.PRESETS["cpu_aloha"].sac, utd=1),
                                                           warmup_transitions=400, offline_steps=400, buffer_capacity=4_000,
                                                           block_steps=4, checkpoint_every_s=300.0)),
    # Seconds on the toy task: tiny nets, 16 warm-up transitions, 20 offline steps.
    "debug_toy": OnlineConfig(env="toy", e=4, d=4, d_rl=1, duration_s=6.0, rtc=RTCConfig("exp", 5.0),
                              learner=L.LearnerConfig(sac=_DEBUG_SAC, warmup_transitions=16, offline_steps=20,
                                                      buffer_capacity=10_000, block_steps=4, checkpoint_every_s=2.0,
                                                      log_every_s=1.0)),
}


PRESET_DOCS = {
    "paper_real": "the paper's real-world table (H 50 / e 20, 1,200 warm-up transitions clipped to 0.5, 24k offline steps)",
    "kinetix_real": "the real-world learner recipe on the simulated Kinetix swimmer with a 40 ms emulated backbone (d = 4 at 50 Hz)",
    "kinetix_real_cpu": "kinetix_real for a 2-core CPU: 2 critics, UTD 4, 600 warm-up transitions, 2,400 offline steps, split cores",
    "aloha_real_cpu": "pixel SAC on the simulated AlohaTransferCube for a 2-core CPU: cpu_aloha's networks and timing "
                      "(H 50 / e 25, d 20 / d_rl 10), UTD 1, 400 warm-up transitions, 400 offline steps, split cores",
    "debug_toy": "seconds on the toy task (tiny nets, 16 warm-up transitions, 20 offline steps)",
}
"""One line per preset (the CLI's subcommand help)."""


def get_preset(name: str) -> OnlineConfig:
    """An online preset by name, with the list of names on error."""
    if name not in PRESETS:
        raise ConfigError(f"unknown online preset {name!r}; available: {', '.join(PRESETS)}")
    return PRESETS[name]


def online_spec(cfg: OnlineConfig, H: int, rl_features: tuple[int, ...] | None = None) -> mdp.RolloutSpec:
    """The method's rollout spec with placeholder delays (the wall clock measures or sets them)."""
    return mdp.method_spec(cfg.method, Timing.placeholder(H, cfg.e, get_method(cfg.method).mode), rtc=cfg.rtc,
                           noise=cfg.noise, reward=cfg.reward, gamma=cfg.gamma, b_w=cfg.learner.sac.b_w,
                           rl_features=rl_features)


def pi_rl_config(cfg: OnlineConfig, env: Env | None, spec: mdp.RolloutSpec) -> sac.SACConfig:
    """pi_rl's SAC config under `spec` on a robot that runs `env` (None: a robot of its own, whose
    observations are vectors): the learner's, with an image env's pixel layout filled in as the
    simulated loop fills it (`arli.loop.pixel_sac_config`)."""
    return cfg.learner.sac if env is None else loop.pixel_sac_config(cfg.learner.sac, env, spec)


def rl_features(cfg: OnlineConfig) -> tuple[int, ...] | None:
    """The observation indices pi_rl sees: None (all) or the base policy's varying features."""
    if cfg.rl_obs == "all":
        return None
    from arli.envs import registry
    from arli.policies import flow

    _, meta = flow.load_policy(registry.base_policy_path(cfg.env, cfg.base_policy))
    return mdp.rl_features(cfg.rl_obs, meta, cfg.base_policy or cfg.env)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def check_resume(saved: dict, cfg: OnlineConfig) -> None:
    """A ConfigError naming the fields that differ from the saved config (beyond RESUMABLE_CHANGES)."""
    now = _flat(json.loads(json.dumps(dataclasses.asdict(cfg), default=str)))
    old = _flat(json.loads(json.dumps(saved, default=str)))
    diff = sorted(k for k in set(now) | set(old) if now.get(k) != old.get(k) and k not in RESUMABLE_CHANGES)
    if diff:
        raise ConfigError(f"this run directory was recorded with other settings ({', '.join(diff)} differ); resume with "
                          "the same preset and overrides, or start a new --run-dir")


# ---- the actor -----------------------------------------------------------------------------------
class EpisodeWriter:
    """Writes episodes (and hands them to the learner) on a thread of its own, in order."""

    def __init__(self, run_dir: Path, send: Callable[[str, bytes], None]):
        self.run_dir, self.send = run_dir, send
        self.q: queue.Queue = queue.Queue()
        self.written: list[str] = []
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="arli-episode-writer", daemon=True)
        self._thread.start()

    def submit(self, ep: episodes.Episode) -> None:
        self.q.put(ep)

    def _loop(self) -> None:
        while (ep := self.q.get()) is not None:
            try:
                path = episodes.write(self.run_dir, ep)
                self.written.append(path.name)
                self.send(path.name, path.read_bytes())
            except BaseException as err:  # reported by close()
                self.error = err

    def close(self) -> None:
        """Write what was submitted; raise if a write failed."""
        self.q.put(None)
        self._thread.join()
        if self.error is not None:
            raise RuntimeError(f"recording an episode failed: {self.error!r}") from self.error


HEAVY = ("s_rl", "w", "obs_b", "intermediate", "obs_rl")


def newer(have: tuple[str, int] | None, key: tuple[str, int]) -> bool:
    """Whether publication `key` = (learner session, version) replaces the parameters in use: any
    from a new learner session (a restarted learner counts from its checkpoint, possibly below what
    the actor saw), a higher version from the same one."""
    return have is None or key[0] != have[0] or key[1] > have[1]


class OnlineActor:
    """What an online actor adds to the wall-clock runtime, as its hooks (`hooks()`): at the start, the
    learner and pi_rl's program; before each decision, the learner's newest pi_rl; after each
    episode, its record (module docstring)."""

    def __init__(self, learner, writer: EpisodeWriter, first_index: int, meta: dict, obs_dim: int,
                 start: Callable[[realtime.Runtime], sac.SACAgent], verbose: bool = True):
        self.learner, self.writer, self._start = learner, writer, start
        self.next_index, self.meta, self.obs_dim, self.verbose = first_index, meta, obs_dim, verbose
        self.rt: realtime.Runtime | None = None
        self.template: sac.SACAgent | None = None
        self.syncs = 0
        self.first_digest = self.last_digest = None
        self.learner_status: dict[str, Any] = {}
        self.records: list[dict] = []
        self._have: tuple[str, int] | None = None
        self._misses = 0

    def hooks(self) -> realtime.Hooks:
        return realtime.Hooks(on_start=self.on_start, before_decision=self.before_decision, on_episode=self.on_episode)

    @property
    def param_version(self) -> int:
        return self.rt.param_version if self.rt is not None else 0

    def on_start(self, rt: realtime.Runtime) -> None:
        """Start the learner (`start(rt)` returns pi_rl's template agent) and act with its first publication."""
        self.rt = rt
        self.template = self._start(rt)

    def apply(self, msg: dict | None) -> bool:
        """Act with a publication's parameters if they are newer than those in use (True)."""
        if msg is None:
            return False
        self.learner_status = {k: msg.get(k) for k in ("session", "version", "phase", "gradient_steps", "transitions",
                                                       "episodes", "pid", "cores")}
        if msg["params"] is None:
            return False
        key = (msg["session"], msg["version"])
        if not newer(self._have, key):
            return False
        self.rt.engine.set_policy(L.with_actor_leaves(self.template, msg["params"]), "policy")
        self._have, self.rt.param_version = key, int(msg["version"])
        self.syncs += 1
        self.last_digest = L.params_digest(msg["params"])
        if self.first_digest is None:
            self.first_digest = self.last_digest
        return True

    def before_decision(self, rt: realtime.Runtime) -> None:
        """Take the learner's newest parameters (chunk boundaries only: the worker calls this
        before each decision)."""
        self.apply(self.learner.poll())

    def on_episode(self, rt: realtime.Runtime, ep: dict, last: Observation, finished: bool) -> None:
        """Record an episode the runtime closed (its transitions and decisions) and hand it to the learner."""
        T, eng = rt.T, rt.engine
        misses = eng.counts["deadline_misses"] - self._misses
        self._misses = eng.counts["deadline_misses"]
        versions = [d["param_version"] for d in ep["decisions"]]
        meta = {**self.meta, "success": bool(last.success and finished), "done": bool(last.done and finished),
                "truncated": bool(last.truncated and finished), "finished": bool(finished),
                "label_source": getattr(rt.robot, "label_source", "env") if finished else "none",
                "steps": int(last.step), "duration_s": last.step / rt.config.rate_hz, "ended_at": time.time(),
                "env_reward": float(last.reward), "rate_hz": rt.config.rate_hz,
                "timing": dataclasses.asdict(T), "deadline_misses": int(misses),
                "policy_decisions": int(sum(v > 0 for v in versions))}
        record = episodes.from_decisions(self.next_index, ep["decisions"], ep["transitions"], meta, self.obs_dim,
                                         eng.A, T.d, eng.spec.rl_state_dim(self.obs_dim, eng.A), eng.w_dim)
        self.writer.submit(record)
        self.records.append({k: record.meta[k] for k in ("index", "success", "finished", "duration_s", "steps")})
        for d in ep["decisions"]:  # recorded: keep the counters, drop the arrays
            for k in HEAVY:
                d.pop(k, None)
        ep["transitions"] = []
        if self.verbose and finished:
            s = self.learner_status
            print(f"[arli online] episode {self.next_index}: {'success' if meta['success'] else 'failure'} "
                  f"({meta['label_source']}), {meta['steps']} steps, {record.num_transitions} transitions, "
                  f"pi_rl v{max(versions, default=0)}; learner {s.get('phase', '?')}, {s.get('gradient_steps', 0)} steps",
                  flush=True)
        self.next_index += 1


def trained_policy(run_dir: str | Path) -> tuple[OnlineConfig, dict, sac.SACAgent]:
    """An `arli online` run's config, recorded timing (H, e, d, d_rl) and trained pi_rl (its learner's
    last checkpoint), to play it (`arli robot --run-dir`)."""
    from arli.config import from_dict

    run_dir = Path(run_dir)
    for name in ("config.json", "timing.json"):
        if not (run_dir / name).is_file():
            raise ConfigError(f"{run_dir} is not an `arli online` run directory (no {name}); pass the --run-dir an "
                              "online run wrote")
    cfg = from_dict(OnlineConfig, json.loads((run_dir / "config.json").read_text())["config"])
    timing = json.loads((run_dir / "timing.json").read_text())
    return cfg, timing, L.load_agent(cfg.learner, run_dir)


def _session_seed(seed: int, first_index: int) -> int:
    """Each session's robot and noise seed (a resumed run does not replay its episodes)."""
    return int(seed) * 1_000_003 + int(first_index)


def run_online(cfg: OnlineConfig, run_dir: str | Path, resume: bool = False,
               success_fn: Callable[[Observation], bool | None] | None = None) -> dict:
    """One actor session with its learner (module docstring); returns the summary (summary.json)."""
    run_dir = Path(run_dir)
    cfg_path, timing_path = run_dir / "config.json", run_dir / "timing.json"
    if cfg_path.exists():
        if not resume:
            raise ConfigError(f"{run_dir} already holds an online run; pass --resume to continue it or choose another --run-dir")
        check_resume(json.loads(cfg_path.read_text())["config"], cfg)
    elif resume and run_dir.exists():
        print(f"[arli online] no config.json in {run_dir}; starting a new run", flush=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json(cfg_path, checkpoint.config_record(cfg))

    first_index = episodes.next_index(run_dir)
    seed = _session_seed(cfg.seed, first_index)
    inner, backend = session_.open_session(session_.Session(
        env=cfg.env, env_action_noise=cfg.env_action_noise, robot=cfg.robot, base_policy=cfg.base_policy,
        server=cfg.server, server_timeout_s=cfg.server_timeout_s, api_key=cfg.api_key,
        backbone_latency_ms=cfg.backbone_latency_ms, seed=seed))
    m = backend.metadata
    spec = online_spec(cfg, m.H, rl_features(cfg))
    env = getattr(inner, "env", None)  # a simulated robot's env, whose observations it gives
    pi_rl_config(cfg, env, spec)  # refuses what pixel SAC cannot read before anything starts
    d, d_rl = cfg.d, cfg.d_rl
    if timing_path.exists():
        rec = json.loads(timing_path.read_text())
        if d is not None and (d, d_rl) != (rec["d"], rec["d_rl"]):
            raise ConfigError(f"{run_dir} was recorded with d={rec['d']}, d_rl={rec['d_rl']} (pi_rl's state depends on "
                              f"d); resume without --d/--d-rl or with those values")
        d, d_rl = rec["d"], rec["d_rl"]
    rcfg = realtime.RealtimeConfig(rate_hz=cfg.rate_hz, duration_s=cfg.duration_s, d=d, d_rl=d_rl,
                                   margin_ticks=cfg.margin_ticks, calibration_calls=cfg.calibration_calls, seed=seed)
    max_steps = None if cfg.max_episode_s is None else max(1, int(round(cfg.max_episode_s * cfg.rate_hz)))
    robot = LabeledRobot(inner, make_labeler(cfg.labeler, success_fn), max_steps)
    learner_cfg, all_cpus = cfg.learner, None
    if cfg.split_cores and not cfg.ray_address:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) < 2:
            raise ConfigError(f"split_cores needs two or more CPU cores, this process may use {cpus}; drop --split-cores")
        all_cpus, learner_cfg = set(cpus), dataclasses.replace(cfg.learner, cores=tuple(cpus[1:]))
        os.sched_setaffinity(0, {cpus[0]})  # the actor's threads; the learner process moves to the others
    handle = (RayLearnerHandle(learner_cfg, run_dir, cfg.ray_address, cfg.learner_num_gpus, cfg.learner_restarts)
              if cfg.ray_address else LocalLearner(learner_cfg, run_dir, cfg.learner_restarts))
    writer = EpisodeWriter(run_dir, handle.put_episode)
    held: dict[str, Any] = {}
    session = {"first_index": first_index, "seed": seed, "started_at": time.time()}
    meta = {"method": cfg.method, "rl_state": spec.rl_state, "rl_features": spec.rl_features,
            "image_shape": None if env is None else view_image_shape(env), "noise": dataclasses.asdict(cfg.noise),
            "reward": cfg.reward, "gamma": cfg.gamma, "env": cfg.env, "session": first_index}

    def start(rt: realtime.Runtime) -> sac.SACAgent:
        """The learner, started once the delays are known; pi_rl compiled before the first episode."""
        engine, T = rt.engine, rt.engine.timing
        if not timing_path.exists():
            checkpoint.write_json(timing_path, {"H": T.H, "e": T.e, "d": T.d, "d_rl": T.d_rl, "mode": T.mode,
                                                "rate_hz": cfg.rate_hz, "measured": cfg.d is None})
        obs_dim, w_dim = engine.spec.rl_state_dim(inner.obs_dim, engine.A), engine.w_dim
        acting = pi_rl_config(cfg, env, engine.spec)
        if not cfg.ray_address:  # the learner's buffer lives on this machine
            L.check_buffer_fits(cfg.learner, obs_dim, w_dim)
        handle.start(obs_dim, w_dim, L.pixel_layout(acting))
        held["handle_started"] = True
        hello = handle.wait_ready(cfg.startup_timeout_s)
        template = sac.create(jax.random.PRNGKey(0), acting, obs_dim, w_dim)
        engine.set_policy(template, "policy")  # compile pi_rl before the first episode
        engine.choose_w(jnp.zeros(obs_dim, jnp.float32), jax.random.PRNGKey(0))
        engine.set_policy(None, "warmup")
        engine.latency_ms.clear()
        actor.template = template
        actor.apply(hello)
        session["learner_at_start"] = dict(actor.learner_status)
        return template

    actor = OnlineActor(handle, writer, first_index, meta, inner.obs_dim, start, cfg.verbose)
    report: dict = {}
    progress: dict = {}
    try:
        report, _ = realtime.run(robot, backend, spec, rcfg, act_mode="warmup", hooks=actor.hooks(),
                                 acting=lambda s: pi_rl_config(cfg, env, s))
    finally:
        try:
            writer.close()
        finally:
            session_.close(backend)
            if held.get("handle_started"):
                progress = handle.stop()
            if all_cpus:
                os.sched_setaffinity(0, all_cpus)
    counts = {"actor/param_syncs": actor.syncs, "actor/param_version": actor.param_version,
              "actor/first_params_digest": actor.first_digest, "actor/last_params_digest": actor.last_digest,
              "actor/episodes": len(actor.records), "actor/learner_restarts": handle.restarts,
              "actor/learner_error": getattr(handle, "error", None)}
    session.update(counts)
    session.update(runtime={k: v for k, v in report.items() if k != "calibration"}, calibration=report.get("calibration"),
                   ended_at=time.time(), learner_at_end=progress)
    (run_dir / "actor").mkdir(exist_ok=True)
    checkpoint.append_jsonl(run_dir / "actor" / "sessions.jsonl", json.loads(json.dumps(session, default=float)))
    summary = summarise(run_dir, cfg, progress, counts, report)
    checkpoint.write_json(run_dir / "summary.json", summary)
    return summary


def summarise(run_dir: Path, cfg: OnlineConfig, progress: dict, actor: dict, report: dict) -> dict:
    """The run's summary over every recorded episode (summary.json)."""
    metas = [episodes.read_meta(p) for p in episodes.list_episodes(run_dir)]
    ended = [r for r in metas if r["finished"]]
    sessions = checkpoint.read_jsonl(run_dir / "actor" / "sessions.jsonl")
    return {
        "run_dir": str(run_dir), "env": cfg.env, "method": cfg.method,
        "timing": json.loads((run_dir / "timing.json").read_text()) if (run_dir / "timing.json").exists() else None,
        # a session that crashed wrote no sessions.jsonl line, but its episodes name it
        "sessions": len({r["first_index"] for r in sessions} | {r["session"] for r in metas if "session" in r}),
        "episode/count": len(ended), "episode/successes": sum(r["success"] for r in ended),
        "episode/success": [int(r["success"]) for r in ended],
        "episode/duration_s": [r["duration_s"] for r in ended],
        "episode/successes_per_hour_last20": episodes.successes_per_hour(ended, 20),
        "episode/transitions": int(sum(r.get("transitions", 0) for r in metas)),
        "learner": {**{k: v for k, v in progress.items() if k != "episodes"}, "episodes": len(progress.get("episodes", []))},
        "actor": actor,
        "runtime": {k: v for k, v in report.items() if k != "calibration"},  # this session's realtime report
    }
