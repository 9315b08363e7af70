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

Every reply is strict JSON: a request holding ``NaN``/``Infinity`` is
refused, packet values are checked finite after the cast to the model's
dtype (float32), and a chunk that comes out non-finite is an ``error``
reply, never a bare ``NaN``.

Who may connect
    The server listens on loopback (127.0.0.1) unless told otherwise. On any
    other interface it needs a shared token (:class:`PolicyServer` refuses to
    start without one unless ``insecure=True``): each client sends
    ``Authorization: Bearer TOKEN`` in its websocket handshake, and a client
    without it, or with another token, gets HTTP 401 before its connection
    opens, so no message of it reaches the model. Tokens are compared with
    :func:`hmac.compare_digest` (constant time). ``ws://`` is not encrypted:
    on an untrusted network tunnel it (``ssh -L``).

Bounds (what one client can make the server hold)
    Frames above :data:`MAX_MESSAGE_BYTES` close the connection (code 1009);
    a request with more than :data:`MAX_NUMBERS` numbers is refused while it
    is parsed (a 16 MB list of numbers would be 2.7 million Python floats,
    about 100 MB); at most :data:`MAX_CONNECTIONS` clients are connected at
    once (HTTP 503 beyond). Buffers of 1 MiB and more are mapped on their own
    and freed heap pages trimmed after a large message, so the server's
    resident memory returns to its baseline (``benchmarks/serve_memory.py``).
"""

from __future__ import annotations

import base64
import ctypes
import hmac
import ipaddress
import json
import math
import os
import socket
import threading
import time
from http import HTTPStatus
from typing import Any

import numpy as np

from cortex_sdk.errors import ConfigError, CortexError, ModelError
from cortex_sdk.runtime.policy import PlanResult

MAX_MESSAGE_BYTES = 16 * 2**20
"""Largest frame either side accepts: three 1280 x 720 camera frames in base64 (11 MB) fit."""
MAX_NUMBERS = 65536
"""Most numbers (ints and floats) one request may hold; a packet has a few hundred plus image shapes."""
MAX_CONNECTIONS = 8
"""Clients connected at once (one model serves them one at a time anyway)."""
MAX_ID_CHARS = 256
"""A request ``id`` is echoed back: a string or integer this short, or null."""
TRIM_ABOVE_BYTES = 2**20
"""Buffers this large are mapped on their own (:func:`_map_large_buffers`), and a message this large
trims the heap after its reply (:func:`_release_memory`)."""
MIN_TOKEN_CHARS = 16
TOKEN_ENV = "CORTEX_SERVE_TOKEN"
"""Environment variable holding the shared token (read by ``cortex serve`` and :class:`RemotePolicy`)."""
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
            "environment_state": None if env is None else np.asarray(env, dtype=float).tolist(),
            "interventions": packet.get("interventions")}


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
        if len(raw) != math.prod(shape):  # exact: np.prod wraps around in int64 for huge shapes
            raise ModelError(f"camera {name!r}: {len(raw)} bytes do not fill shape {shape}")
        images[name] = np.frombuffer(raw, dtype=np.uint8).reshape(shape)
    return {"embodiment": data.get("embodiment"), "instruction": data.get("instruction"), "state": data.get("state"),
            "force": data.get("force"), "images": images, "environment_state": data.get("environment_state"),
            "interventions": data.get("interventions")}


def is_loopback(host: str) -> bool:
    """True when every address ``host`` names is a loopback address (127.0.0.0/8, ::1).

    ``""`` and ``0.0.0.0`` mean every interface; a name is resolved, and one
    that does not resolve is a :class:`ConfigError` (it could not be listened on).
    """
    if not host:
        return False
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except (socket.gaierror, UnicodeError):
        raise ConfigError(f"--host {host!r} is neither an IP address nor a name this machine resolves; "
                          "use 127.0.0.1 (loopback) or an address of one of this machine's interfaces") from None
    return all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def check_token(token: str | None) -> str | None:
    """A shared token: None, or at least :data:`MIN_TOKEN_CHARS` printable ASCII characters without spaces
    (it travels in an HTTP header)."""
    if token is None:
        return None
    if not isinstance(token, str) or len(token) < MIN_TOKEN_CHARS or not all(33 <= ord(c) < 127 for c in token):
        raise ConfigError(f"the serve token must be at least {MIN_TOKEN_CHARS} printable ASCII characters without "
                          "spaces; make one with: python -c 'import secrets; print(secrets.token_urlsafe(24))'")
    return token


def _check_port(port: Any) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"--port {port!r} is not a TCP port; give 1..65535 (0 picks a free one)")
    return port


def _parse_request(message: str) -> Any:
    """``json.loads`` that refuses NaN/Infinity and stops after :data:`MAX_NUMBERS` numbers, while parsing.

    The hooks run as each number is read, so a 16 MB list of numbers is refused
    after 65536 of them instead of becoming millions of Python floats first.
    """
    count = 0

    def number(kind: type) -> Any:
        def parse(text: str) -> Any:
            nonlocal count
            count += 1
            if count > MAX_NUMBERS:
                raise ModelError(f"request holds more than {MAX_NUMBERS} numbers; an observation packet needs a few "
                                 "hundred (send images as base64 'data')")
            value = kind(text)
            if kind is float and not np.isfinite(value):
                raise ModelError(f"request holds the number {text[:32]!r}, which is not finite in float64; "
                                 "send finite numbers")
            return value
        return parse

    def constant(name: str) -> Any:
        raise ModelError(f"request holds {name}, which JSON does not allow; send finite numbers")

    try:
        return json.loads(message, parse_float=number(float), parse_int=number(int), parse_constant=constant)
    except json.JSONDecodeError as exc:
        raise ModelError(f"request is not JSON ({exc.msg} at position {exc.pos})") from None
    except RecursionError:
        raise ModelError("request nests too deeply; an observation packet is two levels deep") from None


def _request_id(request: dict[str, Any]) -> Any:
    rid = request.get("id")
    if rid is None or (isinstance(rid, (str, int)) and not isinstance(rid, bool) and len(str(rid)) <= MAX_ID_CHARS):
        return rid
    raise ModelError(f"'id' must be a string or an integer of at most {MAX_ID_CHARS} characters, or null")


def _reply(payload: dict[str, Any]) -> str:
    """Strict JSON (``allow_nan=False``): a reply never carries a bare NaN or Infinity."""
    return json.dumps(payload, allow_nan=False)


M_MMAP_THRESHOLD = -3
"""glibc's ``mallopt`` parameter number for the mmap threshold."""


def _glibc() -> Any:
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc (macOS, musl): the allocator's defaults stay
        return None


def _map_large_buffers() -> None:
    """Make glibc serve every allocation of :data:`TRIM_ABOVE_BYTES` or more with its own mmap.

    Why: glibc raises its mmap threshold (up to 32 MB) each time a large
    block is freed, so after one big message the next ones come from the heap
    arenas and stay resident as fragments: the server's resident set stayed
    40-80 MB above its baseline after each kind of big message, more when
    they mixed. With a fixed threshold a freed message buffer goes back to the
    OS at once (measured: flat within 8 MB of the baseline;
    ``benchmarks/serve_memory.py`` for minutes of mixed traffic).
    Process-wide; a no-op without glibc.
    """
    libc = _glibc()
    if libc is not None and hasattr(libc, "mallopt"):
        libc.mallopt(M_MMAP_THRESHOLD, TRIM_ABOVE_BYTES)


def _release_memory() -> None:
    """Hand the heap pages freed by a large message back to the OS (glibc ``malloc_trim``)."""
    libc = _glibc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


class PolicyServer:
    """Serve a :class:`~cortex_sdk.runtime.policy.LocalPolicy` on ``ws://host:port`` (module docstring).

    Args:
        token: shared secret every client must send (``Authorization: Bearer TOKEN``); required to
            listen on any interface but loopback.
        insecure: listen on a non-loopback interface without a token (anyone who reaches the port can
            plan); must be asked for explicitly.
    """

    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = DEFAULT_PORT, token: str | None = None,
                 insecure: bool = False) -> None:
        self.policy = policy
        self.host = host
        self.port = _check_port(port)
        self.token = check_token(token)
        self.loopback = is_loopback(host)
        if not self.loopback and self.token is None and not insecure:
            raise ConfigError(
                f"listening on {host!r} (not loopback) would let anyone who reaches port {port} use the planner; "
                f"pass --token TOKEN (or set {TOKEN_ENV}) and give the robot the same token, or --insecure to "
                "serve without one on a network you trust"
            )
        self.served = 0
        self.errors = 0
        self.refused = 0
        self._lock = threading.Lock()
        self._live_lock = threading.Lock()
        self._live: set[Any] = set()
        self._server = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ requests
    def handle(self, message: str | bytes) -> str:
        """One request -> one reply (never raises for anything a client sends)."""
        request_id = None
        try:
            if isinstance(message, bytes):
                raise ModelError("binary frames are not accepted; send JSON text frames")
            request = _parse_request(message)
            if not isinstance(request, dict):
                raise ModelError("a request must be a JSON object with a 'type' field")
            request_id = _request_id(request)
            kind = request.get("type")
            if kind == "health":
                with self._lock:
                    health = self.policy.health()
                return _reply({"type": "health", **health, "served": self.served, "errors": self.errors})
            if kind == "plan":
                packet = decode_packet(request.get("observation"))
                del request  # the decoded packet is all that is needed; free the parsed text now
                with self._lock:
                    start = time.perf_counter()
                    result = self.policy.plan(packet)
                    elapsed = (time.perf_counter() - start) * 1e3
                try:
                    reply = _reply({"type": "plan", "id": request_id, "result": result.to_dict(),
                                    "server_inference_ms": round(elapsed, 3)})
                except ValueError:  # allow_nan=False met a NaN or infinity
                    raise ModelError(
                        "the model produced a non-finite chunk or score (NaN weights, or inputs far outside its "
                        "training data); nothing was sent to execute: check the checkpoint"
                    ) from None
                self.served += 1
                return reply
            raise ModelError(f"unknown request type {str(kind)[:64]!r}; use 'health' or 'plan'")
        except CortexError as exc:
            self.errors += 1
            return _reply({"type": "error", "id": request_id, "error": str(exc)})
        except Exception as exc:  # noqa: BLE001 - a bad request must never take the server down
            self.errors += 1
            return _reply({"type": "error", "id": request_id, "error": f"{type(exc).__name__}: {str(exc)[:500]}"})

    @property
    def connections(self) -> int:
        """Clients connected now."""
        return len(self._live)

    def _token_ok(self, header: str) -> bool:
        scheme, _, given = header.partition(" ")
        # compare_digest runs in constant time: the reply time says nothing about how much was right.
        return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), self.token.encode())

    def _authorise(self, connection: Any, request: Any) -> Any:
        """Handshake gate: a missing or wrong token (401) or one client too many (503) never opens a connection,
        so nothing such a client sends reaches the model."""
        if self.token is not None and not self._token_ok(request.headers.get("Authorization", "")):
            self.refused += 1
            return connection.respond(HTTPStatus.UNAUTHORIZED, "this server needs its token: send the header "
                                      "'Authorization: Bearer TOKEN' (cortex deploy --token)\n")
        if self.connections >= MAX_CONNECTIONS:
            self.refused += 1
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"the server already has {MAX_CONNECTIONS} clients; try again later\n")
        return None

    def _connection(self, websocket: Any) -> None:
        ws = _websockets()
        with self._live_lock:  # counted here, not at the handshake, so a failed handshake cannot leak a slot
            self._live.add(websocket)
            crowded = len(self._live) > MAX_CONNECTIONS
        try:
            if crowded:  # two handshakes raced past the gate
                websocket.close(1013, "too many clients; try again later")
                return
            for message in websocket:
                size = len(message)
                reply = self.handle(message)
                del message
                websocket.send(reply)
                if size >= TRIM_ABOVE_BYTES:
                    _release_memory()
        except ws.exceptions.ConnectionClosed:
            pass
        finally:
            with self._live_lock:
                self._live.discard(websocket)
            _release_memory()  # a connection closed on an oversized frame leaves its buffers behind

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "PolicyServer":
        """Listen (port 0 picks a free one, then ``self.port`` is the real one) and serve on a background thread."""
        ws = _websockets()
        _map_large_buffers()
        try:
            self._server = ws.sync.server.serve(
                self._connection, self.host, self.port, max_size=MAX_MESSAGE_BYTES, compression=None,
                process_request=self._authorise,
            )
        except OSError as exc:
            raise ConfigError(_listen_error(self.host, self.port, exc)) from None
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


def _listen_error(host: str, port: int, exc: OSError) -> str:
    import errno

    if exc.errno == errno.EADDRINUSE:
        return f"port {port} on {host} is already in use; pick another --port (0 picks a free one)"
    if exc.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT) or isinstance(exc, socket.gaierror):
        return f"{host!r} is not an address of this machine; pick one of its interfaces with --host (default 127.0.0.1)"
    if exc.errno == errno.EACCES:
        return f"port {port} needs privileges on this machine; pick a port above 1023 with --port"
    return f"cannot listen on {host}:{port} ({exc.strerror or exc}); check --host and --port"


class RemotePolicy:
    """The robot side: the :class:`~cortex_sdk.runtime.loop.Policy` interface over a ``cortex serve`` socket."""

    def __init__(self, url: str, timeout_s: float = 5.0, token: str | None = None) -> None:
        """``token``: the server's shared token (default: the ``CORTEX_SERVE_TOKEN`` environment variable)."""
        if not (url.startswith("ws://") or url.startswith("wss://")):
            raise ConfigError(f"remote URL {url!r} must start with ws:// or wss:// (e.g. ws://127.0.0.1:8765)")
        self.url = url
        self.timeout_s = timeout_s
        self.token = check_token(token if token is not None else (os.environ.get(TOKEN_ENV) or None))
        self._ws = None
        self._lock = threading.Lock()
        self._next_id = 0
        self.last_server_ms: float | None = None

    def _connect(self) -> Any:
        if self._ws is None:
            ws = _websockets()
            headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
            try:
                conn = ws.sync.client.connect(self.url, max_size=MAX_MESSAGE_BYTES, open_timeout=self.timeout_s,
                                              additional_headers=headers, compression=None)
                # A long-lived connection: enter its context now, close() leaves it.
                self._ws = conn.__enter__()
            except ws.exceptions.InvalidStatus as exc:
                raise ConfigError(_refusal(self.url, exc.response.status_code, self.token is not None)) from None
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


def _refusal(url: str, status: int, sent_token: bool) -> str:
    if status == HTTPStatus.UNAUTHORIZED:
        what = "refused the token sent" if sent_token else "needs a token"
        return (f"the policy server at {url} {what} (HTTP 401); pass the server's token with --token "
                f"(or set {TOKEN_ENV})")
    if status == HTTPStatus.SERVICE_UNAVAILABLE:
        return f"the policy server at {url} has as many clients as it takes (HTTP 503); try again later"
    return f"the policy server at {url} refused the connection (HTTP {status}); check --remote"
