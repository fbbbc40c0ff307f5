"""A base policy behind a websocket server, in the protocol the openpi client expects, extended with
split calls (docs/design.md section 8).

Wire protocol (binary msgpack frames, numpy arrays as in `arli.policies.wire`):

- on connect the server sends the policy metadata (`PolicyMetadata.to_dict()` plus `"obs_key"`,
  `"methods"` and `"server"`) before anything else;
- a request is a map; without a `"method"` it is an openpi `infer` call: `{"obs": [O], "noise"?:
  [H, A], "rtc_target"?: [H, A], "rtc_weights"?: [H], "rtc_beta"?: float}` -> `{"actions": [H, A],
  "server_timing": {...}}` (noise is drawn N(0, I) by the server when not given);
- `{"method": "encode", "obs": ...}` -> `{"context": int, ...}`: the backbone's context stays on the
  server under a per-client handle; `{"method": "denoise", "context": int, "noise": [H, A], rtc...,
  "release"?: bool}` -> `{"actions": ...}`; `{"method": "free", "context": int}`;
- every reply carries `"server_timing"`: milliseconds spent decoding, waiting for the inference
  thread, and in `encode` / `denoise` / the whole call;
- an error (malformed msgpack, an oversized request, a wrong shape, an unknown context or method,
  an exception in the policy) is a text frame holding JSON `{"error": kind, "message": ...,
  "server_timing": ...}`; the openpi client raises on text frames, `arli.policies.remote` raises
  `ServerError`. The connection stays open and the server keeps serving.

Nothing non-finite crosses the server: a request whose observation, noise, RTC target, weights or
beta holds NaN or inf gets a `bad_request` error reply, and a chunk the policy returns with a
non-finite value is answered with a `non_finite` error reply instead of actions.

As openpi's server does, a plain HTTP `GET /healthz` answers 200 `OK` (for load balancers and
health checks, without a websocket), and with `api_key` set every connection must send the header
`Authorization: Api-Key <key>` (openpi-client's `api_key`); others get 401.

Inference runs on one worker thread, off the event loop, so connections are served while a call
computes. Each client's contexts are bounded (least recently used dropped first) and freed when
it disconnects.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import hmac
import http
import itertools
import json
import logging
import socket
import threading
import time
from typing import Any

import numpy as np
import websockets
import websockets.asyncio.server as ws_server

from arli.policies import wire
from arli.policies.protocol import BasePolicy, check_guidance, check_noise, check_obs

log = logging.getLogger(__name__)
METHODS = ("infer", "encode", "denoise", "free")
OBS_KEY = "obs"


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Where and how the policy server listens."""

    host: str = "127.0.0.1"
    """Interface to bind (0.0.0.0 for every interface)."""
    port: int = 8000
    """TCP port (0: any free port, see `PolicyServer.port`)."""
    max_message_bytes: int = 8 << 20
    """Requests larger than this get an error reply; above 4x this the connection is closed (1009)."""
    max_contexts_per_client: int = 32
    """Backbone contexts kept per client; the least recently used is dropped beyond it."""
    seed: int = 0
    """Seed of the noise drawn for `infer` calls that bring none."""
    api_key: str | None = None
    """If set, connections must send `Authorization: Api-Key <api_key>` (openpi-client's `api_key`)."""

    def __post_init__(self):
        if self.max_message_bytes < 1024 or self.max_contexts_per_client < 1:
            raise ValueError("ServerConfig needs max_message_bytes >= 1024 and max_contexts_per_client >= 1")


class RequestError(Exception):
    """A request the server answers with an error reply."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def finite_chunk(chunk: Any) -> np.ndarray:
    """The policy's chunk, or a `non_finite` RequestError if it holds NaN or inf (never sent as actions)."""
    a = np.asarray(chunk)
    if not np.isfinite(a).all():
        raise RequestError("non_finite", f"the policy returned {int(a.size - np.isfinite(a).sum())} non-finite action "
                                         "values for this request; nothing was sent")
    return a


def check_port_free(host: str, port: int) -> None:
    """A clear OSError before any warm-up when `host:port` cannot be bound (in use, or not an address here)."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as err:
            raise OSError(f"cannot serve on {host}:{port}: {err.strerror or err}; choose another --port or stop what "
                          "holds it") from None


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


class PolicyServer:
    """Serves one `BasePolicy` to any number of clients (module docstring)."""

    def __init__(self, policy: BasePolicy, config: ServerConfig = ServerConfig()):
        self.policy, self.config = policy, config
        self.meta = policy.metadata
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="arli-infer")
        self._clients: dict[int, collections.OrderedDict] = {}
        self._ids = itertools.count()
        self.connections = 0
        """Connections accepted so far."""
        self._handles = itertools.count()
        self._rng = np.random.default_rng(config.seed)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self.port: int | None = None

    # ---- bookkeeping visible to tests and logs --------------------------------------------------
    def num_clients(self) -> int:
        """Connected clients."""
        return len(self._clients)

    def num_contexts(self) -> int:
        """Backbone contexts held for all clients."""
        return sum(len(c) for c in list(self._clients.values()))

    def metadata_message(self) -> dict[str, Any]:
        """What a client receives first."""
        return self.meta.to_dict() | {"obs_key": OBS_KEY, "methods": list(METHODS), "server": "arli"}

    # ---- requests ------------------------------------------------------------------------------
    def _guidance(self, req: dict):
        keys = ("rtc_target", "rtc_weights", "rtc_beta")
        given = [k in req for k in keys]
        if not any(given):
            return None
        if not all(given):
            raise RequestError("bad_request", f"RTC guidance needs all of {keys}; got {[k for k in keys if k in req]}")
        return check_guidance(self.meta, req["rtc_target"], req["rtc_weights"], req["rtc_beta"])

    def _noise(self, req: dict, required: bool) -> np.ndarray:
        if "noise" not in req:
            if required:
                raise RequestError("bad_request", f"denoise needs 'noise' of shape {self.meta.noise_shape}")
            return self._rng.standard_normal(self.meta.noise_shape).astype(np.float32)
        return check_noise(self.meta, req["noise"])

    def _obs(self, req: dict) -> np.ndarray:
        if OBS_KEY not in req:
            raise RequestError("bad_request", f"request needs {OBS_KEY!r} of shape {self.meta.obs_shape}; keys: {sorted(map(str, req))}")
        return check_obs(self.meta, req[OBS_KEY])

    def _context(self, contexts: collections.OrderedDict, req: dict):
        h = req.get("context")
        if isinstance(h, bool) or not isinstance(h, int):
            raise RequestError("bad_request", f"'context' must be the int handle encode returned, got {type(h).__name__}")
        if h not in contexts:
            raise RequestError(
                "unknown_context",
                f"context {h!r} is not held for this client (freed, or dropped: at most "
                f"{self.config.max_contexts_per_client} are kept per client); call encode again",
            )
        contexts.move_to_end(h)
        return h, contexts[h]

    async def _timed(self, timing: dict, stage: str, fn, *args):
        """Run `fn(*args)` on the inference thread; add the wait to `queue_ms`, the call to `<stage>_ms`."""
        t_submit = time.perf_counter()

        def call():
            t0 = time.perf_counter()
            return fn(*args), (t0 - t_submit) * 1000.0, _ms(t0)

        out, queue_ms, call_ms = await asyncio.get_running_loop().run_in_executor(self._executor, call)
        timing["queue_ms"] = timing.get("queue_ms", 0.0) + queue_ms
        timing[f"{stage}_ms"] = call_ms
        return out

    async def _dispatch(self, req: dict, contexts: collections.OrderedDict, timing: dict) -> dict:
        method = req.get("method", "infer")
        if method == "infer":
            obs, noise, guidance = self._obs(req), self._noise(req, False), self._guidance(req)
            ctx = await self._timed(timing, "encode", self.policy.encode, obs)
            chunk = await self._timed(timing, "denoise", self.policy.denoise, ctx, noise, guidance)
            return {"actions": finite_chunk(chunk)}
        if method == "encode":
            obs = self._obs(req)
            ctx = await self._timed(timing, "encode", self.policy.encode, obs)
            h = next(self._handles)
            contexts[h] = ctx
            while len(contexts) > self.config.max_contexts_per_client:
                contexts.popitem(last=False)
            return {"context": h}
        if method == "denoise":
            h, ctx = self._context(contexts, req)
            noise, guidance = self._noise(req, True), self._guidance(req)
            chunk = await self._timed(timing, "denoise", self.policy.denoise, ctx, noise, guidance)
            if req.get("release", False):
                contexts.pop(h, None)
            return {"actions": finite_chunk(chunk), "context": h}
        if method == "free":
            h = req.get("context")
            return {"freed": isinstance(h, int) and contexts.pop(h, None) is not None}
        raise RequestError("unknown_method", f"method {method!r} is not one of {list(METHODS)}")

    async def _reply(self, message: Any, contexts: collections.OrderedDict) -> bytes | str:
        t0 = time.perf_counter()
        timing: dict[str, float] = {}
        try:
            if isinstance(message, str):
                raise RequestError("bad_request", "text frames are not requests; send msgpack bytes")
            if len(message) > self.config.max_message_bytes:
                raise RequestError("too_large", f"request of {len(message)} bytes exceeds max_message_bytes="
                                                f"{self.config.max_message_bytes}")
            try:
                req = wire.unpack(message)
            except wire.WireError as err:
                raise RequestError("malformed", str(err)) from err
            timing["decode_ms"] = _ms(t0)
            if not isinstance(req, dict):
                raise RequestError("bad_request", f"a request is a map, got {type(req).__name__}")
            out = await self._dispatch(req, contexts, timing)
            timing["total_ms"] = _ms(t0)
            return wire.pack(out | {"server_timing": timing})
        except Exception as err:  # every failure is a reply; the connection and the server go on
            kind = err.kind if isinstance(err, RequestError) else ("bad_request" if isinstance(err, ValueError) else "internal")
            if kind == "internal":
                log.exception("policy call failed")
            timing["total_ms"] = _ms(t0)
            return json.dumps({"error": kind, "message": f"{err}" if kind != "internal" else f"{type(err).__name__}: {err}",
                               "server_timing": timing})

    async def _handler(self, ws: ws_server.ServerConnection) -> None:
        cid = next(self._ids)
        self.connections += 1
        contexts: collections.OrderedDict = collections.OrderedDict()
        self._clients[cid] = contexts
        try:
            await ws.send(wire.pack(self.metadata_message()))
            async for message in ws:
                await ws.send(await self._reply(message, contexts))
        except websockets.ConnectionClosed:
            pass
        finally:
            self._clients.pop(cid, None)  # a disconnect frees the client's contexts

    def _process_request(self, connection: ws_server.ServerConnection, request):
        """HTTP before the websocket: `GET /healthz`, and the API key when one is set."""
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        key = self.config.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong 'Authorization: Api-Key ...'\n")
        return None

    # ---- running -------------------------------------------------------------------------------
    async def serve(self) -> None:
        """Serve until `stop()`."""
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        c = self.config
        async with ws_server.serve(self._handler, c.host, c.port, compression=None, process_request=self._process_request,
                                   max_size=4 * c.max_message_bytes) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def serve_forever(self) -> None:
        """Serve in this thread until interrupted."""
        asyncio.run(self.serve())

    def start(self, timeout_s: float = 10.0) -> int:
        """Serve from a background thread; returns the port once it listens."""
        self._thread = threading.Thread(target=lambda: asyncio.run(self.serve()), name="arli-policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"policy server did not start listening on {self.config.host}:{self.config.port} "
                               f"within {timeout_s} s")
        return self.port

    def wait(self) -> None:
        """Block until the server started by `start()` stops."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=0.5)  # a timed join lets Ctrl-C through

    def stop(self) -> None:
        """Stop serving (closes every connection) and wait for the server thread."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self._executor.shutdown(wait=False)


def spawn(args: list[str], cpu: int | None = None, timeout_s: float = 180.0, env: dict | None = None):
    """`arli serve ARGS` in a process of its own (pinned to core `cpu` if given), returned once it
    serves; its later output is drained in the background (the last lines kept in `.lines`). A
    RuntimeError with its output if it stops first or takes longer than `timeout_s` to start."""
    import collections
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "arli.cli", "serve", *args]
    proc = subprocess.Popen(["taskset", "-c", str(cpu), *cmd] if cpu is not None else cmd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=(env or os.environ) | {"PYTHONUNBUFFERED": "1"})
    lines: collections.deque[str] = collections.deque(maxlen=200)
    ready = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("serving"):
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not ready.wait(0.2):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"`arli serve {' '.join(args)}` did not start serving:\n" + "".join(lines))
    proc.lines = lines
    return proc
