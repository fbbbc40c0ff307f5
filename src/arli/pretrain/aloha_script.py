"""Scripted AlohaTransferCube demonstrations: an end-effector waypoint plan, turned into joint targets.

The plan is the classic ACT "pick and transfer" script (tonyzhaozh/act `scripted_policy.py`, read,
not copied): the **right** arm descends on the cube with its gripper pitched down, closes, carries
the cube to a meeting point above the table centre; the **left** arm comes in sideways with its
gripper turned 90 degrees, closes on the cube, and the right gripper lets go. gym-aloha scores the
left finger touching the lifted cube as stage 4 (success), so an episode ends there.

How ACT turns the plan into data, and why this module does it differently: ACT plays the plan in an
end-effector scene where a mocap body is welded to each gripper link, records the joint angles the
arms settle at, and replays those as position targets in the joint scene. The weld has no explicit
`relpose`, so MuJoCo holds the offset the two bodies have at `qpos0`: the gripper link sits 13.47 cm
behind its mocap body (for the right arm also turned 180 degrees about z). The plan's coordinates
are therefore those of a point 13.47 cm ahead of the gripper link, between the fingers (`weld_relpose`,
`tcp_to_link`). That offset compiles identically under MuJoCo 2.3.7 and 3.8.1; what differs is how
firmly the weld holds orientation. Measured with `benchmarks/aloha_weld.py`
(`results/aloha/mujoco_weld.json`): with the mocap at ACT's start pose the gripper link settles
0.05 deg from the weld's target orientation under 2.3.7 and 29.5 deg under 3.8.1 (0.17 vs 35.5 deg
after lowering the mocap 10 cm), so under 3.x the grippers pitch away from the plan and the script
misses the cube (ACT pins 2.3.7 for this reason; Metaworld's move to MuJoCo 3 had to raise its weld's
`torquescale`). This module uses no mocap and no end-effector scene: each step's target pose is
turned into gripper-link joint angles by damped least-squares inverse kinematics on the joint
model's own kinematics (`JointIK`), warm-started from the previous step, and those are played as
joint targets in `AlohaEnv`. The demonstrations then depend on neither the weld's semantics nor the
MuJoCo version's constraint solver, only on the joint env the policies train and evaluate in.

All functions are pure over numpy arrays except `JointIK` (it owns a kinematics-only MjData).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from arli.envs import aloha

LEFT, RIGHT = 0, 1
ARM_QPOS = (np.arange(0, 6), np.arange(8, 14))
"""qpos (= dof) indices of each arm's 6 joints."""
GRIPPER_BODY = ("vx300s_left/gripper_link", "vx300s_right/gripper_link")
BASE_BODY = ("vx300s_left", "vx300s_right")
"""Each arm's base body (its waist turns about the base's z axis)."""


@dataclasses.dataclass(frozen=True)
class Waypoint:
    """One key pose of one arm's target frame (the point between its fingers, `tcp_to_link`)."""

    t: int
    """Env step at which the pose is reached."""
    xyz: np.ndarray
    """`[3]` world position of the target frame (m)."""
    quat: np.ndarray
    """`[4]` world orientation (w, x, y, z)."""
    gripper: float
    """Normalised gripper target (0 closed, 1 open)."""


@dataclasses.dataclass(frozen=True)
class ScriptConfig:
    """Timing and geometry of the pick-and-transfer plan (ACT's values by default)."""

    meet_xyz: tuple[float, float, float] = (0.0, 0.5, 0.25)
    """Where the right arm's target frame (between its fingers) brings the cube (m)."""
    pick_pitch_deg: float = -60.0
    """Right target frame's pitch about the world y axis when picking (ACT: its mocap's start
    orientation, the identity, turned by this angle)."""
    approach_height: float = 0.08
    """Height of the right target frame above the cube centre before it descends (m)."""
    grasp_depth: float = -0.015
    """Height of the right target frame relative to the cube centre when closing (m)."""
    horizon: int = 400
    """Length of the plan in steps (the env's episode length)."""
    time_scale: float = 1.0
    """Every waypoint's time but the last is multiplied by this (ACT's 1.0; > 1 slower)."""
    face_cube: bool = True
    """Turn the right target frame about the world z axis to face the cube from the right arm's
    base while it picks (ACT keeps it facing straight ahead). Facing ahead asks the arm for a gripper
    yaw its waist does not give; near a level wrist only a quarter turn of forearm roll and wrist
    rotate makes that yaw, and the half turn the demonstrations then take goes either way (+pi/-pi
    or -pi/+pi, by the cube's side), which splits the action distribution in two. Needs the right
    arm's base position (`transfer_plan(right_base_xy=...)`, `JointIK.base_xy`)."""

    def __post_init__(self):
        if self.time_scale <= 0 or self.horizon <= round(360 * self.time_scale):
            raise ValueError(f"ScriptConfig: the plan's last waypoint, at 360 x time_scale = {360 * self.time_scale:.0f}, "
                             f"must come before horizon = {self.horizon}; lower time_scale or raise horizon")


def vary(config: ScriptConfig, rng: np.random.Generator, scale: float = 1.0) -> ScriptConfig:
    """One demonstrator's take on the plan, as human demonstrations differ: the meeting point moved
    by up to 3 cm along each axis, the approach height by up to 2 cm, and the pace by up to 8%,
    each uniform and times `scale` (0: the plan unchanged). A base policy cloned from such episodes
    has a spread of chunks for each observation, which its noise selects among (what DSRL steers);
    from a single fixed plan it would learn one chunk per observation, whatever the noise."""
    u = lambda n=None: rng.uniform(-1.0, 1.0, n) * scale
    return dataclasses.replace(config, meet_xyz=tuple(np.asarray(config.meet_xyz) + 0.03 * u(3)),
                               approach_height=config.approach_height + 0.02 * u(),
                               time_scale=config.time_scale * (1.0 + 0.08 * u()))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, np.float64), np.asarray(b, np.float64))
    return out


def _axis_angle(axis, deg: float) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_axisAngle2Quat(out, np.asarray(axis, np.float64), np.deg2rad(deg))
    return out


def transfer_plan(box_xyz: np.ndarray, start_left: tuple[np.ndarray, np.ndarray], start_right: tuple[np.ndarray, np.ndarray],
                  config: ScriptConfig = ScriptConfig(), right_base_xy: np.ndarray | None = None
                  ) -> tuple[list[Waypoint], list[Waypoint]]:
    """(left, right) target-frame waypoints for a cube at `box_xyz`; `start_*` = (xyz, quat) of each
    arm's target frame at reset (`link_to_tcp` of the gripper link); `right_base_xy` = world (x, y)
    of the right arm's base, which `config.face_cube` turns the pick pose about."""
    box = np.asarray(box_xyz, np.float64)
    meet = np.asarray(config.meet_xyz, np.float64)
    pick_q = _axis_angle([0, 1, 0], config.pick_pitch_deg)
    grasp_q = pick_q
    if config.face_cube:  # the right frame's -x (the gripper's direction) towards the cube
        if right_base_xy is None:
            raise ValueError("ScriptConfig.face_cube needs right_base_xy (JointIK.base_xy[RIGHT]); "
                             "pass it or use ScriptConfig(face_cube=False)")
        dx, dy = box[:2] - np.asarray(right_base_xy)
        grasp_q = _quat_mul(_axis_angle([0, 0, 1], np.rad2deg(np.arctan2(-dy, -dx))), pick_q)
    meet_left_q = _axis_angle([1, 0, 0], 90.0)
    level_q = np.array([1.0, 0, 0, 0])
    end = config.horizon
    W = lambda t, *rest: Waypoint(t if t == end else int(round(t * config.time_scale)), *rest)
    left = [
        W(0, start_left[0], start_left[1], 0.0),  # rest
        W(100, meet + [-0.1, 0, -0.02], meet_left_q, 1.0),  # open, beside the meeting point
        W(260, meet + [0.02, 0, -0.02], meet_left_q, 1.0),  # around the cube
        W(310, meet + [0.02, 0, -0.02], meet_left_q, 0.0),  # close on it
        W(360, meet + [-0.1, 0, -0.02], level_q, 0.0),  # pull it away
        W(end, meet + [-0.1, 0, -0.02], level_q, 0.0),
    ]
    right = [
        W(0, start_right[0], start_right[1], 0.0),  # rest
        W(90, box + [0, 0, config.approach_height], grasp_q, 1.0),  # above the cube, open
        W(130, box + [0, 0, config.grasp_depth], grasp_q, 1.0),  # down
        W(170, box + [0, 0, config.grasp_depth], grasp_q, 0.0),  # close
        W(200, meet + [0.05, 0, 0], pick_q, 0.0),  # lift towards the meeting point
        W(220, meet, pick_q, 0.0),  # meet
        W(310, meet, pick_q, 1.0),  # let go
        W(360, meet + [0.1, 0, 0], pick_q, 1.0),  # withdraw
        W(end, meet + [0.1, 0, 0], pick_q, 1.0),
    ]
    return left, right


def interpolate(waypoints: list[Waypoint], horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step targets `(xyz [T, 3], quat [T, 4], gripper [T])` for steps 0..T-1: linear between
    waypoints (quaternions normalised after the blend, as a mocap would normalise them)."""
    ts = np.array([w.t for w in waypoints], np.float64)
    if ts[0] != 0 or np.any(np.diff(ts) <= 0) or ts[-1] < horizon - 1:
        raise ValueError(f"waypoint times must start at 0, increase, and reach {horizon - 1}; got {ts.tolist()}")
    t = np.arange(horizon, dtype=np.float64)
    xyz = np.stack([np.interp(t, ts, [w.xyz[k] for w in waypoints]) for k in range(3)], -1)
    quat = np.stack([np.interp(t, ts, [w.quat[k] for w in waypoints]) for k in range(4)], -1)
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    grip = np.interp(t, ts, [w.gripper for w in waypoints])
    return xyz, quat, grip


@functools.cache
def weld_relpose() -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Per arm (pos [3], quat [4]) of the gripper link in the frame of ACT's end-effector target:
    the offset gym-aloha's end-effector XML welds between each mocap body and gripper link (the
    weld has no `relpose`, so MuJoCo takes the pose at `qpos0`; the same numbers under 2.3.7 and 3.x).
    The plan's coordinates are those of that target, a point 13.5 cm ahead of the gripper link,
    between the fingers."""
    m = mujoco.MjModel.from_xml_path(str(aloha.assets_dir() / "bimanual_viperx_end_effector_transfer_cube.xml"))
    assert m.neq == 2 and all(m.eq_type == mujoco.mjtEq.mjEQ_WELD), (m.neq, m.eq_type)
    return tuple((m.eq_data[i, 3:6].copy(), m.eq_data[i, 6:10].copy()) for i in range(2))  # type: ignore[return-value]


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, np.float64), np.asarray(quat, np.float64))
    return out


def _conj(quat: np.ndarray) -> np.ndarray:
    return np.array([quat[0], -quat[1], -quat[2], -quat[3]])


def tcp_to_link(arm: int, xyz: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gripper-link pose for a target (TCP) pose: link = target composed with the weld offset."""
    rp, rq = weld_relpose()[arm]
    return np.asarray(xyz) + _rotate(quat, rp), _quat_mul(quat, rq)


def link_to_tcp(arm: int, xyz: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target (TCP) pose of a gripper-link pose (the inverse of `tcp_to_link`)."""
    rp, rq = weld_relpose()[arm]
    q = _quat_mul(quat, _conj(rq))
    return np.asarray(xyz) - _rotate(q, rp), q


class JointIK:
    """Damped least-squares IK for the gripper links of the joint model (a kinematics-only MjData).

    Each solve runs in two passes. The first also pulls the arm towards a rest posture
    (`posture_weight`): where the wrist angle crosses zero, forearm roll and wrist rotate share
    one axis and any opposite turn of the two leaves the gripper where it is, so plain damped least
    squares drifts along that turn and ends a half turn away, at +pi/-pi or -pi/+pi depending
    on the cube. The pull keeps both rolls near the rest posture's. The second pass is plain
    damped least squares from there, so the solution's pose error does not carry the pull's bias.
    """

    def __init__(self, model: mujoco.MjModel, damping: float = 0.1, tol: float = 1e-6, max_iters: int = 100,
                 posture_weight: float = 0.1):
        self.model, self.data = model, mujoco.MjData(model)
        self.body = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in GRIPPER_BODY]
        self.damping, self.tol, self.max_iters, self.posture_weight = damping, tol, max_iters, posture_weight
        self.lo, self.hi = model.jnt_range[:16, 0].copy(), model.jnt_range[:16, 1].copy()
        mujoco.mj_kinematics(model, self.data)
        self.base_xy = [self.data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n), :2].copy() for n in BASE_BODY]
        """World (x, y) of each arm's base."""

    def pose(self, qpos16: np.ndarray, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """(xyz, quat) of an arm's gripper link for the 16 robot joint positions."""
        d = self.data
        d.qpos[:16] = qpos16
        mujoco.mj_kinematics(self.model, d)
        return d.xpos[self.body[arm]].copy(), d.xquat[self.body[arm]].copy()

    def solve(self, qpos16: np.ndarray, arm: int, xyz: np.ndarray, quat: np.ndarray,
              rest: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Joint angles `[6]` of `arm` that put its gripper link at (xyz, quat), from `qpos16`;
        returns them and the final pose error (position m and rotation rad, 2-norm of both).
        `rest` (`[6]`, default the arm's joints in `aloha.START_ARM_POSE`) is the posture the first
        pass is pulled towards."""
        idx = ARM_QPOS[arm]
        rest = aloha.START_ARM_POSE[idx] if rest is None else np.asarray(rest, np.float64)
        q = np.array(qpos16, np.float64)
        quat = np.asarray(quat, np.float64)
        q, _ = self._iterate(q, arm, xyz, quat, rest, self.posture_weight)
        q, err = self._iterate(q, arm, xyz, quat, rest, 0.0)
        return q[idx], err

    def _iterate(self, q: np.ndarray, arm: int, xyz: np.ndarray, quat: np.ndarray, rest: np.ndarray,
                 mu: float) -> tuple[np.ndarray, float]:
        """Up to `max_iters` steps of min |J dq - e|^2 + damping^2 |dq|^2 + mu^2 |q + dq - rest|^2."""
        m, d, b, idx = self.model, self.data, self.body[arm], ARM_QPOS[arm]
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        rot = np.zeros(3)
        err = np.inf
        for _ in range(self.max_iters):
            d.qpos[:16] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mju_subQuat(rot, quat, d.xquat[b])  # xquat * exp(rot) = quat, rot in the link frame
            e = np.concatenate([xyz - d.xpos[b], d.xmat[b].reshape(3, 3) @ rot])
            err = float(np.linalg.norm(e))
            if err < self.tol:
                break
            mujoco.mj_jacBody(m, d, jacp, jacr, b)
            J = np.concatenate([jacp[:, idx], jacr[:, idx]])  # [6, 6]
            A = J.T @ J + (self.damping**2 + mu**2) * np.eye(6)
            dq = np.linalg.solve(A, J.T @ e + mu**2 * (rest - q[idx]))
            q[idx] = np.clip(q[idx] + dq, self.lo[idx], self.hi[idx])
        return q, err


def plan_to_joint_targets(ik: JointIK, box_pose: np.ndarray, config: ScriptConfig = ScriptConfig()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The joint-target actions `[T, 14]` of the plan for a cube pose, and the IK error per step
    `[T, 2]` (left, right). Gripper targets are the plan's, the arm targets the IK solutions."""
    q = aloha.START_ARM_POSE.copy()
    starts = [link_to_tcp(arm, *ik.pose(q, arm)) for arm in (LEFT, RIGHT)]
    plans = transfer_plan(box_pose[:3], starts[LEFT], starts[RIGHT], config, ik.base_xy[RIGHT])
    T = config.horizon
    targets = [interpolate(p, T) for p in plans]
    actions = np.zeros((T, aloha.ACTION_DIM), np.float32)
    errors = np.zeros((T, 2), np.float64)
    for t in range(T):
        for arm in (LEFT, RIGHT):
            xyz, quat, grip = (x[t] for x in targets[arm])
            q[ARM_QPOS[arm]], errors[t, arm] = ik.solve(q, arm, *tcp_to_link(arm, xyz, quat))
            cols = slice(7 * arm, 7 * arm + 6)
            actions[t, cols] = q[ARM_QPOS[arm]]
            actions[t, 7 * arm + 6] = grip
    return actions, errors


@dataclasses.dataclass(frozen=True)
class Episode:
    """One replayed episode in the joint env (frames 0..n-1: the observation and the action taken there)."""

    seed: int
    """Cube seed (gym-aloha's `reset(seed=...)`)."""
    state: np.ndarray
    """`[n, 14]` float32 joint state observed before each action."""
    qpos: np.ndarray
    """`[n, 23]` float64 positions observed before each action (what images are drawn from)."""
    action: np.ndarray
    """`[n, 14]` float32 joint targets."""
    reward: np.ndarray
    """`[n]` float32 stage after each action."""
    success: bool
    """The last action reached stage 4."""

    @property
    def length(self) -> int:
        return int(self.action.shape[0])


def replay(env: aloha.AlohaEnv, seed: int, actions: np.ndarray) -> Episode:
    """Play joint targets from `reset_seed(seed)` until success, time-out or the end of `actions`."""
    state, obs = env.reset_seed(seed)
    states, qposs, acts, rewards = [], [], [], []
    success = False
    for a in actions:
        states.append(obs.state)
        qposs.append(obs.qpos)
        acts.append(np.asarray(a, np.float32))
        state, obs, r, done, info = env.step(state, a)
        rewards.append(r)
        if done:
            success = bool(info["success"])
            break
    return Episode(seed=int(seed), state=np.stack(states), qpos=np.stack(qposs), action=np.stack(acts),
                   reward=np.asarray(rewards, np.float32), success=success)


def scripted_episode(env: aloha.AlohaEnv, seed: int, ik: JointIK | None = None,
                     config: ScriptConfig = ScriptConfig()) -> Episode:
    """The plan for seed's cube, converted to joint targets and replayed in `env`."""
    ik = ik or JointIK(env.model)
    box = aloha.sample_box_pose(seed)
    actions, _ = plan_to_joint_targets(ik, box, dataclasses.replace(config, horizon=max(config.horizon, env.max_steps)))
    return replay(env, seed, actions[: env.max_steps])
