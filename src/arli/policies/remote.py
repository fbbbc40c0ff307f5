"""A base policy behind a policy server: the client of `arli.runtime.server` (and of any
openpi-style policy server for plain `infer`), in the policies layer so that every driver (the
step clock of `arli train` as well as the wall clock) can run a served base.

`PolicyClient` is a synchronous websocket connection: the metadata message is read on connect,
then `infer(obs)` / `encode(obs)` / `denoise(context, w, guidance)` each send one msgpack request
and wait for its reply (an error reply raises `ServerError`). A connection that drops, or a reply
that takes longer than `timeout_s`, raises `ConnectionLost`; `reconnect()` opens a new connection
(the server's contexts of the old one are gone) and checks the server still serves the same
policy. `RemoteBackend` puts it behind the runtime's base-policy protocol, so the engine runs the
same against a policy in this process or in another one.
"""

from __future__ import annotations

import contextlib
import json
import time
from typing import Any

import numpy as np
import websockets
import websockets.sync.client as ws_client

from arli.config import ConfigError
from arli.policies import rtc
from arli.policies import wire
from arli.policies.protocol import BackendError, PolicyMetadata, as_wire_obs, example_obs


class ServerError(BackendError):
    """The server answered a request with an error reply."""

    def __init__(self, kind: str, message: str, server_timing: dict | None = None):
        super().__init__(f"policy server error ({kind}): {message}")
        self.kind, self.message, self.server_timing = kind, message, server_timing or {}


class ConnectionLost(ConnectionError):
    """The connection to the policy server dropped, or a reply did not come within the timeout."""


class PolicyClient:
    """One connection to a policy server (module docstring)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, timeout_s: float = 30.0, connect_timeout_s: float = 10.0,
                 api_key: str | None = None):
        self.uri = host if host.startswith("ws") else f"ws://{host}:{port}"
        self.timeout_s, self.connect_timeout_s, self.api_key = timeout_s, connect_timeout_s, api_key
        self._stack = contextlib.ExitStack()
        self.last_timing: dict = {}
        self._connect(connect_timeout_s)
        self.metadata = PolicyMetadata.from_dict(self.server_metadata)

    def _connect(self, timeout_s: float) -> None:
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                conn = ws_client.connect(self.uri, compression=None, max_size=None, open_timeout=timeout_s,
                                         additional_headers=headers)
                self._ws = self._stack.enter_context(conn)
                break
            except websockets.InvalidStatus as err:  # the server answered, but refused the websocket
                raise ConnectionError(f"{self.uri} refused the connection: HTTP {err.response.status_code} "
                                      f"{err.response.body.decode(errors='replace').strip()}") from None
            except (ConnectionRefusedError, OSError, websockets.InvalidHandshake) as err:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no policy server at {self.uri} after {timeout_s:g} s ({err}); "
                                          "start one with `arli serve`") from err
                time.sleep(0.2)
        first = self._ws.recv(timeout=self.timeout_s)
        if isinstance(first, str):
            raise ConnectionError(f"{self.uri} sent text before its metadata: {first[:200]}")
        self.server_metadata: dict = wire.unpack(first)

    def reconnect(self, timeout_s: float | None = None) -> None:
        """A new connection (ConnectionError if none within `timeout_s`, default `connect_timeout_s`);
        a ConnectionError too if the server now serves a policy of other shapes."""
        self.close()
        self._stack = contextlib.ExitStack()
        self._connect(self.connect_timeout_s if timeout_s is None else timeout_s)
        now = PolicyMetadata.from_dict(self.server_metadata)
        if (now.H, now.action_dim, now.obs_shape, now.noise_shape) != (
                self.metadata.H, self.metadata.action_dim, self.metadata.obs_shape, self.metadata.noise_shape):
            raise ConnectionError(f"{self.uri} now serves another policy ({now}); it served {self.metadata}")

    def call(self, request: dict) -> dict:
        """Send one request, return its reply (ServerError on an error reply, ConnectionLost when the
        connection drops or the reply takes longer than `timeout_s`)."""
        try:
            self._ws.send(wire.pack(request))
            reply = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            self.close()  # a late reply would answer the next request: this connection is done
            raise ConnectionLost(f"no reply from {self.uri} within {self.timeout_s:g} s") from None
        except (websockets.ConnectionClosed, OSError) as err:
            raise ConnectionLost(f"lost the connection to {self.uri} ({type(err).__name__}: {err})") from None
        if isinstance(reply, str):
            try:
                err = json.loads(reply)
            except json.JSONDecodeError:
                raise ServerError("text", reply) from None
            raise ServerError(err.get("error", "unknown"), err.get("message", reply), err.get("server_timing"))
        out = wire.unpack(reply)
        self.last_timing = out.get("server_timing", {})
        return out

    @staticmethod
    def _rtc_fields(guidance: rtc.Guidance | None) -> dict:
        if guidance is None:
            return {}
        return {"rtc_target": np.asarray(guidance.target, np.float32), "rtc_weights": np.asarray(guidance.weights, np.float32),
                "rtc_beta": float(guidance.beta)}

    def infer(self, obs: Any, noise: np.ndarray | None = None, guidance: rtc.Guidance | None = None) -> dict:
        """openpi's `infer`: `{"actions": [H, A], "server_timing": ...}` (noise drawn by the server if None)."""
        req = {"obs": as_wire_obs(obs)} | self._rtc_fields(guidance)
        if noise is not None:
            req["noise"] = np.asarray(noise, np.float32)
        return self.call(req)

    def encode(self, obs: Any) -> int:
        """Run the backbone on the server; returns the context's handle."""
        return int(self.call({"method": "encode", "obs": as_wire_obs(obs)})["context"])

    def denoise(self, context: int, noise: np.ndarray, guidance: rtc.Guidance | None = None, release: bool = True) -> np.ndarray:
        """The chunk `[H, A]` from a held context (dropped after use unless `release=False`)."""
        req = {"method": "denoise", "context": int(context), "noise": np.asarray(noise, np.float32), "release": release}
        return np.asarray(self.call(req | self._rtc_fields(guidance))["actions"], np.float32)

    def free(self, context: int) -> bool:
        """Drop a held context; False if it was not held."""
        return bool(self.call({"method": "free", "context": int(context)})["freed"])

    def close(self) -> None:
        """Close the connection (the server frees this client's contexts)."""
        try:
            self._stack.close()
        except websockets.WebSocketException:
            pass

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteBackend:
    """The base-policy protocol over a `PolicyClient`: contexts stay on the server."""

    def __init__(self, client: PolicyClient):
        self.client, self.metadata = client, client.metadata

    def encode(self, obs: np.ndarray | dict[str, Any]) -> int:
        """Backbone on the server -> context handle."""
        return self.client.encode(obs)

    def denoise(self, context: int, w: np.ndarray, guidance: rtc.Guidance | None = None) -> np.ndarray:
        """Action expert on the server -> chunk `[H, A]`."""
        return self.client.denoise(context, w, guidance)

    def reconnect(self, timeout_s: float | None = None) -> None:
        """Connect again after a `ConnectionLost` (the server's contexts are gone; encode again)."""
        self.client.reconnect(timeout_s)

    def close(self) -> None:
        """Close the connection (the server frees this client's contexts)."""
        self.client.close()

    def warmup(self, beta: float | None = None) -> None:
        """One round trip of every call (the server compiles on its first ones)."""
        m = self.metadata
        ctx = self.encode(example_obs(m))
        g = None if beta is None else rtc.Guidance(np.zeros(m.chunk_shape, np.float32), np.zeros(m.H, np.float32), beta)
        self.client.denoise(ctx, np.zeros(m.noise_shape, np.float32), g, release=False)
        self.denoise(ctx, np.zeros(m.noise_shape, np.float32))


def parse_address(address: str) -> tuple[str, int]:
    """`host:port` -> (host, port), or a ConfigError saying what to pass."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"a server address must be host:port, got {address!r}")
    return host, int(port)


def connect(address: str, timeout_s: float = 30.0, api_key: str | None = None,
            connect_timeout_s: float = 10.0) -> RemoteBackend:
    """The policy served at `host:port` as a base policy (ConnectionError if no server answers
    within `connect_timeout_s`; a reply may take `timeout_s`)."""
    host, port = parse_address(address)
    return RemoteBackend(PolicyClient(host, port, timeout_s=timeout_s, api_key=api_key,
                                      connect_timeout_s=connect_timeout_s))
