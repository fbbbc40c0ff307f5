"""Policy server and client on 127.0.0.1: the openpi wire format, split calls equal to the in-process
policy, error replies that leave the connection serving, bounded per-client contexts, inference off
the event loop."""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import websockets.sync.client as ws_client

from arli.policies import rtc
from arli.policies import wire
from arli.policies.remote import PolicyClient, RemoteBackend, ServerError
from arli.policies.protocol import PolicyMetadata, SlowBackend
from arli.runtime.server import PolicyServer, ServerConfig
from conftest import tiny_backend

OBS, A, H = 5, 2, 8


@pytest.fixture(scope="module")
def backend():
    return tiny_backend(OBS, A, H)


@pytest.fixture
def server(backend):
    s = PolicyServer(backend, ServerConfig(port=0, max_message_bytes=4096, max_contexts_per_client=3))
    s.start()
    yield s
    s.stop()


def wait_until(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.01)


def openpi_array(a: np.ndarray) -> dict:
    """An array as openpi-client's msgpack_numpy packs it: {b'__ndarray__', data, dtype, shape}."""
    return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": a.shape}


def openpi_pack(obs: np.ndarray, **fields: np.ndarray) -> bytes:
    """A request as openpi-client builds it: the obs map (and any further arrays, e.g. the noise)."""
    return msgpack.packb({"obs": openpi_array(obs)} | {k: openpi_array(v) for k, v in fields.items()}, use_bin_type=True)


def openpi_unpack(data: bytes):
    def hook(d):
        if b"__ndarray__" in d:
            return np.ndarray(buffer=d[b"data"], dtype=np.dtype(d[b"dtype"]), shape=d[b"shape"])
        return d

    return msgpack.unpackb(data, object_hook=hook)


def test_openpi_style_client_gets_metadata_first_then_actions(server, backend):
    """An openpi-style client (plain msgpack, no arli code) gets the metadata, then for an `infer`
    the chunk the served policy computes: denoise(encode(obs), w), bit for bit, for the noise it
    sends and for the noise the server draws (N(0, I) from `ServerConfig.seed`) when it sends none."""
    obs = np.linspace(-1, 1, OBS).astype(np.float32)
    w = np.random.default_rng(1).standard_normal((H, A)).astype(np.float32)
    drawn = np.random.default_rng(server.config.seed).standard_normal((H, A)).astype(np.float32)  # a fresh server's first draw
    ctx = backend.encode(obs)
    want_w, want_drawn = backend.denoise(ctx, w), backend.denoise(ctx, drawn)
    assert not np.array_equal(want_w, want_drawn)  # the chunk depends on the noise
    assert not np.array_equal(want_w, backend.denoise(backend.encode(-obs), w))  # and on the observation
    with ws_client.connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        meta = openpi_unpack(ws.recv(timeout=5))
        assert meta["H"] == H and meta["action_dim"] == A and meta["obs_shape"] == [OBS]
        assert meta["time_convention"].startswith("tau=0 noise") and meta["obs_key"] == "obs"
        for request, want in [(openpi_pack(obs), want_drawn), (openpi_pack(obs, noise=w), want_w)]:
            ws.send(request)
            reply = ws.recv(timeout=10)
            assert isinstance(reply, bytes), reply
            out = openpi_unpack(reply)
            assert out["actions"].shape == (H, A) and out["actions"].dtype == np.float32
            np.testing.assert_array_equal(out["actions"], want)
            assert {"encode_ms", "denoise_ms", "total_ms", "queue_ms", "decode_ms"} <= set(out["server_timing"])


def test_split_calls_equal_the_in_process_policy(server, backend):
    obs = np.linspace(0, 1, OBS).astype(np.float32)
    w = np.random.default_rng(0).standard_normal((H, A)).astype(np.float32)
    g = rtc.Guidance(np.ones((H, A), np.float32), np.asarray(rtc.prefix_weights(H, 2, 4)), 5.0)
    local_plain = backend.denoise(backend.encode(obs), w)
    local_guided = backend.denoise(backend.encode(obs), w, g)
    assert not np.allclose(local_plain, local_guided)  # the guidance does something
    with PolicyClient(port=server.port) as c:
        assert c.metadata == backend.metadata
        ctx = c.encode(obs)
        np.testing.assert_array_equal(c.denoise(ctx, w, g, release=False), local_guided)
        np.testing.assert_array_equal(c.denoise(ctx, w), local_plain)
        np.testing.assert_array_equal(c.infer(obs, noise=w)["actions"], local_plain)
        assert set(c.last_timing) >= {"encode_ms", "denoise_ms"}
        remote = RemoteBackend(c)
        np.testing.assert_array_equal(remote.denoise(remote.encode(obs), w, g), local_guided)


def test_bad_requests_get_error_replies_and_the_connection_keeps_serving(server):
    obs = np.zeros(OBS, np.float32)
    with PolicyClient(port=server.port) as c:
        ws = c._ws
        cases = [
            (b"\xc1\x00garbage", "malformed"),
            (wire.pack([1, 2, 3]), "bad_request"),
            ("hello", "bad_request"),
            (wire.pack({"obs": np.zeros(2000, np.float32)}), "too_large"),
            (wire.pack({"obs": np.zeros(OBS + 1, np.float32)}), "bad_request"),
            (wire.pack({"obs": obs, "noise": np.zeros((H, A + 1), np.float32)}), "bad_request"),
            (wire.pack({"obs": obs, "rtc_target": np.zeros((H, A), np.float32)}), "bad_request"),
            (wire.pack({"method": "denoise", "context": 12345, "noise": np.zeros((H, A), np.float32)}), "unknown_context"),
            (wire.pack({"method": "teleport"}), "unknown_method"),
            (msgpack.packb({"obs": {b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f4", b"shape": [OBS]}}), "malformed"),
            (msgpack.packb({"obs": {b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}}), "malformed"),
        ]
        for message, kind in cases:
            ws.send(message)
            reply = ws.recv(timeout=5)
            assert isinstance(reply, str), f"{kind}: expected a text error reply"
            with pytest.raises(ServerError) as err:
                _raise_from_text(reply)
            assert err.value.kind == kind, (kind, err.value.message)
            assert c.infer(obs)["actions"].shape == (H, A)  # still serving
    wait_until(lambda: server.num_clients() == 0)


def _raise_from_text(reply: str):
    import json

    e = json.loads(reply)
    assert "server_timing" in e and e["message"]
    raise ServerError(e["error"], e["message"], e["server_timing"])


def test_contexts_are_bounded_per_client_and_freed_on_disconnect(server):
    obs = np.zeros(OBS, np.float32)
    w = np.zeros((H, A), np.float32)
    c1, c2 = PolicyClient(port=server.port), PolicyClient(port=server.port)
    handles = [c1.encode(obs) for _ in range(5)]  # the limit is 3: the first two are dropped
    other = c2.encode(obs)
    assert server.num_contexts() == 4
    for h in handles[:2]:
        with pytest.raises(ServerError, match="call encode again") as err:
            c1.denoise(h, w)
        assert err.value.kind == "unknown_context"
    with pytest.raises(ServerError):  # contexts are per client
        c1.denoise(other, w)
    assert c1.denoise(handles[2], w).shape == (H, A)  # released after use
    assert c1.free(handles[3]) and not c1.free(handles[3])
    assert server.num_contexts() == 2
    c1.close()
    wait_until(lambda: server.num_contexts() == 1)
    assert c2.denoise(other, w).shape == (H, A)
    c2.close()
    wait_until(lambda: server.num_clients() == 0 and server.num_contexts() == 0)


def test_inference_runs_off_the_event_loop(backend):
    """While one client's slow encode runs (0.5 s), another client connects and gets its metadata."""
    s = PolicyServer(SlowBackend(backend, encode_ms=500), ServerConfig(port=0))
    s.start()
    try:
        slow = PolicyClient(port=s.port)
        t = threading.Thread(target=lambda: slow.encode(np.zeros(OBS, np.float32)))
        t0 = time.perf_counter()
        t.start()
        time.sleep(0.05)
        fast = PolicyClient(port=s.port)
        connected = time.perf_counter() - t0
        t.join(5)
        elapsed = time.perf_counter() - t0
        assert elapsed >= 0.5 and connected < 0.4, (connected, elapsed)
        assert isinstance(fast.metadata, PolicyMetadata)
        slow.close(), fast.close()
    finally:
        s.stop()


def test_wire_round_trip_and_refusals():
    x = {"a": np.arange(6, dtype=np.int16).reshape(2, 3), "b": np.float32(1.5), "c": [1, "x", None], "d": b"raw"}
    y = wire.unpack(wire.pack(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["a"].dtype == np.int16 and y["b"] == np.float32(1.5) and y["c"] == [1, "x", None] and y["d"] == b"raw"
    with pytest.raises(TypeError):
        wire.pack({"o": np.array([object()])})
    with pytest.raises(wire.WireError):
        wire.unpack(b"\x92\x01")  # truncated array
