"""A robot session: the robot, the base policy it runs and the check that they fit, then the wall
clock (docs/design.md section 7). `arli robot` and `arli online` both start here, and so does a user
running a robot from Python:

    from arli.runtime import session
    report, runtime = session.run(session.Session(env="kinetix/l/mjc_swimmer"), duration_s=30)

`open_session` builds the robot (the simulated `env`, or a LeRobot robot by `module:factory`) and the
backend (the task's base policy in this process, optionally slowed down to emulate a VLA's
backbone, or an `arli serve` behind `server`), and refuses a pair whose shapes differ with what to
pass instead.
"""

from __future__ import annotations

import dataclasses

from arli import mdp
from arli.agents import sac
from arli.config import ConfigError, Timing
from arli.policies.protocol import BasePolicy, as_view, with_latency
from arli.policies.rtc import RTCConfig
from arli.runtime import realtime
from arli.runtime.robot import Robot


@dataclasses.dataclass(frozen=True)
class Session:
    """Which robot runs which base policy."""

    env: str = "kinetix/l/mjc_swimmer"
    """Task the simulated robot runs; with `robot`, only the task whose shipped base policy is used."""
    env_action_noise: float = 0.0
    """Gaussian action noise of a Kinetix level (RTC's benchmark: 0.1)."""
    robot: str | None = None
    """`module:factory` of a LeRobot robot (`arli.runtime.lerobot`) driven instead of the simulated `env`."""
    base_policy: str | None = None
    """A flow policy file (default: the one shipped for `env`); unused with `server`."""
    server: str | None = None
    """`host:port` of an `arli serve` (default: the policy in this process)."""
    backbone_latency_ms: float = 0.0
    """Added to every encode (of the in-process policy, or on this side of `server`): emulates a VLA backbone."""
    server_timeout_s: float = 10.0
    """Seconds a reply of `server` may take before the connection counts as lost."""
    api_key: str | None = None
    """API key `server` expects (`Authorization: Api-Key <key>`)."""
    seed: int = 0
    """Seed of the simulated robot's env and of pi_rl's noise."""

    def __post_init__(self):
        if self.server is not None:
            from arli.policies.remote import parse_address

            parse_address(self.server)


def make_robot(s: Session) -> Robot:
    """The session's robot: a LeRobot robot (`robot`) or the simulated `env`."""
    if s.robot:
        from arli.runtime import lerobot

        return lerobot.load(s.robot)
    from arli.envs import registry
    from arli.runtime.robot import SimulatedRobot

    return SimulatedRobot(registry.make_env(s.env, s.env_action_noise), seed=s.seed)


def make_backend(s: Session) -> BasePolicy:
    """The session's base policy: behind `server` (reconnecting when the connection drops), or the
    task's policy in this process; slowed down by `backbone_latency_ms` per encode if set."""
    if s.server:
        from arli.policies import remote

        return with_latency(remote.connect(s.server, s.server_timeout_s, s.api_key), s.backbone_latency_ms)
    return local_backend(s.env, s.base_policy, s.backbone_latency_ms)


def local_backend(env: str, base_policy: str | None, backbone_latency_ms: float = 0.0) -> BasePolicy:
    """A task's base policy (or the flow policy file `base_policy`) in this process, slowed down by
    `backbone_latency_ms` per encode if set."""
    from arli.envs import registry
    from arli.policies import flow
    from arli.policies.protocol import FlowBackend

    path = registry.base_policy_path(env, base_policy)
    policy, _ = flow.load_policy(path)
    return with_latency(FlowBackend(policy, name=path.name), backbone_latency_ms)


def fit_view(backend: BasePolicy, robot: Robot) -> BasePolicy:
    """A backend that takes a feature map (a VLA behind `arli serve --backend lerobot`) as one that
    takes the robot's flat view vectors (`protocol.ViewBackend`); any other backend as it is."""
    return as_view(backend, getattr(robot, "image_shape", None))


def check_fit(backend: BasePolicy, robot: Robot, s: Session) -> None:
    """A ConfigError when the policy's observation or action shape is not the robot's."""
    m = backend.metadata
    if m.obs_shape != (robot.obs_dim,) or m.action_dim != robot.action_dim:
        raise ConfigError(f"the policy takes obs {m.obs_shape} and gives {m.action_dim} actions; the robot "
                          f"({s.robot or s.env}) has obs ({robot.obs_dim},) and {robot.action_dim}; pass the "
                          f"matching --base-policy, --env or --robot")


def close(backend: BasePolicy) -> None:
    """Let go of a backend's resources (a server connection); in-process policies hold none."""
    getattr(backend, "close", lambda: None)()


def open_session(s: Session) -> tuple[Robot, BasePolicy]:
    """The session's robot and backend, checked to fit each other."""
    robot = make_robot(s)
    backend = fit_view(make_backend(s), robot)
    check_fit(backend, robot, s)
    return robot, backend


def run(s: Session, *, e: int = 4, rl_state: mdp.RLState = "full", rtc: RTCConfig | None = RTCConfig(),
        rate_hz: float = 50.0, duration_s: float = 10.0, d: int | None = None, d_rl: int | None = None,
        margin_ticks: int = 1, agent: sac.SACAgent | None = None, act_mode: mdp.ActMode = "base",
        hooks: realtime.Hooks = realtime.Hooks(), spec: mdp.RolloutSpec | None = None) -> tuple[dict, realtime.Runtime]:
    """Open the session, measure d and d_rl (unless given) and run the robot at the wall clock for
    `duration_s`: chunks of the policy's H executed `e` at a time, pi_rl (`agent` with `act_mode`,
    or the base noise) seeing `rl_state`, RTC-guided with `rtc` unless None; `spec` (a trained
    run's: its noise, features and bound) replaces `e`, `rl_state` and `rtc`. Returns the timing
    report and the runtime (`arli.runtime.realtime.run`)."""
    robot, backend = open_session(s)
    if spec is None:
        spec = mdp.RolloutSpec(timing=Timing.placeholder(backend.metadata.H, e), rl_state=rl_state, rtc=rtc)
    config = realtime.RealtimeConfig(rate_hz=rate_hz, duration_s=duration_s, d=d, d_rl=d_rl, margin_ticks=margin_ticks,
                                     seed=s.seed)
    try:
        return realtime.run(robot, backend, spec, config, agent=agent, act_mode=act_mode, hooks=hooks)
    finally:
        close(backend)
