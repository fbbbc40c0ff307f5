"""How well gym-aloha's end-effector (mocap weld) scene holds the gripper on its target, per MuJoCo version.

    python benchmarks/aloha_weld.py --xml <gym_aloha>/assets/bimanual_viperx_end_effector_transfer_cube.xml \
        [--out results/aloha/mujoco_weld.json]

Needs only `mujoco` (any version; numpy < 2 for 2.3.7), so the same file runs under MuJoCo 2.3.7
(the version ACT pins) and under this project's 3.x, and merges its record into `--out` keyed by
version. It places the left mocap body where ACT's scripted policy starts it (the gripper link's
pose at the start joints, identity orientation), lets the arm settle, then lowers the mocap 10 cm,
and reports how far the gripper link is from where the weld should hold it (the mocap pose composed
with the weld's compiled `relpose`): position error (m) and rotation error (deg). With `--episodes N`
it also plays the pick-and-transfer plan (`arli.pretrain.aloha_script.transfer_plan`, ACT's
waypoints, mocap start poses as ACT sets them) in that end-effector scene for cube seeds 0..N-1 and
reports the highest reward stage each reaches (4 = success), i.e. ACT's data collection before its
joint replay. Run it with `PYTHONPATH=src` so `arli` imports without its JAX dependencies.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import mujoco
import numpy as np

START = [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239, 0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239]
MOCAP_LEFT = [-0.31718881, 0.5, 0.29525084]
MOCAP_RIGHT = [0.31718881, 0.49999888, 0.29525084]


def weld_error(m, d, body: int) -> tuple[float, float]:
    """(position m, rotation deg) of the gripper link away from the left mocap composed with relpose."""
    rel_p, rel_q = m.eq_data[0, 3:6], m.eq_data[0, 6:10]
    target_p = np.empty(3)
    mujoco.mju_rotVecQuat(target_p, rel_p, d.mocap_quat[0])
    target_p += d.mocap_pos[0]
    target_q = np.empty(4)
    mujoco.mju_mulQuat(target_q, d.mocap_quat[0], rel_q)
    rot = np.empty(3)
    mujoco.mju_subQuat(rot, target_q, d.xquat[body])
    return float(np.linalg.norm(d.xpos[body] - target_p)), float(np.degrees(np.linalg.norm(rot)))


def box_pose(seed: int) -> np.ndarray:
    """gym-aloha's cube pose rule (`utils.sample_box_pose`), restated: it is not installed beside 2.3.7."""
    pos = np.random.RandomState(seed).uniform([0.0, 0.4, 0.05], [0.2, 0.6, 0.05])
    return np.concatenate([pos, [1.0, 0, 0, 0]])


def ee_episode(m, seed: int) -> int:
    """Highest reward stage of the plan played through the mocap bodies of the end-effector scene."""
    from arli.envs.aloha import gripper_to_finger, stage_geoms, stage_of
    from arli.pretrain.aloha_script import ScriptConfig, interpolate, transfer_plan

    d = mujoco.MjData(m)
    box = box_pose(seed)
    d.qpos[:16] = START
    d.qpos[16:23] = box
    d.mocap_pos[0], d.mocap_quat[0] = MOCAP_LEFT, [1, 0, 0, 0]
    d.mocap_pos[1], d.mocap_quat[1] = MOCAP_RIGHT, [1, 0, 0, 0]
    d.ctrl[:] = [0.021, -0.021, 0.021, -0.021]
    mujoco.mj_forward(m, d)
    ident = np.array([1.0, 0, 0, 0])
    left, right = transfer_plan(box[:3], (np.array(MOCAP_LEFT), ident), (np.array(MOCAP_RIGHT), ident),
                                ScriptConfig(face_cube=False))  # ACT's plan as it is
    (lx, lq, lg), (rx, rq, rg) = interpolate(left, 400), interpolate(right, 400)
    geoms = stage_geoms(m)
    n_sub = int(round(0.02 / m.opt.timestep))
    best = 0
    for t in range(400):
        d.mocap_pos[0], d.mocap_quat[0], d.mocap_pos[1], d.mocap_quat[1] = lx[t], lq[t], rx[t], rq[t]
        gl, gr = gripper_to_finger(lg[t]), gripper_to_finger(rg[t])
        d.ctrl[:] = [gl, -gl, gr, -gr]
        mujoco.mj_step(m, d, n_sub)
        mujoco.mj_forward(m, d)
        best = max(best, stage_of(d, geoms))
    return best


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--xml", required=True, help="gym-aloha's bimanual_viperx_end_effector_transfer_cube.xml")
    p.add_argument("--out", default="results/aloha/mujoco_weld.json")
    p.add_argument("--episodes", type=int, default=0, help="also play the plan in the mocap scene for this many seeds")
    args = p.parse_args(argv)
    m = mujoco.MjModel.from_xml_path(args.xml)
    d = mujoco.MjData(m)
    d.qpos[:16] = START
    d.mocap_pos[0], d.mocap_quat[0] = MOCAP_LEFT, [1, 0, 0, 0]
    d.mocap_pos[1], d.mocap_quat[1] = MOCAP_RIGHT, [1, 0, 0, 0]
    d.ctrl[:] = [0.021, -0.021, 0.021, -0.021]
    mujoco.mj_forward(m, d)
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "vx300s_left/gripper_link")
    steps = int(round(0.8 / m.opt.timestep))
    mujoco.mj_step(m, d, steps)
    rest = weld_error(m, d, body)
    d.mocap_pos[0] = np.asarray(MOCAP_LEFT) - [0, 0, 0.1]
    mujoco.mj_step(m, d, int(round(1.0 / m.opt.timestep)))
    low = weld_error(m, d, body)
    record = {
        "command": "PYTHONPATH=src python benchmarks/aloha_weld.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "weld_relpose_left": {"pos": m.eq_data[0, 3:6].round(5).tolist(), "quat": m.eq_data[0, 6:10].round(5).tolist()},
        "weld_relpose_right": {"pos": m.eq_data[1, 3:6].round(5).tolist(), "quat": m.eq_data[1, 6:10].round(5).tolist()},
        "after_0.8s_at_start": {"pos_err_m": round(rest[0], 4), "rot_err_deg": round(rest[1], 2)},
        "after_1s_10cm_lower": {"pos_err_m": round(low[0], 4), "rot_err_deg": round(low[1], 2)},
        "left_gripper_quat_end": d.xquat[body].round(4).tolist(),
    }
    if args.episodes:
        stages = [ee_episode(m, seed) for seed in range(args.episodes)]
        record["mocap_plan_max_stage_per_seed"] = stages
        record["mocap_plan_success"] = f"{sum(s == 4 for s in stages)}/{len(stages)}"
    out = Path(args.out)
    data = json.loads(out.read_text()) if out.exists() else {}
    data.setdefault("what", __doc__.split("\n")[0])
    data[f"mujoco {mujoco.__version__}"] = record
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
