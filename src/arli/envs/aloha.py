"""`aloha`: AlohaTransferCube (gym-aloha's bimanual ViperX scene, MuJoCo) behind the arli env protocol.

What gym-aloha 0.1.5 does (read from `gym_aloha/env.py`, `tasks/sim.py`, `constants.py`, `utils.py`):

- **Model**: `assets/bimanual_viperx_transfer_cube.xml`: two 6-joint arms, each with two slide
  fingers (qpos 0-7 left, 8-15 right), a free red cube (qpos 16-22); 16 position actuators (arm kp
  10-1600, fingers kp 200), physics timestep 2 ms. A control step is 20 ms (50 Hz, 10 physics
  steps), run by dm_control's "legacy" stepping: `mj_step2`, `mj_step` x 9, `mj_step1`, so that
  positions, velocities and contacts are up to date with the new state when the reward is read.
- **Action** (14): per arm 6 absolute joint targets (rad) and one gripper target normalised to
  0 = closed ... 1 = open, mapped to finger positions `g = 0.01844 + a * (0.058 - 0.01844)` and the
  two finger controls `(g, -g)`; MuJoCo clamps each control to its `ctrlrange`.
- **Observation**: joint state (14): the 6 arm joint angles and the normalised finger position per
  arm. The stock env renders three 480x640 cameras every step (`top`, `angle`, `front_close`) with
  shadows and 4x multisampling, ~4 steps/s on these CPUs.
- **Reset**: joints and controls at `START_ARM_POSE`, the cube at `sample_box_pose(seed)`
  (x in [0, 0.2], y in [0.4, 0.6], z = 0.05, `RandomState(seed)`).
- **Reward** (stage 0-4, from the contacts): 1 right finger touches the cube, 2 ... and the cube is
  off the table, 3 left finger touches the cube, 4 ... and the cube is off the table. Success and
  termination at stage 4. (The right arm picks, the left arm receives.)

This adapter runs the same model and the same stepping with `mujoco` directly (no dm_control in the
loop; `tests/test_aloha.py` checks it step for step against gym-aloha's own task and physics), keeps
the episode state host-side as an immutable snapshot, and renders **on demand**: a step renders
nothing unless `AlohaConfig.render_every_step` is on; `render(obs)` draws the `top` camera for any
observation later, from the positions the observation carries. So the backbone's `s_{t-d}`, pi_rl's
`s_{t-d_rl}` and evaluation videos get images and every other step skips the renderer.

Host-side, not jittable: `AlohaEnv` owns MuJoCo's model, data and GL context (STYLE.md: objects
where there is real I/O). `step` is still a function of its arguments: a state that is not the one
the live MjData holds (an older snapshot, another episode) is restored first, bitwise (the snapshot
is MuJoCo's full integration state, warm start included).

Headless rendering: `MUJOCO_GL` defaults to `egl` here (Mesa's software EGL, Debian packages
`libegl1 libegl-mesa0 libgl1-mesa-dri`); `MUJOCO_GL=osmesa` also works (`libosmesa6`). Set it before
anything imports mujoco.
"""

from __future__ import annotations

import atexit
import dataclasses
import os
import sys
import weakref
from pathlib import Path
from typing import Any

_MUJOCO_BEFORE_GL = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ
"""mujoco was imported before a headless GL backend was chosen (it then picked a windowed one)."""
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

ACTION_DIM = 14
"""Joint targets: per arm 6 joint angles (rad) and a normalised gripper target (0 closed, 1 open)."""
STATE_DIM = 14
"""Joint state: per arm 6 joint angles and the normalised finger position."""
CONTROL_DT = 0.02
"""Seconds per env step (50 Hz)."""
SUCCESS_STAGE = 4
"""Reward stage of a successful transfer."""

# gym-aloha's constants (constants.py), restated so the numerics read in one place.
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239, 0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239], np.float64
)
FINGER_OPEN = 0.05800
FINGER_CLOSE = 0.01844
ARM_QPOS = np.r_[0:6, 8:14]
"""qpos indices of the 12 arm joints (left 0-5, right 8-13)."""
FINGER_QPOS = np.array([6, 14])
"""qpos of each arm's left finger (the right finger mirrors it)."""
_STATE_SPEC = getattr(getattr(mujoco, "mjtState", None), "mjSTATE_INTEGRATION", None)  # MuJoCo >= 3.0


def gripper_to_finger(g: np.ndarray) -> np.ndarray:
    """Normalised gripper (0 closed, 1 open) -> finger slide position (m)."""
    return np.asarray(g) * (FINGER_OPEN - FINGER_CLOSE) + FINGER_CLOSE


def finger_to_gripper(x: np.ndarray) -> np.ndarray:
    """Finger slide position (m) -> normalised gripper."""
    return (np.asarray(x) - FINGER_CLOSE) / (FINGER_OPEN - FINGER_CLOSE)


def action_to_ctrl(action: np.ndarray) -> np.ndarray:
    """A 14-dim joint action -> the 16 actuator controls (fingers `(g, -g)`), as gym-aloha's
    `BimanualViperXTask.before_step`."""
    a = np.asarray(action)  # arithmetic in the action's dtype, as there (float32 actions stay float32)
    gl, gr = gripper_to_finger(a[6]), gripper_to_finger(a[13])
    return np.concatenate([a[0:6], [gl, -gl], a[7:13], [gr, -gr]]).astype(np.float64)


def joint_state(qpos: np.ndarray) -> np.ndarray:
    """Full qpos -> the 14-dim joint state (float32)."""
    q = np.asarray(qpos)
    return np.concatenate([q[0:6], [finger_to_gripper(q[6])], q[8:14], [finger_to_gripper(q[14])]]).astype(np.float32)


START_ACTION = np.concatenate(
    [START_ARM_POSE[0:6], [finger_to_gripper(START_ARM_POSE[6])], START_ARM_POSE[8:14], [finger_to_gripper(START_ARM_POSE[14])]]
).astype(np.float32)
"""The joint target that holds the reset pose (what the reset controls command)."""


def assets_dir() -> Path:
    """gym-aloha's asset folder; a clear error when the `aloha` extra is not installed."""
    try:
        import gym_aloha
    except ImportError as err:  # pragma: no cover - exercised only without the extra
        raise ImportError("AlohaTransferCube needs the `aloha` extra: pip install -e '.[aloha]'") from err
    return Path(gym_aloha.__file__).parent / "assets"


def sample_box_pose(seed: int) -> np.ndarray:
    """The cube's reset pose `[x, y, z, qw, qx, qy, qz]` for a seed, exactly as gym-aloha draws it."""
    from gym_aloha.utils import sample_box_pose as _sample

    return np.asarray(_sample(int(seed)), np.float64)


@dataclasses.dataclass(frozen=True)
class AlohaConfig:
    """AlohaTransferCube as the paper runs it (docs/design.md section 9)."""

    max_steps: int = 400
    """Episode length in 50 Hz steps; the step with `t >= max_steps` is a time-out (`truncated`)."""
    image_size: int = 64
    """Side of the square camera image (the paper: 64x64)."""
    camera: str = "top"
    """Camera of the observation image (`top`, `angle`, `front_close`, `left_pillar`, `right_pillar`)."""
    shadows: bool = False
    """Render shadows (gym-aloha does; ~4x slower in software GL at this size)."""
    multisample: int = 0
    """Offscreen multisampling (MSAA) samples; gym-aloha's scene uses 4 (~4x slower here)."""
    render_every_step: bool = False
    """Render the image at every step into `AlohaObs.image` (the stock behaviour, for videos and
    checks); off, images exist only when `AlohaEnv.render` is asked for one."""

    def __post_init__(self):
        if self.max_steps < 1:
            raise ValueError(f"AlohaConfig.max_steps must be >= 1, got {self.max_steps}")
        if not 8 <= self.image_size <= 480:
            raise ValueError(f"AlohaConfig.image_size must be in [8, 480], got {self.image_size}")
        if self.multisample < 0:
            raise ValueError(f"AlohaConfig.multisample must be >= 0, got {self.multisample}")


@dataclasses.dataclass(frozen=True, eq=False)
class AlohaObs:
    """One observation: the joint state, the positions needed to draw it, and its image if drawn."""

    state: np.ndarray
    """`[14]` float32 joint state (arm joint angles, normalised fingers)."""
    qpos: np.ndarray
    """`[23]` float64 generalised positions (arms, fingers, cube): what `AlohaEnv.render` draws."""
    image: np.ndarray | None = None
    """`[S, S, 3]` uint8 camera image when rendered at step time (`render_every_step`), else None."""


@dataclasses.dataclass(frozen=True, eq=False)
class AlohaState:
    """Host-side episode state (immutable; the physics is a snapshot, not a live MjData)."""

    t: int
    """Steps taken in this episode."""
    physics: np.ndarray
    """MuJoCo's full integration state (`mj_getState`, `mjSTATE_INTEGRATION`: time, qpos, qvel,
    warm start, controls, ...) after the last step."""
    target: np.ndarray
    """`[14]` float32 joint target last commanded (the hold action)."""
    stage: int
    """Reward stage (0-4) after the last step."""
    box_pose: np.ndarray
    """`[7]` cube pose at reset (what a scripted policy plans from)."""
    seed: int
    """Seed the cube pose was drawn with."""


_OPEN_ENVS: "weakref.WeakSet[AlohaEnv]" = weakref.WeakSet()


def _close_all() -> None:
    """Free every env's GL context. Registered when the first renderer opens, i.e. after mujoco's GL
    module registered its own exit hook (which terminates the EGL display), so this runs first."""
    for env in list(_OPEN_ENVS):
        env.close()


class AlohaEnv:
    """AlohaTransferCube on the host (module docstring). Hashable by identity."""

    host = True
    """Not a pure-JAX env: drive it from host code, do not `jax.jit` its methods."""

    def __init__(self, config: AlohaConfig = AlohaConfig()):
        if _STATE_SPEC is None:
            raise ImportError(f"AlohaEnv needs mujoco >= 3.0 (mj_getState), found {mujoco.__version__}; pip install -e '.[aloha]'")
        self.config = config
        self.model = mujoco.MjModel.from_xml_path(str(assets_dir() / "bimanual_viperx_transfer_cube.xml"))
        self.model.vis.quality.offsamples = config.multisample
        self.n_substeps = int(round(CONTROL_DT / self.model.opt.timestep))
        self._data = mujoco.MjData(self.model)
        self._live: AlohaState | None = None  # the state self._data holds
        self._render_data: mujoco.MjData | None = None
        self._renderer: mujoco.Renderer | None = None
        m = self.model
        self._geoms = stage_geoms(m)
        self._camera = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, config.camera)
        if self._camera < 0:
            raise ValueError(f"AlohaConfig.camera {config.camera!r} is not a camera of the scene; use 'top'")

    # ---- protocol ---------------------------------------------------------------------------
    obs_dim = STATE_DIM
    action_dim = ACTION_DIM

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return (self.config.image_size, self.config.image_size, 3)

    def reset(self, key: Any) -> tuple[AlohaState, AlohaObs]:
        """A new episode; the cube pose is drawn from a seed derived from `key` (a JAX key or an int)."""
        return self.reset_seed(seed_from_key(key))

    def reset_seed(self, seed: int) -> tuple[AlohaState, AlohaObs]:
        """A new episode with gym-aloha's cube pose for `seed` (`AlohaEnv.reset(seed=seed)` there)."""
        m, d = self.model, self._data
        box = sample_box_pose(seed)
        mujoco.mj_resetData(m, d)
        d.qpos[:16] = START_ARM_POSE
        d.ctrl[:] = START_ARM_POSE
        d.qpos[16:23] = box
        mujoco.mj_forward(m, d)
        state = AlohaState(t=0, physics=self._snapshot(), target=START_ACTION.copy(), stage=0, box_pose=box, seed=int(seed))
        self._live = state
        return state, self._observe_live()

    def step(self, state: AlohaState, action: np.ndarray, key: Any = None) -> tuple[AlohaState, AlohaObs, np.float32, bool, dict]:
        """One 20 ms step towards the joint target `action` [14] (taken as float32, as arli's policies
        emit it); `key` unused (deterministic physics). reward = the stage (0-4); done at stage 4
        (success) or at `max_steps` (truncated)."""
        del key
        if state.t >= self.config.max_steps:
            raise ValueError(f"episode is over (t={state.t} >= max_steps={self.config.max_steps}); call reset")
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"Aloha actions are {ACTION_DIM} joint targets, got shape {np.shape(action)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"non-finite Aloha action {a}")
        self._restore(state)
        m, d = self.model, self._data
        d.ctrl[:] = action_to_ctrl(a)
        mujoco.mj_step2(m, d)  # dm_control's legacy step: mj_step1 already ran for this state
        if self.n_substeps > 1:
            mujoco.mj_step(m, d, self.n_substeps - 1)
        mujoco.mj_step1(m, d)
        stage = self.stage()
        t = state.t + 1
        new = AlohaState(t=t, physics=self._snapshot(), target=a.copy(), stage=stage, box_pose=state.box_pose, seed=state.seed)
        self._live = new
        success = stage == SUCCESS_STAGE
        truncated = (not success) and t >= self.config.max_steps
        info = {"success": success, "truncated": truncated, "stage": stage}
        return new, self._observe_live(), np.float32(stage), bool(success or truncated), info

    def hold_action(self, state: AlohaState) -> np.ndarray:
        """The last joint target (position control holds by repeating it)."""
        return state.target.copy()

    # ---- rendering ----------------------------------------------------------------------------
    def render(self, obs: AlohaObs | AlohaState) -> np.ndarray:
        """The camera image `[S, S, 3]` uint8 of an observation (or state), drawn now from its positions."""
        if isinstance(obs, AlohaObs) and obs.image is not None:
            return obs.image
        qpos = obs.qpos if isinstance(obs, AlohaObs) else self._qpos_of(obs)
        if self._render_data is None:
            self._render_data = mujoco.MjData(self.model)
        rd = self._render_data
        rd.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, rd)
        mujoco.mj_camlight(self.model, rd)
        return self._draw(rd)

    def frame(self, state: AlohaState) -> np.ndarray:
        """The `top` camera image of a state (for videos)."""
        return self.render(state)

    @property
    def view_dim(self) -> int:
        """Size of `view`'s vector: the image's pixels, then the joint state."""
        return int(np.prod(self.image_shape)) + STATE_DIM

    def view(self, obs: AlohaObs) -> np.ndarray:
        """What arli's image policies and pi_rl read: the `top` image in [0, 1] (row-major, channels
        last; `FlowPolicyConfig.image_shape`), then the `[14]` joint state, as one float32 vector."""
        return np.concatenate([self.render(obs).reshape(-1).astype(np.float32) / 255.0, obs.state]).astype(np.float32)

    def observe(self, obs: AlohaObs) -> dict[str, np.ndarray]:
        """What an image policy consumes: `{"image": [S, S, 3] uint8, "state": [14] float32}`."""
        return {"image": self.render(obs), "state": obs.state}

    def close(self) -> None:
        """Free the GL context (also done at interpreter exit)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- internals ----------------------------------------------------------------------------
    def stage(self) -> int:
        """Reward stage of the live MjData's contacts (`stage_of`)."""
        return stage_of(self._data, self._geoms)

    def _snapshot(self) -> np.ndarray:
        out = np.empty(mujoco.mj_stateSize(self.model, _STATE_SPEC), np.float64)
        mujoco.mj_getState(self.model, self._data, out, _STATE_SPEC)
        return out

    def _restore(self, state: AlohaState) -> None:
        """Make the live MjData hold `state` (no-op when it already does)."""
        if state is self._live:
            return
        mujoco.mj_setState(self.model, self._data, state.physics, _STATE_SPEC)
        mujoco.mj_forward(self.model, self._data)  # positions, velocities, contacts; step2 redoes the rest
        self._live = state

    def _qpos_of(self, state: AlohaState) -> np.ndarray:
        # integration state layout: time [1], qpos [nq], ...
        return state.physics[1 : 1 + self.model.nq]

    def _observe_live(self) -> AlohaObs:
        d = self._data
        image = self._draw(d) if self.config.render_every_step else None
        return AlohaObs(state=joint_state(d.qpos), qpos=d.qpos.copy(), image=image)

    def _draw(self, data: mujoco.MjData) -> np.ndarray:
        if self._renderer is None:
            s = self.config.image_size
            try:
                self._renderer = mujoco.Renderer(self.model, s, s)
            except Exception as err:  # no GL: say what to install
                if _MUJOCO_BEFORE_GL:
                    raise RuntimeError(
                        "mujoco was imported before arli.envs.aloha and without MUJOCO_GL, so it chose a windowed GL "
                        "backend; set MUJOCO_GL=egl in the environment or import arli.envs.aloha before mujoco"
                    ) from err
                raise RuntimeError(
                    f"MuJoCo could not open a headless GL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {err}. "
                    "Install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) and use MUJOCO_GL=egl, "
                    "or apt-get install libosmesa6 and set MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa before importing mujoco"
                ) from err
            if not _OPEN_ENVS:
                atexit.register(_close_all)
            _OPEN_ENVS.add(self)
        r = self._renderer
        r.update_scene(data, camera=self._camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.config.shadows)
        return r.render().copy()


def stage_geoms(model: mujoco.MjModel) -> tuple[int, int, int, int]:
    """Geom ids (cube, table, left arm's finger, right arm's finger) that the reward stage reads."""
    gid = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
    ids = (gid("red_box"), gid("table"), gid("vx300s_left/10_left_gripper_finger"), gid("vx300s_right/10_right_gripper_finger"))
    if min(ids) < 0:
        raise ValueError(f"the model lacks a geom the transfer-cube reward needs: ids {ids}")
    return ids


def stage_of(data: mujoco.MjData, geoms: tuple[int, int, int, int]) -> int:
    """Reward stage 0-4 of the current contacts, gym-aloha's `TransferCubeTask.get_reward`: ordered
    geom pairs (cube, right finger) 1, ... without (cube, table) 2, (cube, left finger) 3, ... without
    (cube, table) 4."""
    box, table, left_finger, right_finger = geoms
    n = data.ncon
    if n == 0:
        return 0
    g1, g2 = np.asarray(data.contact.geom1[:n]), np.asarray(data.contact.geom2[:n])
    on_box = g1 == box
    right = bool(np.any(on_box & (g2 == right_finger)))
    left = bool(np.any(on_box & (g2 == left_finger)))
    on_table = bool(np.any(on_box & (g2 == table)))
    stage = 0
    if right:
        stage = 1 if on_table else 2
    if left:
        stage = 3 if on_table else 4
    return stage


def seed_from_key(key: Any) -> int:
    """An int seed in [0, 2^31) from a JAX PRNG key (or an int, used as is)."""
    if isinstance(key, (int, np.integer)):
        return int(key)
    import jax

    return int(jax.random.randint(key, (), 0, 2**31 - 1))


def make_aloha(config: AlohaConfig = AlohaConfig()) -> AlohaEnv:
    """Build an `AlohaEnv` (loads the model now, so a missing extra fails here)."""
    return AlohaEnv(config)
