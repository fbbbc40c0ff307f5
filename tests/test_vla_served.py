"""A LeRobot SmolVLA behind `arli serve --backend lerobot` as the base policy of arli's own loops: the
view adapter (an image env's flat view vector -> the VLA's feature map), and `arli train` through
the host engine's step clock with `base_server` on AlohaTransferCube (pi_rl's latent in the VLA's
padded noise space)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from arli.config import ConfigError
from arli.policies import smolvlm_local
from arli.policies.lerobot import LeRobotBackend
from arli.policies.protocol import ViewBackend
from arli.runtime import server

S = A = 14
SIDE = 64  # AlohaTransferCube's view: a 64x64 top camera, then the 14 joint positions
STATS = {"observation.state": {"mean": np.zeros(S), "std": np.ones(S)},
         "action": {"mean": np.linspace(-0.5, 0.5, A), "std": np.full(A, 0.5)}}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return smolvlm_local.new_smolvla(tmp_path_factory.mktemp("vla") / "ckpt", S, A, stats=STATS, chunk_size=8,
                                     camera_side=SIDE, num_steps=2)


def view(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.integers(0, 256, SIDE * SIDE * 3) / 255.0, rng.normal(size=S)]).astype(np.float32)


def test_a_view_vector_reaches_the_vla_as_its_feature_map(ckpt):
    inner = LeRobotBackend(ckpt, device="cpu", task="transfer the cube")
    vb = ViewBackend(inner, (SIDE, SIDE, 3))
    assert vb.metadata.obs_shape == (SIDE * SIDE * 3 + S,) and vb.metadata.obs_features == {}
    assert vb.metadata.noise_shape == (8, 32) and vb.metadata.action_dim == A
    v = view(0)
    f = vb.features(v)
    assert f["observation.images.top"].dtype == np.uint8 and f["observation.images.top"].shape == (SIDE, SIDE, 3)
    np.testing.assert_array_equal(f["observation.images.top"].reshape(-1), np.rint(v[:-S] * 255).astype(np.uint8))
    np.testing.assert_array_equal(f["observation.state"], v[-S:])
    w = np.random.default_rng(1).standard_normal((8, 32)).astype(np.float32)
    np.testing.assert_allclose(vb.denoise(vb.encode(v), w), inner.denoise(inner.encode(f), w), atol=1e-6)
    with pytest.raises(ValueError, match="obs has shape"):
        vb.encode(v[:-1])
    with pytest.raises(ConfigError, match="gives no image"):
        ViewBackend(inner, None)
    with pytest.raises(ConfigError, match=r"\(32, 32, 3\) camera frame"):
        ViewBackend(inner, (32, 32, 3))


def test_a_served_base_needs_a_host_env():
    from arli import presets, train
    from arli.envs import registry

    cfg = dataclasses.replace(presets.get_preset("cpu_toy"), base_server="127.0.0.1:1")
    with pytest.raises(ConfigError, match="host engine's step clock"):
        train.load_base_policy(cfg, registry.make_env("toy"))


@pytest.mark.slow
def test_arli_trains_on_aloha_against_a_served_vla(ckpt, tmp_path, monkeypatch):
    """`train.finetune` with `base_server`: the step clock calls the VLA behind the server with the
    env's views, pi_rl's latent is the VLA's repeated noise (32 per step, not the 14 joints), the
    run records what the server serves and resumes against it, and `arli analyze` replays its kept
    checkpoints on held-out episodes played against the same server."""
    import jax

    from arli import loop, presets, train
    from arli.agents.sac import SACConfig
    from arli.config import Timing
    from arli.envs import aloha
    from test_vla import _free_port

    short = aloha.make_aloha
    monkeypatch.setattr(aloha, "make_aloha", lambda cfg: short(dataclasses.replace(cfg, max_steps=48)))  # short episodes
    port = _free_port()
    proc = server.spawn(["--backend", "lerobot", "--policy-path", str(ckpt), "--task", "transfer the cube", "--port",
                         str(port)])
    try:
        run = presets.FinetuneConfig(
            env="aloha/transfer_cube", method="arli", base_server=f"127.0.0.1:{port}", timing=Timing(8, 4, 2, 1),
            sac=SACConfig(hidden=16, depth=1, num_critics=2, batch_size=8, utd=1, encoder_filters=4, encoder_layers=2,
                          encoder_features=8),
            num_envs=1, env_steps=40, warmup_transitions=4, eval_every=20, eval_episodes=1, buffer_capacity=64,
            seeds=(0,), keep_checkpoints=True)
        summary = train.finetune(run, tmp_path / "run", progress=False)
        assert summary["env_steps"] >= 40 and len(summary["curve"]) >= 2
        env, spec, policy = train.setup(run)
        assert spec.noise_dim == 32 and spec.w_dim(env.action_dim) == 32
        start = jax.tree_util.tree_map(lambda x: x[None], loop.init_state(run, env, spec, np.int32(0)))
        ts, meta = train.load_run_state(tmp_path / "run", run, start)
        n = int(ts.buffer.size[0])
        assert n >= 10 and ts.buffer.data["actions"].shape[-1] == 32
        assert np.isfinite(np.asarray(ts.buffer.data["actions"][0, :n])).all()
        assert meta["base_policy_sha256"] == train.base_policy_digest(run, policy)
        config = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
        assert config["base_server"] == run.base_server
        more = train.finetune(dataclasses.replace(run, env_steps=60), tmp_path / "run", resume=True, progress=False)
        assert more["env_steps"] >= 60
        from arli import analysis

        r = analysis.analyze(tmp_path / "run", per_kind=1, max_episodes=1)
        assert r["latent_dimensions"] == 32 and len(r["checkpoint_iterations"]) >= 3
        (e,) = r["episodes"]
        assert len(e["kl_per_dimension"]) == 32 and np.asarray(e["mean_heatmap"]).shape == (len(r["checkpoint_iterations"]), e["steps"])
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.slow
def test_lerobot_train_makes_a_checkpoint_arli_serves(tmp_path):
    """`benchmarks/vla_train.py`: LeRobot's own `lerobot-train` on arli's LeRobotDataset folder (a
    SmolVLA on the offline backbone), a resumable run, and an exported checkpoint that carries its
    backbone and loads in arli's backend with the dataset's shapes and normalisation."""
    import importlib.util
    from pathlib import Path

    from arli.pretrain import aloha_dataset as D

    rng = np.random.default_rng(0)
    D.write_dataset(tmp_path / "demos", [D.EpisodeRecord(
        images=rng.integers(0, 256, (n, SIDE, SIDE, 3), dtype=np.uint8), state=rng.normal(size=(n, S)).astype(np.float32),
        env_state=rng.normal(size=(n, 7)).astype(np.float32), action=rng.normal(1.0, 2.0, size=(n, A)).astype(np.float32),
        reward=np.zeros(n, np.float32), success=True, seed=i) for i, n in enumerate((30, 40))])
    spec = importlib.util.spec_from_file_location("vla_train", Path(__file__).parents[1] / "benchmarks" / "vla_train.py")
    vla_train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(vla_train)
    args = ["--demos", str(tmp_path / "demos"), "--size", "tiny", "--batch-size", "4", "--save-every", "2", "--log-every", "1",
            "--num-workers", "0", "--out", str(tmp_path / "out"), "--record", str(tmp_path / "rec" / "train.json")]
    vla_train.main([*args, "--steps", "2"])
    vla_train.main([*args, "--steps", "4"])  # resumes from step 2
    record = json.loads((tmp_path / "rec" / "train.json").read_text())
    assert [r["step"] for r in record["loss"]] == [1, 2, 3, 4] and len(record["commands"]) == 2 and record["steps"] == 4
    assert record["dataset"]["episodes"] == 2 and record["parameters"] > 0
    policy = tmp_path / "out" / "policy"
    assert json.loads((policy / "config.json").read_text())["vlm_model_name"] == "vlm" and (policy / "vlm").is_dir()
    backend = LeRobotBackend(policy, device="cpu")
    m = backend.metadata
    assert (m.H, m.action_dim, m.noise_shape) == (50, A, (50, 32))
    assert m.obs_features["observation.images.top"]["shape"] == [SIDE, SIDE, 3]
    # the dataset's action statistics are the policy's normalisation
    frames = D.load_dataset(tmp_path / "demos", decode_images=False)
    a = frames["action"][:3]
    np.testing.assert_allclose(backend.normalize_actions(a).numpy(), (a - frames["action"].mean(0)) / frames["action"].std(0),
                               rtol=1e-3, atol=1e-3)
