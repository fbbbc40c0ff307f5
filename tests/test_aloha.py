"""AlohaTransferCube: the env adapter against gym-aloha itself, render on demand, success and time-out,
the scripted demonstrations (IK conversion) and the LeRobot-layout dataset round trip.

Needs the `aloha` extra (in the `test` extra: `pip install -e '.[test]'`) and a headless GL (Mesa EGL).
Imported plainly, not skipped: a missing or broken install is an error of the test run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arli.envs import aloha  # first: it picks the headless GL before mujoco loads
import gym_aloha  # noqa: E402, F401
import pyarrow  # noqa: E402, F401  (the LeRobot-layout datasets)

from arli.pretrain import aloha_script  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = aloha.AlohaEnv()
    yield e
    e.close()


@pytest.fixture(scope="module")
def plan(env):
    """Joint targets of the scripted plan for cube seed 0 (400 steps)."""
    ik = aloha_script.JointIK(env.model)
    actions, errors = aloha_script.plan_to_joint_targets(ik, aloha.sample_box_pose(0))
    return actions, errors


def test_steps_like_gym_aloha(env, plan):
    """Same seed, same joint targets: qpos bitwise equal and the same reward stage at every step as
    gym-aloha's own task on dm_control's physics (its three per-step camera renders left out)."""
    import gym_aloha
    from dm_control import mujoco as dm_mujoco
    from dm_control.rl import control
    from gym_aloha.constants import DT
    from gym_aloha.tasks import sim as ga_sim

    class NoImages(ga_sim.TransferCubeTask):
        def get_observation(self, physics):
            return {"qpos": self.get_qpos(physics)}

    physics = dm_mujoco.Physics.from_xml_path(str(aloha.assets_dir() / "bimanual_viperx_transfer_cube.xml"))
    ref = control.Environment(physics, NoImages(), float("inf"), control_timestep=DT, flat_observation=False)
    state, obs = env.reset_seed(0)
    ga_sim.BOX_POSE[0] = gym_aloha.utils.sample_box_pose(0)
    ref.reset()
    assert np.array_equal(physics.data.qpos, obs.qpos)
    actions, _ = plan
    stages = []
    for t in range(216):
        state, obs, r, done, info = env.step(state, actions[t])
        ts = ref.step(actions[t])
        assert np.array_equal(physics.data.qpos, obs.qpos), t
        assert r == ts.reward, (t, r, ts.reward)
        assert np.allclose(obs.state, ref.task.get_qpos(physics), atol=1e-6), t
        stages.append(int(r))
        if done:
            break
    assert set(stages) >= {0, 2, 4}, sorted(set(stages))  # the comparison covered lift and transfer


def test_render_on_demand_equals_full_render(env, plan):
    """An image drawn later from an observation equals the one drawn live at that step."""
    full = aloha.AlohaEnv(aloha.AlohaConfig(render_every_step=True))
    actions, _ = plan
    s_full, o_full = full.reset_seed(0)
    s, o = env.reset_seed(0)
    kept = {}
    for t in range(180):
        if t in (0, 60, 150, 179):
            kept[t] = (o_full.image, o, s)
        s_full, o_full, *_ = full.step(s_full, actions[t])
        s, o, *_ = env.step(s, actions[t])
        assert o.image is None
    for t, (live, obs, state) in kept.items():  # drawn now, many steps later
        assert live.shape == (64, 64, 3) and live.dtype == np.uint8
        assert np.array_equal(env.render(obs), live), t
        assert np.array_equal(env.render(state), live), t
    assert not np.array_equal(kept[0][0], kept[150][0])  # the images do show the motion
    full.close()


def test_success_ends_the_episode_at_stage_4(env, plan):
    actions, _ = plan
    state, obs = env.reset_seed(0)
    rewards = []
    for t, a in enumerate(actions):
        state, obs, r, done, info = env.step(state, a)
        rewards.append(float(r))
        if done:
            break
    assert info["success"] and not info["truncated"] and r == 4.0
    assert max(rewards[:-1]) < 4.0 and state.t == len(rewards) < env.max_steps
    assert state.stage == 4


def test_time_out_is_truncated_not_success():
    short = aloha.AlohaEnv(aloha.AlohaConfig(max_steps=3))
    state, _ = short.reset_seed(1)
    for t in range(3):
        state, _, r, done, info = short.step(state, short.hold_action(state))
        assert done == (t == 2) and info["truncated"] == (t == 2) and not info["success"]
    with pytest.raises(ValueError, match="episode is over"):
        short.step(state, short.hold_action(state))


def test_step_is_a_function_of_its_state(env, plan):
    """Stepping from an older snapshot (the live MjData is elsewhere) gives bitwise the same result."""
    actions, _ = plan
    s0, _ = env.reset_seed(3)
    s = s0
    states = [s0]
    for t in range(40):
        s, *_ = env.step(s, actions[t])
        states.append(s)
    again = states[10]
    for t in range(10, 40):
        again, *_ = env.step(again, actions[t])
    assert np.array_equal(again.physics, states[40].physics)
    other, _ = env.reset_seed(4)  # a different episode in between
    replayed, obs, *_ = env.step(states[20], actions[20])
    assert np.array_equal(replayed.physics, states[21].physics)
    assert replayed.seed == 3 and other.seed == 4


def test_hold_action_is_the_last_joint_target(env, plan):
    state, _ = env.reset_seed(0)
    np.testing.assert_allclose(env.hold_action(state), aloha.START_ACTION)
    state, *_ = env.step(state, env.hold_action(state))
    np.testing.assert_allclose(state.physics[1:17], aloha.START_ARM_POSE, atol=2e-3)  # holding keeps the pose
    a = plan[0][5]
    state, *_ = env.step(state, a)
    assert np.array_equal(env.hold_action(state), a.astype(np.float32))


def test_bad_actions_are_rejected(env):
    state, _ = env.reset_seed(0)
    with pytest.raises(ValueError, match="14 joint targets"):
        env.step(state, np.zeros(16))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(state, np.full(14, np.nan))


def test_ik_recovers_a_reachable_pose(env):
    ik = aloha_script.JointIK(env.model, max_iters=400)  # a cold solve 0.3 rad away: the plan's are warm
    rng = np.random.default_rng(0)
    for arm in (aloha_script.LEFT, aloha_script.RIGHT):
        q = aloha.START_ARM_POSE.copy()
        q[aloha_script.ARM_QPOS[arm]] += rng.normal(0, 0.3, 6)
        xyz, quat = ik.pose(q, arm)
        sol, err = ik.solve(aloha.START_ARM_POSE, arm, xyz, quat)
        assert err < 1e-5
        q2 = aloha.START_ARM_POSE.copy()
        q2[aloha_script.ARM_QPOS[arm]] = sol
        xyz2, quat2 = ik.pose(q2, arm)
        np.testing.assert_allclose(xyz2, xyz, atol=1e-5)
        assert abs(abs(np.dot(quat2, quat)) - 1) < 1e-8
        t_xyz, t_quat = aloha_script.link_to_tcp(arm, xyz, quat)
        back = aloha_script.tcp_to_link(arm, t_xyz, t_quat)
        np.testing.assert_allclose(back[0], xyz, atol=1e-12)
        np.testing.assert_allclose(back[1], quat, atol=1e-12)


def test_tcp_is_between_the_fingers(env):
    """The plan's frame (the weld offset of gym-aloha's end-effector XML) is ~13.5 cm ahead of each
    gripper link, on the line of its fingers."""
    ik = aloha_script.JointIK(env.model)
    for arm in (aloha_script.LEFT, aloha_script.RIGHT):
        link_xyz, link_quat = ik.pose(aloha.START_ARM_POSE, arm)
        tcp_xyz, _ = aloha_script.link_to_tcp(arm, link_xyz, link_quat)
        ahead = np.empty(3)
        import mujoco

        mujoco.mju_rotVecQuat(ahead, np.array([0.1347, 0, 0]), link_quat)
        np.testing.assert_allclose(tcp_xyz - link_xyz, ahead, atol=3e-3)


@pytest.mark.parametrize("seed", [0, 7])
def test_scripted_plan_replays_to_success(env, seed):
    """EE waypoints -> IK joint targets -> joint env: the cube reaches stage 4."""
    ep = aloha_script.scripted_episode(env, seed)
    assert ep.success and ep.reward[-1] == 4.0
    assert ep.length < env.max_steps
    assert ep.state.shape == (ep.length, 14) and ep.qpos.shape == (ep.length, 23)
    np.testing.assert_allclose(ep.qpos[0, 16:23], aloha.sample_box_pose(seed))


def test_plan_keeps_both_wrist_rolls_near_rest(env, plan):
    """One mode of joint targets on both sides of the table: cube seeds 0 and 2 lie on opposite
    sides of the right arm (plain damped least squares ended them at -pi/+pi and +pi/-pi); the right
    arm's forearm roll and wrist rotate stay within a quarter turn of the rest posture's 0, and the
    two plans differ by under 1 rad in every joint at every step."""
    ik = aloha_script.JointIK(env.model)
    other, _ = aloha_script.plan_to_joint_targets(ik, aloha.sample_box_pose(2))
    for actions in (plan[0], other):
        assert np.abs(actions[:, [10, 12]]).max() < np.pi / 2
    assert np.abs(plan[0] - other).max() < 1.0, np.abs(plan[0] - other).max(0)
    assert plan[1][80:].max() < 1e-4  # exact from the approach on (the pull's bias refined away)


def test_varied_plans_differ_within_their_bounds_and_still_succeed(env, plan):
    """`aloha_script.vary`: scale 0 is the plan itself, the same generator seed the same variation,
    every change within its bound; the waypoints keep their order, the pace moves them in time,
    and a varied plan still transfers the cube."""
    base = aloha_script.ScriptConfig()
    assert aloha_script.vary(base, np.random.default_rng(0), 0.0) == base
    draws = [aloha_script.vary(base, np.random.default_rng([s, 1])) for s in range(20)]
    assert draws[3] == aloha_script.vary(base, np.random.default_rng([3, 1]))
    meet = np.array([d.meet_xyz for d in draws]) - base.meet_xyz
    assert 0.01 < np.abs(meet).max() <= 0.03
    assert all(abs(d.approach_height - base.approach_height) <= 0.02 for d in draws)
    paces = np.array([d.time_scale for d in draws])
    assert np.all(np.abs(paces - 1) <= 0.08) and paces.std() > 0.02
    zero = (np.zeros(3), np.array([1.0, 0, 0, 0]))
    slow = aloha_script.transfer_plan(np.zeros(3), zero, zero, aloha_script.ScriptConfig(time_scale=1.05, face_cube=False))
    assert [w.t for w in slow[1]] == [0, 94, 136, 178, 210, 231, 326, 378, 400]
    seed, ik = 4, aloha_script.JointIK(env.model)
    ep = aloha_script.scripted_episode(env, seed, ik, config=draws[seed])
    assert ep.success
    fixed, _ = aloha_script.plan_to_joint_targets(ik, aloha.sample_box_pose(seed))
    assert np.abs(ep.action[:200] - fixed[:200]).max() > 0.02
    with pytest.raises(ValueError, match="time_scale"):
        aloha_script.ScriptConfig(time_scale=1.2)


def test_plan_waypoints_are_validated():
    with pytest.raises(ValueError, match="start at 0"):
        aloha_script.interpolate([aloha_script.Waypoint(5, np.zeros(3), np.array([1.0, 0, 0, 0]), 0.0)], 10)
    with pytest.raises(ValueError, match="horizon"):
        aloha_script.ScriptConfig(horizon=100)


def test_dataset_round_trip(env, plan, tmp_path):
    from arli.pretrain import aloha_dataset as D

    root = tmp_path / "demos"
    records = write_tiny_demos(env, plan, root)
    info = json.loads((root / "meta" / "info.json").read_text())
    data = D.load_dataset(root)
    assert info["total_frames"] == 19 and info["total_episodes"] == 2 and info["fps"] == 50
    np.testing.assert_array_equal(data["episode_index"], [0] * 12 + [1] * 7)
    np.testing.assert_array_equal(data["frame_index"], list(range(12)) + list(range(7)))
    np.testing.assert_array_equal(data["index"], np.arange(19))
    for key, field in (("image", "images"), ("state", "state"), ("env_state", "env_state"), ("action", "action"),
                       ("reward", "reward")):
        np.testing.assert_array_equal(data[key], np.concatenate([getattr(r, field) for r in records]), err_msg=key)
    assert data["done"].tolist() == [False] * 11 + [True] + [False] * 6 + [True]
    assert not data["success"].any()  # 12 and 7 steps do not reach the transfer

    meta = json.loads((root / "meta" / "info.json").read_text())
    assert meta["codebase_version"] == "v3.0" and meta["features"]["observation.images.top"]["dtype"] == "image"
    assert meta["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    eps = D.load_episodes(root)
    assert [(e["dataset_from_index"], e["dataset_to_index"], e["seed"]) for e in eps] == [(0, 12, 0), (12, 19, 5)]
    stats = json.loads((root / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], data["action"].astype(np.float64).mean(0), rtol=1e-6)
    assert np.shape(stats["observation.images.top"]["mean"]) == (3, 1, 1)
    import pandas as pd  # kinetix-env installs it (through seaborn)
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.loc[D.TASK, "task_index"] == 0  # LeRobot looks tasks up by string index
    with pytest.raises(FileExistsError):
        D.write_dataset(root, records)


def test_step_clock_drives_aloha_with_an_image_policy_rendering_only_what_it_reads(env):
    """The host engine's step clock on the MuJoCo env (not jitted) with an image flow policy: every
    tick plays a committed action, and the renderer runs once per observation a policy reads (the
    backbone's s_{t-d} and pi_rl's s_{t-d_rl}), never for the other steps."""
    import jax
    from flax import nnx

    from arli.config import Timing
    from arli.policies import flow
    from arli import mdp
    from arli.policies.rtc import RTCConfig
    from arli.drivers.host import Engine, StepClock
    from arli.policies.protocol import FlowBackend

    cfg = flow.FlowPolicyConfig(obs_dim=env.view_dim, action_dim=env.action_dim, H=8, hidden=32, depth=1, context_dim=16,
                                image_shape=env.image_shape, cnn_filters=4, cnn_layers=2, cnn_features=16)
    v = env.view(env.reset_seed(0)[1])
    assert v.shape == (env.view_dim,) and 0.0 <= v[:-14].min() and v[:-14].max() <= 1.0 and v[:-14].max() > 0
    renders = []
    render = env.render
    env.render = lambda obs: renders.append(1) or render(obs)
    try:
        spec = mdp.RolloutSpec(timing=Timing(H=8, e=4, d=2, d_rl=1), rtc=RTCConfig())
        clock = StepClock(env, Engine(spec, FlowBackend(flow.FlowPolicy(cfg, rngs=nnx.Rngs(0)))), jax.random.PRNGKey(0))
        outs = [clock.cycle(jax.random.PRNGKey(i)) for i in range(6)]
    finally:
        del env.render
    played = [p for o in outs for p in o.executed]
    assert clock.t == len(played) >= 24 and all(p.how == "committed" for p in played)
    assert len(renders) == len(clock.views) <= 2 * 7 + 1 < clock.t, (len(renders), clock.t)
    assert all(o.transition is not None and o.transition["obs"].shape == (2 * env.view_dim + 2 * env.action_dim,)
               for o in outs)


def write_tiny_demos(env, plan, root, lengths=((0, 12), (5, 7))):
    """A LeRobot-layout folder of short replays of the scripted plan (seed, steps) each."""
    from arli.pretrain import aloha_dataset as D

    actions, _ = plan
    records = []
    for seed, n in lengths:
        ep = aloha_script.replay(env, seed, actions[:n])
        images = np.stack([env.render(aloha.AlohaObs(state=s, qpos=q)) for s, q in zip(ep.state, ep.qpos)])
        records.append(D.EpisodeRecord(images=images, state=ep.state, env_state=ep.qpos[:, 16:23].astype(np.float32),
                                       action=ep.action, reward=ep.reward, success=ep.success, seed=seed))
    D.write_dataset(root, records, data_files_size_in_mb=1)
    return records


def test_bc_chunks_and_image_base_policy_from_demonstrations(env, plan, tmp_path):
    """Each frame starts a chunk of its episode's next H targets, the hold (its last target) past the
    end and masked out; observations are `AlohaEnv.view`'s vector; BC gives an image flow policy
    the env's engine can load."""
    from arli.pretrain import aloha as A
    from arli.pretrain import aloha_dataset as D

    records = write_tiny_demos(env, plan, tmp_path / "demos")
    data = A.chunk_dataset(D.load_dataset(tmp_path / "demos"), H=8)
    assert data["obs"].shape == (19, env.view_dim) and data["actions"].shape == (19, 8, 14)
    first = records[0]
    np.testing.assert_allclose(data["obs"][3], env.view(aloha.AlohaObs(state=first.state[3], qpos=None,
                                                                       image=first.images[3])), atol=1e-6)
    np.testing.assert_array_equal(data["actions"][2], first.action[2:10])
    np.testing.assert_array_equal(data["mask"][9], [True, True, True] + [False] * 5)  # frames 9, 10, 11 remain
    np.testing.assert_array_equal(data["actions"][9, 3:], np.repeat(first.action[-1:], 5, axis=0))
    np.testing.assert_array_equal(data["episode"], [0] * 12 + [1] * 7)
    cfg = A.AlohaBCConfig(H=8, epochs=2, hidden=16, depth=1, context_dim=8, cnn_filters=4, cnn_layers=2, cnn_strided=1, cnn_features=8,
                          batch_size=8)
    policy, meta = A.train_base(tmp_path / "demos", cfg, progress=False)
    assert policy.config.obs_dim == env.view_dim and policy.config.image_shape == env.image_shape
    assert meta["demo_samples"] == 19 and meta["demo_episodes"] == 2 and np.isfinite(meta["bc_loss"]).all()


def test_pixel_finetune_smoke_on_aloha(env, plan, tmp_path, monkeypatch):
    """`arli finetune` on aloha/transfer_cube: the host engine's loop with pixel SAC (images of s_rl
    stacked along channels) from an image base policy, warm-up, updates, an evaluation, a checkpoint.
    The buffer's s_rl hold the env's view (image, then joint state) of the steps each decision saw,
    at the offsets the CNN reads them from, and training moves both CNNs (actor's and critic's)."""
    import jax
    from flax import nnx
    from test_host import record_training_cycles

    from arli import loop, presets, schedule, train
    from arli.agents.sac import SACConfig
    from arli.config import Timing
    from arli.policies import flow
    from arli.pretrain import aloha as A

    write_tiny_demos(env, plan, tmp_path / "demos")
    cfg = A.AlohaBCConfig(H=8, epochs=1, hidden=16, depth=1, context_dim=8, cnn_filters=4, cnn_layers=2, cnn_strided=1, cnn_features=8,
                          batch_size=8)
    policy, meta = A.train_base(tmp_path / "demos", cfg, progress=False)
    flow.save_policy(tmp_path / "base.msgpack", policy, meta)
    run = presets.FinetuneConfig(
        env="aloha/transfer_cube", method="arli_rtc", base_policy=str(tmp_path / "base.msgpack"), timing=Timing(8, 4, 2, 1),
        sac=SACConfig(hidden=16, depth=1, num_critics=2, batch_size=8, utd=1, b_w=2.0, encoder_filters=4, encoder_layers=2,
                      encoder_features=8),
        num_envs=1, env_steps=40, warmup_transitions=4, eval_every=20, eval_episodes=1, buffer_capacity=64, seeds=(0,))
    played = record_training_cycles(monkeypatch)
    summary = train.finetune(run, tmp_path / "run", progress=False)
    monkeypatch.undo()
    assert summary["env_steps"] >= 40 and len(summary["curve"]) >= 2
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["train/transitions"][0] >= 10 and np.isfinite(rows[-1]["critic/loss"][0])
    assert (tmp_path / "run" / "checkpoint.msgpack").exists()
    spec = train.rollout_spec(run)
    start = loop.init_state(run, env, spec, np.int32(0))
    agent = start.agent
    offsets = agent.config.image_offsets
    assert offsets == (0, env.view_dim + 2 * 14) and agent.actor.trunk is not None

    ts, _ = train.load_run_state(tmp_path / "run", run, jax.tree_util.tree_map(lambda x: x[None], start))
    # the buffer holds the played transitions in order, each s_rl with the env's view of s_{S_j} at
    # the first offset and of s_{S_j + d - d_rl} (the step pi_rl decided at) at the second
    decided = [c for c in played if c.out.transition is not None]
    n = int(ts.buffer.size[0])
    assert n == len(decided) == rows[-1]["train/transitions"][0] < run.buffer_capacity
    stored = np.asarray(ts.buffer.data["obs"][0, :n])
    pixels = int(np.prod(env.image_shape))
    for k, c in enumerate(decided):
        np.testing.assert_array_equal(stored[k], np.asarray(c.out.transition["obs"]))
        for off, t in zip(offsets, (schedule.backbone_obs_step(run.timing, c.decision),
                                    schedule.rl_obs_step(run.timing, c.decision))):
            view = env.view(c.obs[t])
            np.testing.assert_array_equal(stored[k, off:off + env.view_dim], view, err_msg=f"transition {k}, step {t}")
            assert view[:pixels].std() > 0.01  # a real picture, not a blank one
    # training moved the actor's and the critic's CNN (their first and last layers included)
    for name in ("actor", "critic"):
        before = jax.tree_util.tree_leaves(nnx.state(getattr(agent, name).trunk))
        after = jax.tree_util.tree_leaves(nnx.state(getattr(ts.agent, name).trunk))
        moved = [float(np.abs(np.asarray(b) - np.asarray(a[0])).max()) for b, a in zip(before, after)]
        assert len(moved) >= 4 and min(moved) > 1e-5, (name, moved)


def test_model_card_gives_each_noise_table():
    from arli.pretrain import aloha as A

    table = {"0": {"async": 0.9, "rtc": 0.9, "sync": 0.9}, "20": {"async": 0.2, "rtc": 0.5, "sync": 0.0}}
    card = A.model_card({"demo_episodes": 60, "demo_samples": 12840, "bc": {"H": 50}, "bc_loss": [1.0, 0.5]},
                        {"episodes": 50, "preset": "cpu_aloha", "e": 25, "H": 50, "first_chunk": "hold",
                         "by_noise": {"repeated": table, "full": table}})
    assert card.count("| 20 | 0.200 | 0.500 | 0.000 |") == 2 and "60 scripted episodes" in card and "loss 0.5" in card
    assert "varied" not in card and "velocity" in card
    stats = {"vary": 1.0, "successes": 60, "attempts": 61, "command": "python benchmarks/aloha_demos.py --episodes 60"}
    card = A.model_card({"demo_episodes": 60, "bc": {"prediction": "action"}}, {"by_noise": {"repeated": table}}, stats)
    assert "varied by `aloha_script.vary` at scale 1" in card and "60 of 61 seeds" in card and "clean chunk" in card
