"""The LeRobot backend on a tiny SmolVLA built offline (local SmolVLM config and byte-level tokenizer,
random weights, real normalisation stats): the split path equals LeRobot's own `sample_actions`,
the noise is the chunk's, one context serves many noises, RTC pulls the committed prefix (and
equals LeRobot's RTC where their conventions meet), the processors are applied, and the policy
server serves it in openpi-client's wire format from its own process."""

from __future__ import annotations

import socket

import msgpack
import numpy as np
import pytest
import torch

from arli.policies import smolvlm_local
from arli.policies.lerobot import LeRobotBackend
from arli.policies.rtc import Guidance
from arli.runtime import server

S, A, TASK = 6, 5, "transfer the cube"
STATS = {"observation.state": {"mean": np.linspace(-1, 1, S), "std": np.full(S, 2.0)},
         "action": {"mean": np.linspace(0.5, -0.5, A), "std": np.linspace(0.5, 1.5, A)}}


def make(path, **overrides):
    return smolvlm_local.new_smolvla(path, S, A, stats=STATS, **overrides)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return make(tmp_path_factory.mktemp("smolvla") / "ckpt", num_steps=4)


@pytest.fixture(scope="module")
def backend(ckpt):
    return LeRobotBackend(ckpt, device="cpu", task=TASK)


def obs(seed=0):
    rng = np.random.default_rng(seed)
    side = smolvlm_local.SIZES["tiny"].image_size
    return {"observation.state": rng.normal(size=S).astype(np.float32),
            "observation.images.top": rng.integers(0, 256, (side, side, 3), dtype=np.uint8), "task": TASK}


def noise(backend, seed):
    return np.random.default_rng(seed).standard_normal(backend.metadata.noise_shape).astype(np.float32)


def test_metadata_is_the_policy_noise_space_and_its_features(backend):
    m = backend.metadata
    assert (m.H, m.action_dim, m.noise_shape, m.num_steps) == (50, A, (50, 32), 4)
    assert m.obs_features["observation.images.top"] == {"shape": [32, 32, 3], "dtype": "uint8"}
    assert m.obs_features["observation.state"] == {"shape": [S], "dtype": "float32"}


def test_split_path_equals_lerobots_sample_actions_with_the_same_noise(backend):
    o, w = obs(1), noise(backend, 1)
    chunk = backend.denoise(backend.encode(o), w)
    batch = backend._batch(o)
    with torch.no_grad():
        ref = backend.policy.predict_action_chunk(batch, noise=torch.from_numpy(w)[None])
    ref = backend.unnormalize_actions(ref)
    assert chunk.shape == (50, A) and chunk.dtype == np.float32
    np.testing.assert_allclose(chunk, ref, atol=1e-5)


def test_the_noise_decides_the_chunk_and_one_context_serves_many(backend):
    ctx = backend.encode(obs(2))
    kv = {k: {n: t.clone() for n, t in v.items()} for k, v in ctx.past_key_values.items()}
    a, b = backend.denoise(ctx, noise(backend, 3)), backend.denoise(ctx, noise(backend, 4))
    assert np.abs(a - b).max() > 1e-3
    np.testing.assert_array_equal(backend.denoise(ctx, noise(backend, 3)), a)
    for k, v in ctx.past_key_values.items():  # the cache is read, never written
        for n, t in v.items():
            torch.testing.assert_close(t, kv[k][n], rtol=0, atol=0)
    np.testing.assert_array_equal(backend.denoise(backend.encode(obs(2)), noise(backend, 3)), a)


def test_repeated_and_full_latents_expand_to_the_policy_noise(backend):
    import jax.numpy as jnp

    from arli.agents import dsrl

    H, N = backend.metadata.noise_shape
    for kind, dim in (("repeated", 32), ("full", 50 * 32)):
        cfg = dsrl.NoiseConfig(kind=kind)
        assert dsrl.w_dim(cfg, H, N) == dim
        w = dsrl.to_chunk_noise(jnp.arange(dim, dtype=jnp.float32) / dim, cfg, H, N)
        assert w.shape == backend.metadata.noise_shape
        backend.denoise(backend.encode(obs(0)), np.asarray(w))  # the backend takes it as is


def test_rtc_pulls_the_committed_prefix_and_weight_zero_is_unguided(backend):
    ctx, w = backend.encode(obs(5)), noise(backend, 5)
    free = backend.denoise(ctx, w)
    target = np.tile(np.linspace(-2.0, 2.0, A, dtype=np.float32), (50, 1))
    d = 6
    weights = np.zeros(50, np.float32)
    weights[:d] = 1.0
    guided = backend.denoise(ctx, w, Guidance(target, weights, 10.0))
    err_free, err_guided = np.abs(free[:d] - target[:d]).mean(), np.abs(guided[:d] - target[:d]).mean()
    assert err_guided < 0.5 * err_free, (err_guided, err_free)
    zero = backend.denoise(ctx, w, Guidance(target, np.zeros(50, np.float32), 10.0))
    np.testing.assert_allclose(zero, free, atol=1e-5)


def test_rtc_equals_lerobots_rtc_processor_where_the_conventions_meet(tmp_path):
    """With every noise dimension an action dimension (LeRobot guides all 32, arli the action's
    only), LeRobot's `zeros` schedule (arli's `hard`) and LeRobot's identity Jacobian
    (`rtc_vjp=False`), the two guided chunks are one: time, sign, weights and guidance weight map.
    arli's default vector-Jacobian product through the expert gives another chunk."""
    from lerobot.configs.types import RTCAttentionSchedule
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    ckpt = make(tmp_path / "square", max_action_dim=A, num_steps=4)
    be = LeRobotBackend(ckpt, device="cpu", task=TASK, rtc_vjp=False)
    o, w, d, beta = obs(6), noise(be, 6), 7, 5.0
    target = np.random.default_rng(7).normal(size=(50, A)).astype(np.float32)
    weights = (np.arange(50) < d).astype(np.float32)
    ours = be.denoise(be.encode(o), w, Guidance(target, weights, beta))
    vjp = LeRobotBackend(ckpt, device="cpu", task=TASK)
    assert np.abs(vjp.denoise(vjp.encode(o), w, Guidance(target, weights, beta)) - ours).max() > 1e-3
    be.policy.config.rtc_config = RTCConfig(enabled=True, prefix_attention_schedule=RTCAttentionSchedule.ZEROS,
                                            max_guidance_weight=beta, execution_horizon=50)
    be.policy.init_rtc_processor()
    with torch.no_grad():
        ref = be.policy.predict_action_chunk(be._batch(o), noise=torch.from_numpy(w)[None], inference_delay=d,
                                             prev_chunk_left_over=be.normalize_actions(target)[None], execution_horizon=50)
    np.testing.assert_allclose(ours, be.unnormalize_actions(ref), atol=1e-4)


def test_the_policy_processors_are_applied(backend):
    a = np.random.default_rng(8).normal(size=(50, A)).astype(np.float32)
    n = backend.normalize_actions(a)
    np.testing.assert_allclose(n.numpy(), (a - STATS["action"]["mean"]) / STATS["action"]["std"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(backend.unnormalize_actions(n[None]), a, atol=1e-5)
    toks = backend._batch(obs(0))["observation.language.tokens"]
    other = backend._batch(obs(0) | {"task": "something else entirely"})["observation.language.tokens"]
    assert toks.shape[0] == 1 and not torch.equal(toks, other[:, : toks.shape[1]])  # the task is tokenised


def test_bad_observations_get_clear_errors(backend):
    with pytest.raises(ValueError, match="observation.images.top"):
        backend.encode({k: v for k, v in obs(0).items() if k != "observation.images.top"})
    with pytest.raises(ValueError, match="shape"):
        backend.encode(obs(0) | {"observation.state": np.zeros(S + 1, np.float32)})
    with pytest.raises(ValueError, match="noise"):
        backend.denoise(backend.encode(obs(0)), np.zeros((50, A), np.float32))


def test_non_smolvla_checkpoints_are_refused(tmp_path):
    from arli.config import ConfigError

    with pytest.raises(ConfigError, match="config.json"):
        LeRobotBackend(tmp_path, device="cpu")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_arli_serve_lerobot_in_its_own_process_speaks_the_openpi_wire_format(ckpt):
    """`arli serve --backend lerobot` in a subprocess: a plain websocket client packing as
    openpi-client does gets the metadata first, `infer` chunks for the LeRobot observation; arli's
    client makes split calls with noise (equal to `infer`) and gets an error reply for a bad request."""
    import websockets.sync.client as ws_client

    from arli.policies.remote import PolicyClient, ServerError
    from test_runtime_server import openpi_array, openpi_unpack

    port = _free_port()
    proc = server.spawn(["--backend", "lerobot", "--policy-path", str(ckpt), "--task", TASK, "--port", str(port)])
    try:
        o, w = obs(9), np.zeros((50, 32), np.float32)
        with ws_client.connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
            meta = openpi_unpack(ws.recv(timeout=30))
            assert meta["H"] == 50 and meta["noise_shape"] == [50, 32] and "observation.images.top" in meta["obs_features"]
            request = {"obs": {k: (v if isinstance(v, str) else openpi_array(v)) for k, v in o.items()},
                       "noise": openpi_array(w)}
            ws.send(msgpack.packb(request, use_bin_type=True))
            out = openpi_unpack(ws.recv(timeout=60))
        assert out["actions"].shape == (50, A) and np.isfinite(out["actions"]).all()
        with PolicyClient("127.0.0.1", port, timeout_s=60) as client:
            ctx = client.encode(o)
            chunk = client.denoise(ctx, w, release=False)
            np.testing.assert_allclose(chunk, out["actions"], atol=1e-5)  # split == infer, same noise
            with pytest.raises(ServerError, match="observation.state"):
                client.encode({k: v for k, v in o.items() if k != "observation.state"})
            assert client.denoise(ctx, np.ones((50, 32), np.float32)).shape == (50, A)  # still serving
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_host_engine_draws_pi_rls_noise_in_the_vla_noise_space(backend):
    """The engine's latent is the policy's padded noise (32 per step, not the action's 5): warm-up
    and base noise of pi_rl's size, expanded to `[50, 32]` for the expert, chunks of `[50, A]`."""
    import jax

    from arli import mdp
    from arli.agents import dsrl
    from arli.config import Timing
    from arli.drivers.host import Engine

    for kind, dim in (("repeated", 32), ("full", 1600)):
        spec = mdp.RolloutSpec(timing=Timing(H=50, e=10, d=10, d_rl=2), noise=dsrl.NoiseConfig(kind=kind))
        eng = Engine(spec, backend, act_mode="warmup")
        assert (eng.A, eng.N, eng.w_dim) == (A, 32, dim)
        w = eng.choose_w(np.zeros(spec.rl_state_dim(S, A), np.float32), jax.random.PRNGKey(0))
        assert w.shape == (dim,)
        chunk = eng.denoise(eng.encode(obs(0)), w, None)
        assert chunk.shape == (50, A) and np.isfinite(chunk).all()
