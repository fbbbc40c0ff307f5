"""`kinetix`: an adapter from `kinetix-env` (3.0.2, pure JAX, Jax2D physics) to the arli env protocol.

What the package does (read from `kinetix/environment/env.py`, `env_state.py`, `util/saving.py`):

- **Levels** are JSON files. `kinetix.util.saving.load_from_json_file(name_or_path)` returns
  `(env_state, static_env_params, env_params)`; a bare name such as `"l/mjc_swimmer"` resolves to
  `kinetix/levels/l/mjc_swimmer.json` inside the package (sizes `s`, `m`, `l`), an absolute path or
  one starting with `.` is used as given. The loader resets `env_params.max_timesteps` to 256. All
  `l/` levels and RTC's copies use 12 polygons, 4 circles, 6 joints, 2 thrusters, frame skip 2.
- **Observations**: `ObservationType.SYMBOLIC_FLAT` gives 679 floats for those sizes
  (`(12-3)*26 + 4*18 + 6*(22+2*16) + 2*(8+16) + 1`). **Actions**: `ActionType.CONTINUOUS`, a
  6-vector (4 motor bindings, 2 thruster bindings), Box `[-1, 1]`; the package clips motors to
  `[-1, 1]` and thrusters to `[0, 1]` itself. Physics is deterministic; so is the reset (the level
  state), so `reset` ignores its key.
- **Reward / success**: every physics sub-step, contact between a shape of role 1 ("green") and
  one of role 2 ("blue", the goal) gives +1 and `info["GoalR"] = True`; contact of role 1 with
  role 3 (red, hazard) gives -1 (hazard wins when both touch). The episode ends on any non-zero
  sparse reward, on a NaN anywhere in the state, or at `timestep >= env_params.max_timesteps`.
  kinetix-env 3.x adds a **dense** term to that reward: `-(distance - last_distance) *
  dense_reward_scale` (scale 0.1 in every level's JSON), `distance` being the summed distance of
  green-blue pairs, skipped on the first step of an episode (`last_distance == -1`).
- **The recompile pitfall**: the loaded state's `last_distance` is a weakly-typed float32 array;
  after one step it is a strongly-typed float32 (`jax.lax.select` with the distance), so a jitted
  step traced on the reset state is traced again on the stepped one. `_canonical` casts
  `last_distance` (and `timestep`, to int32) to strong types after reset and after every step.

This adapter always runs the package with `dense_reward_scale = 0` (so its reward is exactly the
sparse +1 / -1 / 0, from which hazard termination is read), and adds the dense term back itself,
with the package's formula, when `KinetixConfig.dense_reward` is on (`dense_reward` equals the
package's own reward at scale 0.1; `tests/test_kinetix.py` checks that). `info["success"]` is the
package's `GoalR` on the last step; `info["truncated"]` is the time-out with neither goal nor hazard.
A NaN in the physics state ends the episode as terminal (the package's rule); its observation is
returned with NaN/inf replaced by 0. The package's own auto-reset is off (`auto_reset=False`):
callers reset.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

KinetixState = Any  # kinetix.environment.env_state.EnvState (a flax struct pytree)


@dataclasses.dataclass(frozen=True)
class KinetixConfig:
    """Which Kinetix level and how its episodes are scored."""

    level: str = "l/mjc_swimmer"
    """A level packaged in kinetix-env by name (`l/mjc_swimmer`, `l/mjc_walker`, `l/car_launch`, ...;
    `s/`, `m/`, `l/` sizes) or a path to a level JSON (e.g. RTC's copies in
    `shared/reference/kinetix_levels_rtc/`)."""
    dense_reward: bool = False
    """Add kinetix-env 3.x's dense distance-shaping term (scale from the level, 0.1) to the sparse
    +1 goal / -1 hazard reward. Off for RL finetuning, on for the PPO expert."""
    dense_scale: float | None = None
    """Scale of the dense term when `dense_reward` is on; None uses the level's own (0.1). A larger
    scale makes progress towards the goal outweigh the -1 hazard, which PPO otherwise learns to
    avoid by standing still (l/mjc_walker, l/car_launch)."""
    action_noise: float = 0.0
    """Std of Gaussian noise added to every action before the env clips it (0.1 in the RTC pipeline:
    data collection, BC training and evaluation)."""
    max_steps: int = 256
    """Episode length; the step with `timestep >= max_steps` is a time-out (`truncated`)."""

    def __post_init__(self):
        if self.max_steps < 1:
            raise ValueError(f"KinetixConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.action_noise < 0:
            raise ValueError(f"KinetixConfig.action_noise must be >= 0, got {self.action_noise}")


def _package_levels_dir() -> str:
    import importlib.util

    spec = importlib.util.find_spec("kinetix")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("kinetix-env is not installed (pip install kinetix-env==3.0.2)")
    return os.path.join(list(spec.submodule_search_locations)[0], "levels")


def available_levels() -> list[str]:
    """Names of the levels packaged in kinetix-env (`"l/mjc_swimmer"`, ...), sorted."""
    root = _package_levels_dir()
    files = glob.glob(os.path.join(root, "*", "*.json"))
    return sorted(os.path.relpath(f, root)[: -len(".json")] for f in files)


def resolve_level(level: str) -> str:
    """Absolute path of a level given by packaged name or JSON path; a clear error otherwise."""
    candidates = [level] if level.endswith(".json") else [level + ".json", level]
    for c in candidates:
        if os.path.isfile(c):
            return os.path.abspath(c)
    name = level[: -len(".json")] if level.endswith(".json") else level
    packaged = os.path.join(_package_levels_dir(), name + ".json")
    if os.path.isfile(packaged):
        return packaged
    names = available_levels()
    groups = {}
    for n in names:
        groups.setdefault(n.split("/")[0], []).append(n)
    listing = "\n".join(f"  {g}: {', '.join(v)}" for g, v in sorted(groups.items()))
    raise ValueError(
        f"Unknown Kinetix level {level!r}: it is neither a level JSON file nor a level packaged in "
        f"kinetix-env. Packaged levels ({len(names)}):\n{listing}\n"
        "or pass a path to a level JSON (e.g. shared/reference/kinetix_levels_rtc/car_launch.json)."
    )


@functools.cache
def _load(path: str, max_steps: int):
    """(kinetix env, auto-reset off; its params, dense scale 0; level state; level dense scale; obs_dim; action_dim)."""
    from kinetix.environment import ActionType, ObservationType, make_kinetix_env
    from kinetix.util.saving import load_from_json_file

    state, static_params, params = load_from_json_file(path)
    dense_scale = float(params.dense_reward_scale)
    params = params.replace(max_timesteps=max_steps, dense_reward_scale=0.0)
    env = make_kinetix_env(
        ActionType.CONTINUOUS,
        ObservationType.SYMBOLIC_FLAT,
        reset_fn=None,
        env_params=params,
        static_env_params=static_params,
        auto_reset=False,
    )
    state = _canonical(state)
    obs_dim = int(env.observation_space(params).shape[0])
    action_dim = int(env.action_space(params).shape[0])
    return env, params, state, dense_scale, obs_dim, action_dim


def _canonical(state: KinetixState) -> KinetixState:
    """Strong int32 `timestep`, strong float32 `last_distance` (else a jitted step traces twice)."""
    return state.replace(
        timestep=jnp.asarray(state.timestep).astype(jnp.int32),
        last_distance=jnp.asarray(state.last_distance).astype(jnp.float32),
    )


@dataclasses.dataclass(frozen=True)
class KinetixEnv:
    """One Kinetix level behind the arli env protocol (see module docstring).

    Hashable through its config alone; the level and the package's env objects are loaded once per
    (level file, max_steps) into a module-level cache, and the level state enters compiled programs
    as a constant.
    """

    config: KinetixConfig = KinetixConfig()

    @property
    def _k(self):
        return _load(resolve_level(self.config.level), self.config.max_steps)

    @property
    def obs_dim(self) -> int:
        return self._k[4]

    @property
    def action_dim(self) -> int:
        return self._k[5]

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    @property
    def action_low(self) -> float:
        """Lower bound of the action Box (the package clips thrusters to [0, 1] itself)."""
        return -1.0

    @property
    def action_high(self) -> float:
        return 1.0

    def reset(self, key: jax.Array) -> tuple[KinetixState, jax.Array]:
        """The level's initial state (deterministic; `key` unused) and its observation."""
        del key
        env, _, level_state, *_ = self._k
        return level_state, env.get_obs(level_state).astype(jnp.float32)

    def step(self, state: KinetixState, action: jax.Array, key: jax.Array):
        """One env step (frame skip 2 physics sub-steps); no auto-reset."""
        env, params, _, dense_scale, *_ = self._k
        action = jnp.asarray(action, jnp.float32)
        assert action.shape == (self.action_dim,), action.shape
        if self.config.action_noise > 0:
            action = action + self.config.action_noise * jax.random.normal(key, action.shape)
        prev_distance = state.last_distance
        obs, state, sparse, done, kinfo = env.step_env(key, state, action, params)
        state = _canonical(state)
        sparse = jnp.asarray(sparse, jnp.float32)
        reward = sparse
        if self.config.dense_scale is not None:
            dense_scale = self.config.dense_scale
        if self.config.dense_reward and dense_scale != 0.0:
            delta = jnp.nan_to_num(-(kinfo["distance"] - prev_distance) * dense_scale, nan=0.0, posinf=0.0, neginf=0.0)
            reward = reward + jnp.where(prev_distance == -1.0, 0.0, delta)
        success = jnp.asarray(kinfo["GoalR"], bool) & done
        timeout = state.timestep >= self.config.max_steps
        truncated = done & timeout & (sparse == 0.0)
        info = {"success": success, "truncated": truncated}
        obs = jnp.nan_to_num(obs.astype(jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)  # NaN physics ends the episode
        return state, obs, reward.astype(jnp.float32), jnp.asarray(done, bool), info

    def hold_action(self, state: KinetixState) -> jax.Array:
        """Motors and thrusters off (zero torque / thrust)."""
        del state
        return jnp.zeros((self.action_dim,), jnp.float32)

    def frame(self, state: KinetixState) -> np.ndarray:
        """The scene as an RGB image `[250, 250, 3]` uint8 (Kinetix's pixel renderer, half its
        screen resolution; for videos)."""
        return np.asarray(_renderer(resolve_level(self.config.level), self.config.max_steps)(state))


@functools.lru_cache(maxsize=8)
def _renderer(path: str, max_steps: int):
    """A level's jitted pixel renderer, upright, as uint8."""
    import kinetix.environment.env  # noqa: F401  (the renderer module needs the env module loaded first)
    from kinetix.render.renderer_pixels import make_render_pixels

    env, params, *_ = _load(path, max_steps)
    render = make_render_pixels(params, env.static_env_params.replace(downscale=2))
    return jax.jit(lambda state: jnp.clip(render(state), 0, 255).astype(jnp.uint8).transpose(1, 0, 2)[::-1])


def make_kinetix(config: KinetixConfig = KinetixConfig()) -> KinetixEnv:
    """Build (and validate: the level is resolved and loaded now) a `KinetixEnv`."""
    env = KinetixEnv(config)
    _ = env._k  # fail early with the list of levels
    return env
