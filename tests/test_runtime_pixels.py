"""Online RL on an image env: pi_rl's pixel SAC config comes from the same function as the simulated
loop's, the replay buffer's size is checked, and `arli online` on AlohaTransferCube records the
env's view (its camera image, then the joint state) and trains and publishes pixel SAC, which the
actor then plays (a real actor, robot, renderer and learner process).

Needs the `aloha` extra and a headless GL (Mesa EGL), as tests/test_aloha.py."""

from __future__ import annotations

import dataclasses

from arli.envs import aloha  # first: it picks the headless GL before mujoco loads

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from flax import nnx  # noqa: E402

from arli import checkpoint, loop, presets, train  # noqa: E402
from arli.agents.sac import SACConfig  # noqa: E402
from arli.config import ConfigError  # noqa: E402
from arli.envs.toy import ToyEnv  # noqa: E402
from arli.policies import flow  # noqa: E402
from arli.runtime import episodes as E  # noqa: E402
from arli.runtime import learner as L  # noqa: E402
from arli.runtime import online, realtime  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = aloha.AlohaEnv()
    yield e
    e.close()


def _with_delays(spec, d: int, d_rl: int):
    return dataclasses.replace(spec, timing=realtime.realtime_timing(spec.timing, d, d_rl, 50.0))


def test_online_pi_rl_gets_the_simulated_loops_pixel_sac_config(env):
    """aloha-real-cpu on its env and delays gives the SACConfig cpu_aloha's simulated loop builds
    (one function fills both; the online preset trains at UTD 1); a vector env, or a robot without
    an env, keeps the learner's config; feature pruning cannot apply to images, in either."""
    sim = presets.get_preset("cpu_aloha")
    want = loop.agent_config(sim, env, train.rollout_spec(sim))
    cfg = online.get_preset("aloha_real_cpu")
    spec = _with_delays(online.online_spec(cfg, sim.timing.H), sim.timing.d, sim.timing.d_rl)
    got = online.pi_rl_config(cfg, env, spec)
    assert want == loop.pixel_sac_config(loop.sac_config(sim), env, train.rollout_spec(sim))
    assert got == dataclasses.replace(want, utd=1)  # the online preset's only change: what a CPU learner sustains
    assert got.pixels and got.image_shape == (64, 64, 3) == env.image_shape
    assert got.image_offsets == (0, env.view_dim + sim.timing.d * env.action_dim)  # s_{t-d}, then s_{t-d_rl}
    assert (got.num_critics, got.batch_size, got.encoder_filters, got.encoder_strided, got.b_w) == (2, 128, 16, 2, 2.0)
    dsrl_spec = _with_delays(online.online_spec(dataclasses.replace(cfg, method="dsrl"), 50), 20, 10)
    assert online.pi_rl_config(cfg, env, dsrl_spec).image_offsets == (0,)  # DSRL's s_rl is s_{t-d} alone
    toy = presets.get_preset("debug_toy")
    assert loop.agent_config(toy, ToyEnv(), train.rollout_spec(toy)) == toy.sac
    assert online.pi_rl_config(cfg, ToyEnv(), spec) == online.pi_rl_config(cfg, None, spec) == cfg.learner.sac
    pruned = dataclasses.replace(spec, rl_features=(0, 1))
    with pytest.raises(ConfigError, match="rl-obs all"):
        online.pi_rl_config(cfg, env, pruned)
    with pytest.raises(ConfigError, match="rl-obs all"):
        loop.agent_config(sim, env, dataclasses.replace(train.rollout_spec(sim), rl_features=(0, 1)))


def test_pixel_layout_round_trips_and_the_buffer_is_sized_before_it_is_made(env):
    conf = presets.get_preset("cpu_aloha").sac
    pixels = L.pixel_layout(dataclasses.replace(conf, image_shape=env.image_shape, image_offsets=(0, 12330)))
    assert pixels == {"image_shape": [64, 64, 3], "image_offsets": [0, 12330]}
    assert L.with_pixels(conf, pixels).pixels and L.pixel_layout(L.with_pixels(conf, pixels)) == pixels
    assert L.pixel_layout(conf) is None and L.with_pixels(conf, None) == conf
    R = 2 * env.view_dim + 20 * env.action_dim  # ARLI's s_rl at d = 20
    cfg = online.get_preset("aloha_real_cpu").learner
    assert L.buffer_bytes(cfg.buffer_capacity, R, 14) == 4_000 * (2 * R + 14 + 3) * 4 < 2**30  # ~0.8 GB
    L.check_buffer_fits(cfg, R, 14, memory=4 * 2**30)
    rows = 2**31 // L.buffer_bytes(1, R, 14)  # half of 4 GiB
    with pytest.raises(ConfigError, match=f"buffer-capacity \\(at most {rows} here"):
        L.check_buffer_fits(L.LearnerConfig(), R, 14, memory=4 * 2**30)  # the default 100k rows: ~20 GB
    L.check_buffer_fits(dataclasses.replace(cfg, buffer_capacity=rows), R, 14, memory=4 * 2**30)


def _tiny_base(env, path) -> None:
    """An untrained image flow policy (H 8) whose chunks stay near the reset pose."""
    cfg = flow.FlowPolicyConfig(obs_dim=env.view_dim, action_dim=env.action_dim, H=8, hidden=16, depth=1, context_dim=8,
                                image_shape=env.image_shape, cnn_filters=4, cnn_layers=2, cnn_strided=2, cnn_features=8,
                                action_loc=tuple(aloha.START_ACTION), action_scale=(0.05,) * env.action_dim)
    flow.save_policy(path, flow.FlowPolicy(cfg, rngs=nnx.Rngs(0)), {})


@pytest.mark.slow
def test_arli_online_on_aloha_records_images_and_trains_and_plays_pixel_sac(env, tmp_path):
    """A few seconds of `arli online` on aloha/transfer_cube (tiny base policy and pixel SAC, 1 s
    episodes at 20 Hz): every decision records the robot's view (64x64x3 image in [0, 1], then the
    joint state) as float32, pi_rl's s_rl holds s_{t-d} and s_{t-d_rl} at the offsets the learner's
    CNN reads, the learner's buffer holds exactly those rows, it trained past its offline steps and
    published, and the actor then decided with the published pixel pi_rl."""
    _tiny_base(env, tmp_path / "base.msgpack")
    sac = SACConfig(hidden=16, depth=1, num_critics=2, batch_size=8, utd=1, b_w=2.0, encoder_filters=4, encoder_layers=2,
                    encoder_features=8, encoder_strided=2)
    cfg = dataclasses.replace(
        online.get_preset("aloha_real_cpu"), base_policy=str(tmp_path / "base.msgpack"), e=4, d=2, d_rl=1, rate_hz=20.0,
        duration_s=8.0, max_episode_s=1.0, split_cores=False, verbose=False,
        learner=L.LearnerConfig(sac=sac, warmup_transitions=8, offline_steps=4, buffer_capacity=256, block_steps=2,
                                checkpoint_every_s=1e6, poll_s=0.02, nice=0))
    run = tmp_path / "run"
    s = online.run_online(cfg, run)

    V, A, d = env.view_dim, env.action_dim, 2
    R, pixels = 2 * V + d * A, int(np.prod(env.image_shape))
    paths = E.list_episodes(run)
    eps = [E.read(p) for p in paths]
    raw = sum(v.nbytes for e in eps for v in e.arrays.values())
    assert sum(p.stat().st_size for p in paths) < raw / 4, "episode files are deflated"
    assert len(eps) >= 3 and s["learner"]["transitions"] == sum(e.num_transitions for e in eps) >= 8
    for e in eps:
        n, m = e.arrays["w"].shape[0], e.num_transitions
        assert e.meta["image_shape"] == [64, 64, 3]
        for k, shape in (("s_b", (n, V)), ("s_rl_obs", (n, V)), ("s_rl", (n, R)), ("obs", (m, R)), ("next_obs", (m, R))):
            assert e.arrays[k].shape == shape and e.arrays[k].dtype == np.float32, (k, e.arrays[k].shape, e.arrays[k].dtype)
        np.testing.assert_array_equal(e.arrays["s_rl"], np.concatenate(
            [e.arrays["s_b"], e.arrays["a_inter"].reshape(n, d * A), e.arrays["s_rl_obs"]], axis=1))
        np.testing.assert_array_equal(e.arrays["obs"], e.arrays["s_rl"][:m])
        images = e.arrays["s_b"][:, :pixels]  # none in the episode the run's end cut before its first decision
        assert np.all((images >= 0.0) & (images <= 1.0))
        assert all(im.std() > 0.01 for im in images), "a real picture of the scene, not a blank one"
        np.testing.assert_array_equal(np.round(images * 255) / 255, images)  # 8-bit camera pixels, kept exactly
    assert sum(e.arrays["s_b"].shape[0] for e in eps) >= 8

    learner = s["learner"]
    assert learner["gradient_steps"] > cfg.learner.offline_steps and learner["online_steps"] > 0, learner
    a = s["actor"]
    assert a["actor/param_syncs"] >= 1 and a["actor/learner_error"] is None, a
    versions = np.concatenate([e.arrays["param_version"] for e in eps])
    assert (versions == 0).any() and (versions > 0).any(), "warm-up noise first, then the published pi_rl"
    assert np.all(np.diff(versions) >= 0)
    assert sum(e.meta["policy_decisions"] for e in eps) == int((versions > 0).sum())
    w = np.concatenate([e.arrays["w"] for e in eps])
    assert np.all(np.abs(w[versions > 0]) <= sac.b_w)

    # the learner's checkpoint: pixel SAC with the images where s_rl holds them, and exactly the recorded rows
    ckpt = run / "learner" / "checkpoint.msgpack"
    meta = checkpoint.read_meta(ckpt)
    assert meta["pixels"] == {"image_shape": [64, 64, 3], "image_offsets": [0, V + d * A]} and meta["obs_dim"] == R
    agent = L.load_agent(cfg.learner, run)
    assert agent.config.pixels and agent.config.image_shape == (64, 64, 3) and agent.config.image_offsets == (0, V + d * A)
    assert agent.actor.trunk is not None and agent.critic.trunk is not None
    lr = L.Learner(cfg.learner, run, R, w.shape[1], meta["pixels"])
    assert lr.open() and int(lr.buffer.size) == learner["transitions"]
    np.testing.assert_array_equal(np.asarray(lr.buffer.data["obs"][: int(lr.buffer.size)]), E.concat_transitions(eps)["obs"])
