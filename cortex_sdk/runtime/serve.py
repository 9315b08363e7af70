"""Remote inference over a websocket: ``cortex serve`` on the GPU machine, :class:`RemotePolicy` on the robot.

Protocol (JSON text frames, one reply per request)::

    -> {"type": "health"}
    <- {"type": "health", "ok": true, "preset": ..., "k": ..., "checkpoint": ..., "served": N, "errors": M}
    -> {"type": "plan", "id": ANY, "observation": PACKET}
    <- {"type": "plan", "id": ANY, "result": PlanResult, "server_inference_ms": float}
    <- {"type": "error", "id": ANY | null, "error": "what was wrong and how to fix it"}

``PACKET`` is an observation packet (:mod:`cortex_sdk.runtime.policy`) with
each image as ``{"shape": [H, W, 3], "dtype": "uint8", "data": base64}``.
A malformed request gets an ``error`` reply and the connection stays open;
nothing a client sends can stop the server. ``server_inference_ms`` is the
server's own time from the decoded packet to the chunk (what the robot's
end-to-end latency adds network time to). Requests are served one at a time
(one model, one random stream).
"""

from __future__ import annotations

import base64
import json
import threading
import time
from typing import Any

import numpy as np

from cortex_sdk.errors import ConfigError, CortexError, ModelError
from cortex_sdk.runtime.policy import PlanResult

MAX_MESSAGE_BYTES = 32 * 2**20
DEFAULT_PORT = 8765


def _websockets():
    try:
        import websockets.sync.client
        import websockets.sync.server
    except ImportError:  # pragma: no cover - the serve extra is part of `make setup`
        raise ConfigError("remote inference needs the websockets package: pip install 'cortex-sdk[serve]'") from None
    return websockets


def encode_packet(packet: dict[str, Any]) -> dict[str, Any]:
    """A packet as JSON-ready values (images base64)."""
    images = {}
    for name, img in packet["images"].items():
        arr = np.ascontiguousarray(img, dtype=np.uint8)
        images[name] = {"shape": list(arr.shape), "dtype": "uint8", "data": base64.b64encode(arr.tobytes()).decode()}
    force, env = packet.get("force"), packet.get("environment_state")
    return {"embodiment": packet["embodiment"], "instruction": packet["instruction"],
            "state": np.asarray(packet["state"], dtype=float).tolist(),
            "force": None if force is None else np.asarray(force, dtype=float).tolist(), "images": images,
            "environment_state": None if env is None else np.asarray(env, dtype=float).tolist()}


def decode_packet(data: Any) -> dict[str, Any]:
    """The inverse of :func:`encode_packet`; raises :class:`ModelError` naming the bad field."""
    if not isinstance(data, dict):
        raise ModelError(f"'observation' must be an object, got {type(data).__name__}")
    images_in = data.get("images")
    if not isinstance(images_in, dict):
        raise ModelError("'observation.images' must be an object of camera name -> {shape, dtype, data}")
    images = {}
    for name, item in images_in.items():
        if not isinstance(item, dict) or item.get("dtype") != "uint8" or not isinstance(item.get("data"), str):
            raise ModelError(f"camera {name!r}: expected {{'shape': [H, W, 3], 'dtype': 'uint8', 'data': base64}}")
        shape = item.get("shape")
        if not (isinstance(shape, list) and len(shape) == 3 and all(isinstance(s, int) and s > 0 for s in shape)):
            raise ModelError(f"camera {name!r}: 'shape' must be [H, W, 3] positive integers, got {shape!r}")
        try:
            raw = base64.b64decode(item["data"], validate=True)
        except (ValueError, TypeError):
            raise ModelError(f"camera {name!r}: 'data' is not valid base64") from None
        if len(raw) != int(np.prod(shape)):
            raise ModelError(f"camera {name!r}: {len(raw)} bytes do not fill shape {shape}")
        images[name] = np.frombuffer(raw, dtype=np.uint8).reshape(shape)
    return {"embodiment": data.get("embodiment"), "instruction": data.get("instruction"), "state": data.get("state"),
            "force": data.get("force"), "images": images, "environment_state": data.get("environment_state")}


class PolicyServer:
    """Serve a :class:`~cortex_sdk.runtime.policy.LocalPolicy` on ``ws://host:port`` (module docstring)."""

    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> None:
        self.policy = policy
        self.host = host
        self.port = port
        self.served = 0
        self.errors = 0
        self._lock = threading.Lock()
        self._server = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ requests
    def handle(self, message: str | bytes) -> str:
        """One request -> one reply (never raises for anything a client sends)."""
        request_id = None
        try:
            if isinstance(message, bytes):
                raise ModelError("binary frames are not accepted; send JSON text frames")
            try:
                request = json.loads(message)
            except json.JSONDecodeError as exc:
                raise ModelError(f"request is not JSON ({exc.msg} at position {exc.pos})") from None
            if not isinstance(request, dict):
                raise ModelError("a request must be a JSON object with a 'type' field")
            request_id = request.get("id")
            kind = request.get("type")
            if kind == "health":
                with self._lock:
                    health = self.policy.health()
                return json.dumps({"type": "health", **health, "served": self.served, "errors": self.errors})
            if kind == "plan":
                packet = decode_packet(request.get("observation"))
                with self._lock:
                    start = time.perf_counter()
                    result = self.policy.plan(packet)
                    elapsed = (time.perf_counter() - start) * 1e3
                    self.served += 1
                return json.dumps({"type": "plan", "id": request_id, "result": result.to_dict(),
                                   "server_inference_ms": round(elapsed, 3)})
            raise ModelError(f"unknown request type {kind!r}; use 'health' or 'plan'")
        except CortexError as exc:
            self.errors += 1
            return json.dumps({"type": "error", "id": request_id, "error": str(exc)})
        except Exception as exc:  # noqa: BLE001 - a bad request must never take the server down
            self.errors += 1
            return json.dumps({"type": "error", "id": request_id, "error": f"{type(exc).__name__}: {exc}"})

    def _connection(self, websocket: Any) -> None:
        ws = _websockets()
        try:
            for message in websocket:
                websocket.send(self.handle(message))
        except ws.exceptions.ConnectionClosed:
            pass

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "PolicyServer":
        """Listen (port 0 picks a free one, then ``self.port`` is the real one) and serve on a background thread."""
        ws = _websockets()
        try:
            self._server = ws.sync.server.serve(self._connection, self.host, self.port, max_size=MAX_MESSAGE_BYTES)
        except OSError as exc:
            raise ConfigError(f"cannot listen on {self.host}:{self.port} ({exc.strerror}); pick another --port") from None
        self.port = int(self._server.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="cortex-serve", daemon=True)
        self._thread.start()
        return self

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def serve_forever(self) -> None:
        """Serve until interrupted (starts the server if :meth:`start` has not)."""
        if self._server is None:
            self.start()
        assert self._thread is not None
        try:
            while self._thread.is_alive():
                self._thread.join(0.5)
        finally:
            self.stop()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


class RemotePolicy:
    """The robot side: the :class:`~cortex_sdk.runtime.loop.Policy` interface over a ``cortex serve`` socket."""

    def __init__(self, url: str, timeout_s: float = 5.0) -> None:
        if not (url.startswith("ws://") or url.startswith("wss://")):
            raise ConfigError(f"remote URL {url!r} must start with ws:// or wss:// (e.g. ws://127.0.0.1:8765)")
        self.url = url
        self.timeout_s = timeout_s
        self._ws = None
        self._lock = threading.Lock()
        self._next_id = 0
        self.last_server_ms: float | None = None

    def _connect(self) -> Any:
        if self._ws is None:
            ws = _websockets()
            try:
                conn = ws.sync.client.connect(self.url, max_size=MAX_MESSAGE_BYTES, open_timeout=self.timeout_s)
                # A long-lived connection: enter its context now, close() leaves it.
                self._ws = conn.__enter__()
            except (OSError, TimeoutError, ws.exceptions.InvalidURI, ws.exceptions.InvalidHandshake) as exc:
                raise ConfigError(f"cannot reach the policy server at {self.url} ({exc}); start `cortex serve` "
                                  "there or fix --remote") from None
        return self._ws

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request and return the reply; an ``error`` reply raises :class:`ModelError`."""
        with self._lock:
            ws = self._connect()
            self._next_id += 1
            message = {**message, "id": self._next_id}
            try:
                ws.send(json.dumps(message))
                reply = json.loads(ws.recv(timeout=self.timeout_s))
            except Exception as exc:
                self.close_connection()
                raise ModelError(f"policy server {self.url} did not answer ({type(exc).__name__}: {exc})") from None
        if reply.get("type") == "error":
            raise ModelError(f"policy server {self.url}: {reply.get('error')}")
        return reply

    def health(self) -> dict[str, Any]:
        reply = self.request({"type": "health"})
        return {**{k: v for k, v in reply.items() if k != "type"}, "remote": self.url}

    def plan(self, packet: dict[str, Any]) -> PlanResult:
        from cortex_sdk.runtime.policy import check_packet

        check_packet(packet)
        reply = self.request({"type": "plan", "observation": encode_packet(packet)})
        result = PlanResult.from_dict(reply["result"])
        self.last_server_ms = float(reply["server_inference_ms"])
        result.timings_ms = {**result.timings_ms, "server_inference": self.last_server_ms}
        return result

    def close_connection(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001 - closing a broken socket
                pass
            self._ws = None

    def close(self) -> None:
        with self._lock:
            self.close_connection()
