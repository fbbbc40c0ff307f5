"""`arli serve` (a base policy behind the policy server), `arli robot` (the engine at the wall clock
against a simulated robot, with the policy in this process or behind `arli serve`) and `arli online`
(online RL at the wall clock: the robot loop as actor, SAC in a learner process; resumable)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from arli.config import ConfigError, Timing
from arli.envs import registry
from arli.policies import flow
from arli.rollout import simulate as sim
from arli.runtime import online as online_


@dataclasses.dataclass(frozen=True)
class Serve:
    """Serve a base flow policy over websocket (openpi-compatible infer, split encode/denoise)."""

    env: str = "kinetix/l/mjc_swimmer"
    """Task whose shipped base policy is served (ignored with --base-policy)."""
    base_policy: str | None = None
    """A flow policy file (default: the one shipped for --env)."""
    host: str = "127.0.0.1"
    """Interface to bind (0.0.0.0 serves other machines)."""
    port: int = 8000
    """TCP port."""
    backbone_latency_ms: float = 0.0
    """Added to every encode call: emulates a VLA backbone (80 ms at 50 Hz is d = 4)."""
    max_contexts_per_client: int = 32
    """Backbone contexts kept per client (least recently used dropped first)."""


def load_backend(env: str, base_policy: str | None, backbone_latency_ms: float):
    """The in-process backend of a task's base policy, slowed down if asked."""
    from arli.runtime.protocol import FlowBackend, SlowBackend

    path = registry.base_policy_path(env, base_policy)
    policy, _ = flow.load_policy(path)
    backend = FlowBackend(policy, name=path.name)
    return SlowBackend(backend, encode_ms=backbone_latency_ms) if backbone_latency_ms else backend


def serve(args: Serve) -> None:
    """Serve until interrupted."""
    from arli.runtime.server import PolicyServer, ServerConfig

    backend = load_backend(args.env, args.base_policy, args.backbone_latency_ms)
    backend.warmup(5.0)
    server = PolicyServer(backend, ServerConfig(host=args.host, port=args.port,
                                                max_contexts_per_client=args.max_contexts_per_client))
    print(f"serving {backend.metadata.name} (H={backend.metadata.H}, A={backend.metadata.action_dim}) "
          f"on ws://{args.host}:{args.port}")
    server.serve_forever()


@dataclasses.dataclass(frozen=True)
class RobotArgs:
    """Run the engine at the wall clock against a simulated robot; print (and write) the timing report."""

    env: str = "kinetix/l/mjc_swimmer"
    """Task the simulated robot runs."""
    env_action_noise: float = 0.0
    """Gaussian action noise of a Kinetix level (RTC's benchmark: 0.1)."""
    robot: str | None = None
    """`module:factory` of a LeRobot robot (`arli.runtime.lerobot`) driven instead of the simulated --env."""
    base_policy: str | None = None
    """A flow policy file (default: the one shipped for --env); unused with --server."""
    server: str | None = None
    """`host:port` of an `arli serve` (default: the policy in this process)."""
    rate_hz: float = 50.0
    """Control rate in Hz."""
    duration_s: float = 10.0
    """Length of the run after calibration, in seconds."""
    e: int = 4
    """Execute horizon (actions used per chunk)."""
    d: int | None = None
    """Inference delay in ticks (default: measured)."""
    d_rl: int | None = None
    """Ticks between pi_rl and the chunk being played (default: measured)."""
    margin_ticks: int = 1
    """Ticks added to the measured delays."""
    rtc: bool = True
    """RTC guidance towards the committed actions."""
    rl_state: Literal["naive", "actions", "state", "full"] = "full"
    """What pi_rl sees (ARLI: full)."""
    backbone_latency_ms: float = 0.0
    """Added to every encode of the in-process policy: emulates a VLA backbone."""
    out: str | None = None
    """Write the report as JSON to this file."""
    seed: int = 0
    """Seed of the robot's env and of pi_rl's noise."""


def robot(args: RobotArgs) -> dict:
    """Calibrate d and d_rl, run for --duration-s, print the report."""
    from arli.runtime import realtime
    from arli.runtime.robot import SimulatedRobot

    if args.robot:
        from arli.runtime import lerobot

        bot = lerobot.load(args.robot)
    else:
        bot = SimulatedRobot(registry.make_env(args.env, args.env_action_noise), seed=args.seed)
    if args.server:
        from arli.runtime.client import PolicyClient, RemoteBackend

        host, _, port = args.server.rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError(f"--server must be host:port, got {args.server!r}")
        backend = RemoteBackend(PolicyClient(host, int(port)))
    else:
        backend = load_backend(args.env, args.base_policy, args.backbone_latency_ms)
    m = backend.metadata
    if m.obs_shape != (bot.obs_dim,) or m.action_dim != bot.action_dim:
        raise ConfigError(f"the policy takes obs {m.obs_shape} and gives {m.action_dim} actions; the robot "
                          f"({args.robot or args.env}) has obs ({bot.obs_dim},) and {bot.action_dim}; pass the "
                          f"matching --base-policy, --env or --robot")
    # d and d_rl are placeholders here: the runtime measures them (or takes --d/--d-rl)
    timing = Timing(H=m.H, e=args.e, d=min(args.e, m.H - args.e), d_rl=0)
    spec = sim.RolloutSpec(timing=timing, rl_state=args.rl_state, rtc=sim.RTCConfig() if args.rtc else None)
    config = realtime.RealtimeConfig(rate_hz=args.rate_hz, duration_s=args.duration_s, d=args.d, d_rl=args.d_rl,
                                     margin_ticks=args.margin_ticks, seed=args.seed)
    report, _ = realtime.run(bot, backend, spec, config)
    report["backend"] = f"server {args.server}" if args.server else "in-process"
    report["backbone_latency_ms"] = args.backbone_latency_ms
    print(json.dumps({k: v for k, v in report.items() if k != "calibration"}, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return report


OnlinePreset = Union[tuple(  # one subcommand per preset; its fields override the preset's values
    Annotated[online_.OnlineConfig, tyro.conf.subcommand(name.replace("_", "-"), default=cfg,
                                                         description=(online_.PRESET_DOCS.get(name, name)))]
    for name, cfg in online_.PRESETS.items())]


@dataclasses.dataclass(frozen=True)
class Online:
    """Online RL at the wall clock: robot loop (actor) + SAC learner process; resumable from its directory."""

    config: tyro.conf.OmitSubcommandPrefixes[OnlinePreset] = online_.PRESETS["paper_real"]
    """The run configuration: a preset (paper-real, kinetix-real, kinetix-real-cpu, debug-toy), then its overrides."""
    run_dir: str | None = None
    """Run directory (default runs/online/<env>_<method>)."""
    resume: bool = False
    """Continue the run in run_dir: its learner checkpoint and every recorded episode."""


def online(args: Online) -> dict:
    """Run one actor session with its learner; print the summary's headline."""
    c = args.config
    run_dir = args.run_dir or f"runs/online/{c.env.replace('/', '_')}_{c.method}"
    s = online_.run_online(c, run_dir, resume=args.resume)
    print(json.dumps({k: s[k] for k in ("method", "episode/count", "episode/successes", "episode/successes_per_hour_last20")}
                     | {"learner/gradient_steps": s["learner"].get("gradient_steps")}))
    print(f"run directory: {run_dir}")
    return s
