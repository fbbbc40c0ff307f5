"""`arli serve` (a base policy behind the policy server), `arli robot` (the engine at the wall clock
against a simulated robot, with the policy in this process or behind `arli serve`) and `arli online`
(online RL at the wall clock: the robot loop as actor, SAC in a learner process; resumable)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from arli.config import ConfigError
from arli.policies.rtc import RTCConfig
from arli.runtime import online as online_
from arli.runtime import realtime, session


@dataclasses.dataclass(frozen=True)
class Serve:
    """Serve a base policy over websocket (openpi-compatible infer, split encode/denoise): an arli flow
    policy, or a LeRobot SmolVLA checkpoint (`--backend lerobot --policy-path DIR`, docs/vla.md)."""

    backend: Literal["flow", "lerobot"] = "flow"
    """`flow`: an arli flow policy in JAX; `lerobot`: a LeRobot SmolVLA checkpoint in torch (its own environment)."""
    policy_path: str | None = None
    """With --backend lerobot: the checkpoint directory (`config.json`, weights, processor files)."""
    task: str = ""
    """With --backend lerobot: the task string used when a request brings none."""
    device: str | None = None
    """With --backend lerobot: torch device (default cuda if present, else cpu)."""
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
    api_key: str | None = None
    """Require `Authorization: Api-Key <key>` from every client (openpi-client's `api_key`)."""


def serve_backend(args: Serve):
    """The backend `arli serve` serves: the flow policy of --env / --base-policy, or the LeRobot
    checkpoint of --policy-path; slowed by --backbone-latency-ms per encode if set."""
    if args.backend == "flow":
        return session.local_backend(args.env, args.base_policy, args.backbone_latency_ms)
    if args.policy_path is None:
        raise ConfigError("--backend lerobot needs --policy-path DIR (a LeRobot checkpoint directory)")
    try:
        from arli.policies.lerobot import LeRobotBackend
    except ImportError as err:
        raise ConfigError(f"--backend lerobot needs torch and lerobot in this environment ({err}); install them as "
                          "docs/vla.md says") from None
    from arli.policies.protocol import with_latency

    return with_latency(LeRobotBackend(args.policy_path, device=args.device, task=args.task), args.backbone_latency_ms)


def serve(args: Serve) -> None:
    """Serve until interrupted."""
    from arli.runtime.server import PolicyServer, ServerConfig, check_port_free

    try:
        check_port_free(args.host, args.port)  # before the warm-up, which takes a while
    except OSError as err:
        raise ConfigError(str(err)) from None
    backend = serve_backend(args)
    backend.warmup(5.0)
    server = PolicyServer(backend, ServerConfig(host=args.host, port=args.port, api_key=args.api_key,
                                                max_contexts_per_client=args.max_contexts_per_client))
    server.start()  # "serving" is printed once it listens
    print(f"serving {backend.metadata.name} (H={backend.metadata.H}, A={backend.metadata.action_dim}) "
          f"on ws://{args.host}:{server.port}", flush=True)
    try:
        server.wait()
    except KeyboardInterrupt:
        server.stop()


@dataclasses.dataclass(frozen=True)
class RobotArgs:
    """Run the engine at the wall clock against a simulated robot; print (and write) the timing report."""

    session: tyro.conf.OmitArgPrefixes[session.Session] = session.Session()
    """The robot (simulated --env or a LeRobot --robot), the base policy (in process or --server) and the seed."""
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
    out: str | None = None
    """Write the report as JSON to this file."""
    run_dir: str | None = None
    """An `arli online` run directory: play its trained pi_rl with the run's method, env, base policy and
    recorded delays (--server / --robot still say where the base policy and the robot are)."""
    act_mode: Literal["mean", "policy"] = "mean"
    """With --run-dir: pi_rl's mean noise, or noise sampled from it."""


def robot(args: RobotArgs) -> dict:
    """Calibrate d and d_rl (or take a trained run's), run for --duration-s, print the report."""
    s = args.session
    trained: dict = {}
    d, d_rl, rate_hz = args.d, args.d_rl, args.rate_hz
    if args.run_dir:
        cfg, timing, agent = online_.trained_policy(args.run_dir)
        s = dataclasses.replace(s, env=cfg.env, env_action_noise=cfg.env_action_noise, robot=s.robot or cfg.robot,
                                base_policy=cfg.base_policy, server=s.server or cfg.server,
                                backbone_latency_ms=s.backbone_latency_ms or cfg.backbone_latency_ms)
        d, d_rl, rate_hz = timing["d"], timing["d_rl"], timing["rate_hz"]
        trained = {"agent": agent, "act_mode": args.act_mode, "spec": online_.online_spec(cfg, timing["H"], online_.rl_features(cfg))}
    failure = None
    started = lambda rt: print(f"[arli robot] d={rt.T.d}, d_rl={rt.T.d_rl} at {rate_hz:g} Hz "
                               f"({'given' if d is not None else 'measured'}); running for {args.duration_s:g} s",
                               file=sys.stderr, flush=True)
    try:
        report, _ = session.run(s, e=args.e, rl_state=args.rl_state, rtc=RTCConfig() if args.rtc else None,
                                rate_hz=rate_hz, duration_s=args.duration_s, d=d, d_rl=d_rl,
                                margin_ticks=args.margin_ticks, hooks=realtime.Hooks(on_start=started), **trained)
    except RuntimeError as err:  # the run ended early: its report is still written
        if getattr(err, "report", None) is None:
            raise
        report, failure = err.report, str(err)
    report["backend"] = f"server {s.server}" if s.server else "in-process"
    report["pi_rl"] = f"{args.run_dir} ({args.act_mode})" if args.run_dir else "base noise"
    report["backbone_latency_ms"] = s.backbone_latency_ms
    if failure:
        report["failure"] = failure
    print(json.dumps({k: v for k, v in report.items() if k != "calibration"}, indent=1))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    if failure or report.get("server_lost_at_end"):
        why = failure or f"the policy server {s.server} did not come back ({report['server_outages'][-1]['error']})"
        print(f"arli robot: {why}; the robot held from then on" + (f"; report in {args.out}" if args.out else ""),
              file=sys.stderr)
        sys.exit(3)
    return report


OnlinePreset = Union[tuple(  # one subcommand per preset; its fields override the preset's values
    Annotated[online_.OnlineConfig, tyro.conf.subcommand(name.replace("_", "-"), default=cfg,
                                                         description=(online_.PRESET_DOCS.get(name, name)))]
    for name, cfg in online_.PRESETS.items())]


@dataclasses.dataclass(frozen=True)
class Online:
    """Online RL at the wall clock: robot loop (actor) + SAC learner process; resumable from its directory."""

    config: tyro.conf.OmitSubcommandPrefixes[OnlinePreset] = online_.PRESETS["paper_real"]
    """The run configuration: a preset (paper-real, kinetix-real, kinetix-real-cpu, aloha-real-cpu, debug-toy), then its overrides."""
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
