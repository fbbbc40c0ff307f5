"""Hostile messages against the policy server on the loopback -> results/runtime/fuzz.json.

    python benchmarks/runtime_fuzz.py [--rounds 60] [--seed 0] [--env toy] [--out results/runtime/fuzz.json]

Starts `arli serve`'s server in this process on 127.0.0.1 (a free port) with the task's shipped base
policy, then sends `--rounds` rounds; each round sends one message of every kind below on one
connection (and opens new connections for the kinds that need them), bounded in count and time:

- `random_bytes`, `truncated` (a valid request cut short), `text` (a text frame), `not_a_map`
  (msgpack list / int / string), `missing_keys`, `wrong_shape`, `wrong_dtype` (strings, objects
  refused by the wire format), `nan_obs`, `inf_obs`, `nan_noise`, `inf_noise`, `nan_rtc_target`,
  `inf_rtc_weights`, `inf_beta`, `nan_beta`, `negative_beta`, `bool_beta`, `unknown_method`,
  `unknown_context`, `unhashable_context`, `huge` (over `max_message_bytes`), `huge_dims` (an array
  map claiming more bytes than it holds), `disconnect` (a request, then the connection dropped
  before the reply), and `valid` requests (plain infer, split encode / denoise with and without RTC
  at random betas) interleaved, whose replies must be finite `(H, A)` actions.

It counts messages sent, error replies by kind, normal replies, non-finite actions returned and
server crashes (the server thread gone, or a fresh connection refused after the rounds); the last
two must be 0. Every random value derives from `--seed`.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import websockets
import websockets.sync.client as ws_client

from arli import checkpoint
from arli.runtime import session, wire
from arli.runtime.server import PolicyServer, ServerConfig


def hostile(kind: str, rng: np.random.Generator, meta, valid_obs: np.ndarray) -> bytes | str:
    """One message of `kind` (module docstring)."""
    H, A = meta.H, meta.action_dim
    noise = rng.standard_normal((H, A)).astype(np.float32)
    bad = lambda shape, v: np.full(shape, v, np.float32)
    if kind == "random_bytes":
        return rng.bytes(int(rng.integers(1, 512)))
    if kind == "truncated":
        full = wire.pack({"obs": valid_obs, "noise": noise})
        return full[: int(rng.integers(1, len(full)))]
    if kind == "text":
        return "infer please"
    if kind == "not_a_map":
        return msgpack.packb([[1, 2], 3, "obs"][int(rng.integers(0, 3))])
    if kind == "missing_keys":
        return wire.pack({"noise": noise})
    if kind == "wrong_shape":
        return wire.pack({"obs": rng.standard_normal(valid_obs.size + 3).astype(np.float32)})
    if kind == "wrong_dtype":
        return wire.pack({"obs": "not an array"})
    if kind in ("nan_obs", "inf_obs"):
        return wire.pack({"obs": bad(valid_obs.shape, np.nan if kind == "nan_obs" else np.inf)})
    if kind in ("nan_noise", "inf_noise"):
        n = noise.copy()
        n[int(rng.integers(0, H)), int(rng.integers(0, A))] = np.nan if kind == "nan_noise" else -np.inf
        return wire.pack({"obs": valid_obs, "noise": n})
    rtc = {"rtc_target": np.zeros((H, A), np.float32), "rtc_weights": np.ones(H, np.float32), "rtc_beta": 5.0}
    if kind == "nan_rtc_target":
        rtc["rtc_target"] = bad((H, A), np.nan)
        return wire.pack({"obs": valid_obs, "noise": noise} | rtc)
    if kind == "inf_rtc_weights":
        rtc["rtc_weights"] = bad((H,), np.inf)
        return wire.pack({"obs": valid_obs, "noise": noise} | rtc)
    if kind in ("inf_beta", "nan_beta", "negative_beta", "bool_beta"):
        rtc["rtc_beta"] = {"inf_beta": float("inf"), "nan_beta": float("nan"), "negative_beta": -1.0, "bool_beta": True}[kind]
        return wire.pack({"obs": valid_obs, "noise": noise} | rtc)
    if kind == "unknown_method":
        return wire.pack({"method": "train", "obs": valid_obs})
    if kind == "unknown_context":
        return wire.pack({"method": "denoise", "context": 10**9, "noise": noise})
    if kind == "unhashable_context":
        return wire.pack({"method": "denoise", "context": [1, 2, 3], "noise": noise})
    if kind == "huge":
        return wire.pack({"obs": valid_obs, "pad": rng.bytes(10_000)})
    if kind == "huge_dims":
        return msgpack.packb({"obs": {"__ndarray__": True, "data": b"\0" * 8, "dtype": "<f4", "shape": [10**6, 10**6]}})
    raise ValueError(kind)


KINDS = ("random_bytes", "truncated", "text", "not_a_map", "missing_keys", "wrong_shape", "wrong_dtype", "nan_obs",
         "inf_obs", "nan_noise", "inf_noise", "nan_rtc_target", "inf_rtc_weights", "inf_beta", "nan_beta", "negative_beta",
         "bool_beta", "unknown_method", "unknown_context", "unhashable_context", "huge", "huge_dims")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n", 1)[1])
    p.add_argument("--rounds", type=int, default=60, help="rounds of every message kind (bounded: at most 10 minutes)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random message")
    p.add_argument("--env", default="toy", help="task whose shipped base policy is served")
    p.add_argument("--out", default="results/runtime/fuzz.json", help="where the counts are written (JSON)")
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    backend = session.local_backend(args.env, None)
    backend.warmup(5.0)
    server = PolicyServer(backend, ServerConfig(host="127.0.0.1", port=0, max_message_bytes=8192))
    port = server.start()
    uri, meta = f"ws://127.0.0.1:{port}", backend.metadata
    valid_obs = np.zeros(meta.obs_shape, np.float32)
    counts = collections.Counter()
    errors = collections.Counter()
    by_kind = collections.defaultdict(collections.Counter)
    non_finite, malformed_replies = 0, 0
    t0, deadline = time.time(), time.time() + 600

    def check(reply, kind):
        nonlocal non_finite, malformed_replies
        if isinstance(reply, str):
            err = json.loads(reply).get("error", "?")
            errors[err] += 1
            by_kind[kind][f"error:{err}"] += 1
            return
        out = wire.unpack(reply)
        if "actions" in out:
            a = np.asarray(out["actions"])
            non_finite += int(a.size - np.isfinite(a).sum())
            if a.shape != (meta.H, meta.action_dim):
                malformed_replies += 1
        counts["normal_replies"] += 1
        by_kind[kind]["normal"] += 1

    for r in range(args.rounds):
        if time.time() > deadline:
            break
        with ws_client.connect(uri, compression=None, max_size=None) as ws:
            ws.recv(timeout=10)  # the metadata
            for kind in KINDS:
                ws.send(hostile(kind, rng, meta, valid_obs))
                counts["sent"] += 1
                check(ws.recv(timeout=30), kind)
                # a valid request after every hostile one: the connection keeps serving
                if rng.random() < 0.5:
                    ws.send(wire.pack({"obs": rng.standard_normal(meta.obs_shape).astype(np.float32)}))
                    check(ws.recv(timeout=30), "valid")
                else:
                    ws.send(wire.pack({"method": "encode", "obs": rng.standard_normal(meta.obs_shape).astype(np.float32)}))
                    ctx = wire.unpack(ws.recv(timeout=30))["context"]
                    counts["normal_replies"] += 1
                    by_kind["valid"]["normal"] += 1
                    beta = float(rng.uniform(0.1, 50.0))
                    ws.send(wire.pack({"method": "denoise", "context": ctx, "release": True,
                                       "noise": rng.standard_normal((meta.H, meta.action_dim)).astype(np.float32),
                                       "rtc_target": rng.standard_normal((meta.H, meta.action_dim)).astype(np.float32),
                                       "rtc_weights": rng.uniform(0, 1, meta.H).astype(np.float32), "rtc_beta": beta}))
                    check(ws.recv(timeout=30), "valid")
                    counts["sent"] += 1
                counts["sent"] += 1
        # a request, then the connection dropped before its reply
        try:
            with ws_client.connect(uri, compression=None, max_size=None) as ws:
                ws.recv(timeout=10)
                ws.send(wire.pack({"obs": valid_obs}))
                counts["sent"] += 1
                by_kind["disconnect"]["sent"] += 1
        except websockets.WebSocketException:
            pass
    alive = server._thread is not None and server._thread.is_alive()
    try:
        with ws_client.connect(uri, compression=None, max_size=None) as ws:
            ws.recv(timeout=10)
            ws.send(wire.pack({"obs": valid_obs}))
            final_ok = "actions" in wire.unpack(ws.recv(timeout=30))
    except (OSError, websockets.WebSocketException):
        final_ok = False
    server.stop()
    summary = {
        "benchmark": "runtime_fuzz", "command": "python " + " ".join(sys.argv), "machine": checkpoint.machine(),
        "seed": args.seed, "rounds": args.rounds, "env": args.env, "kinds": list(KINDS) + ["disconnect", "valid"],
        "messages_sent": counts["sent"], "error_replies": dict(errors), "error_replies_total": sum(errors.values()),
        "normal_replies": counts["normal_replies"], "non_finite_actions_returned": non_finite,
        "malformed_action_replies": malformed_replies, "server_crashes": int(not (alive and final_ok)),
        "by_kind": {k: dict(v) for k, v in by_kind.items()}, "wall_s": time.time() - t0,
    }
    checkpoint.write_json(args.out, summary)
    print(json.dumps({k: v for k, v in summary.items() if k != "by_kind"}, indent=1))
    if non_finite or summary["server_crashes"] or malformed_replies:
        sys.exit(1)


if __name__ == "__main__":
    main()
