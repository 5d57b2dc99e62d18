"""Serving a generator over HTTP, and the ``remote`` generator that uses it.

``tacodata serve SPEC --port P`` hosts any local generator (e.g. ``vtdit:CKPT`` on a GPU
machine) so many users share it; ``--generator remote:http://HOST:P`` samples through it and
gives the same candidates as the local backend for the same seeds.

Protocol (CONTRACT §7: nothing that is loaded can run code):

- ``GET /health`` → JSON ``{"generator": name}``;
- ``POST /sample`` with an ``.npz`` body (``numpy.load(..., allow_pickle=False)``): arrays
  ``image``, ``tactile``, ``seeds``, optionally ``state`` and ``sim_state``, and ``meta``, a
  UTF-8 JSON document (task, episode, frame, progress, fps, horizon) stored as bytes; the answer
  is an ``.npz`` with ``frames`` (k, T, H, W, 3), ``tactile`` (k, T, 12), optionally ``state`` and
  ``extra/<name>`` arrays.
- Requests and answers are bounded in size; a malformed request gets a 4xx JSON error and the
  server keeps serving. Bound to 127.0.0.1 by default; on any other address a token is required
  (``--token`` or ``TACODATA_TOKEN``), sent as ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import hmac
import io
import json
import os
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from tacodata.errors import TacoError

MAX_REQUEST_BYTES = 64 * 1024 * 1024
MAX_RESPONSE_BYTES = 1024 * 1024 * 1024
MAX_SEEDS = 1024
MAX_HORIZON = 1024
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
TOKEN_ENV = "TACODATA_TOKEN"


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load_npz(body: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(body), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def encode_request(anchor, seeds: list[int], horizon: int) -> bytes:
    meta = {"task": anchor.task, "episode": int(anchor.episode), "frame": int(anchor.frame),
            "progress": float(anchor.progress), "fps": int(anchor.fps), "horizon": int(horizon),
            "scene": getattr(anchor, "scene", None)}
    arrays = {"image": np.asarray(anchor.image, np.uint8), "tactile": np.asarray(anchor.tactile, np.float32),
              "seeds": np.asarray(seeds, np.int64), "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    if anchor.state is not None:
        arrays["state"] = np.asarray(anchor.state, np.float32)
    if anchor.sim_state is not None:
        arrays["sim_state"] = np.asarray(anchor.sim_state, np.float64)
    return _npz(arrays)


def decode_request(body: bytes):
    """(Anchor, seeds, horizon) from a request body; ValueError for anything malformed."""
    from tacodata.backends import Anchor

    try:
        a = _load_npz(body)
        meta = json.loads(bytes(a["meta"].astype(np.uint8)).decode())
        image, tactile, seeds = a["image"], a["tactile"], a["seeds"]
    except Exception as exc:  # noqa: BLE001 - any malformed body is the client's error
        raise ValueError(f"malformed request: {type(exc).__name__}: {exc}") from None
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if tactile.shape != (12,) or not np.isfinite(tactile).all():
        raise ValueError(f"tactile must be 12 finite values, got {tactile.shape}")
    if seeds.ndim != 1 or not 1 <= len(seeds) <= MAX_SEEDS:
        raise ValueError(f"seeds: 1 to {MAX_SEEDS} integers")
    horizon = meta.get("horizon")
    if not isinstance(horizon, int) or not 1 <= horizon <= MAX_HORIZON:
        raise ValueError(f"horizon must be an integer in 1..{MAX_HORIZON}")
    anchor = Anchor(episode=int(meta.get("episode", 0)), frame=int(meta.get("frame", 0)),
                    task=str(meta.get("task", "")),
                    image=image, tactile=tactile, state=a.get("state"), sim_state=a.get("sim_state"),
                    progress=float(meta.get("progress", float("nan"))), fps=int(meta.get("fps", 10)),
                    scene=meta.get("scene") if isinstance(meta.get("scene"), str) else None)
    return anchor, [int(s) for s in seeds], horizon


def encode_segments(segments) -> bytes:
    arrays = {"frames": np.stack([s.frames for s in segments]).astype(np.uint8),
              "tactile": np.stack([s.tactile for s in segments]).astype(np.float32)}
    if all(s.state is not None for s in segments):
        arrays["state"] = np.stack([s.state for s in segments]).astype(np.float32)
    for k in segments[0].extra:
        arrays[f"extra/{k}"] = np.stack([s.extra[k] for s in segments]).astype(np.float32)
    return _npz(arrays)


def decode_segments(body: bytes):
    from tacodata.backends import Segment

    a = _load_npz(body)
    extras = {k.removeprefix("extra/"): v for k, v in a.items() if k.startswith("extra/")}
    return [Segment(frames=a["frames"][j], tactile=a["tactile"][j],
                    state=a["state"][j] if "state" in a else None,
                    extra={k: v[j] for k, v in extras.items()}) for j in range(len(a["frames"]))]


# ---- server ----------------------------------------------------------------------------------------
def make_server(generator, host: str = "127.0.0.1", port: int = 0, token: str | None = None) -> ThreadingHTTPServer:
    """An HTTP server for ``generator`` (not yet serving: call ``serve_forever``)."""
    token = token or os.environ.get(TOKEN_ENV) or None
    if host not in LOCAL_HOSTS and not token:
        raise TacoError(f"serving on {host} needs a token (--token or {TOKEN_ENV}); without one, bind 127.0.0.1")
    from concurrent.futures import ThreadPoolExecutor

    # One thread owns the generator: generators are not thread-safe, and an offscreen GL context
    # (MuJoCo's renderer) may only be used by the thread that made it current.
    worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tacodata-generator")

    class Handler(BaseHTTPRequestHandler):
        server_version = "tacodata"

        def log_message(self, *args):  # quiet; errors are answered, not logged
            pass

        def _json(self, code: int, obj: dict) -> None:
            body = json.dumps(obj).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def _authorized(self) -> bool:
            if not token:
                return True
            got = self.headers.get("Authorization", "")
            return hmac.compare_digest(got.encode(), f"Bearer {token}".encode())

        def do_GET(self):  # noqa: N802 - http.server's naming
            if not self._authorized():
                return self._json(401, {"error": "missing or wrong token"})
            if self.path != "/health":
                return self._json(404, {"error": f"no such endpoint {self.path}"})
            self._json(200, {"generator": generator.name})

        def do_POST(self):  # noqa: N802
            if not self._authorized():
                return self._json(401, {"error": "missing or wrong token"})
            if self.path != "/sample":
                return self._json(404, {"error": f"no such endpoint {self.path}"})
            try:
                length = int(self.headers.get("Content-Length", ""))
            except ValueError:
                return self._json(411, {"error": "Content-Length required"})
            if not 0 < length <= MAX_REQUEST_BYTES:
                return self._json(413, {"error": f"request must be 1..{MAX_REQUEST_BYTES} bytes"})
            body = self.rfile.read(length)
            try:
                anchor, seeds, horizon = decode_request(body)
                h, w = anchor.image.shape[:2]
                if len(seeds) * (horizon + 1) * h * w * 3 > MAX_RESPONSE_BYTES:
                    raise ValueError("the answer would exceed the response size limit; ask for fewer seeds")
                segments = worker.submit(generator.sample, anchor, seeds, horizon).result()
            except (ValueError, TacoError) as exc:
                return self._json(400, {"error": str(exc)})
            except Exception as exc:  # noqa: BLE001 - the server keeps serving
                return self._json(500, {"error": f"{type(exc).__name__}: {exc}"})
            out = encode_segments(segments)
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(len(out)))
            self.end_headers()
            self.wfile.write(out)

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True

    def close_generator() -> None:
        """Release the generator on its own thread (call after ``shutdown``)."""
        if hasattr(generator, "close"):
            worker.submit(generator.close).result()
        worker.shutdown()

    server.close_generator = close_generator
    return server


# ---- client ---------------------------------------------------------------------------------------
class RemoteGenerator:
    """``remote:http://HOST:PORT``: samples through ``tacodata serve``."""

    name = "remote"
    resources = {"num_cpus": 0.25, "num_gpus": 0}

    def __init__(self, arg: str | None = None, *, timeout: float = 600.0, token: str | None = None):
        if not arg or not arg.startswith(("http://", "https://")):
            raise TacoError("the remote generator needs a URL: --generator remote:http://HOST:PORT")
        self.url = arg.rstrip("/")
        self.timeout = timeout
        self.token = token or os.environ.get(TOKEN_ENV)

    def _request(self, path: str, data: bytes | None = None) -> bytes:
        import urllib.error
        import urllib.request

        req = urllib.request.Request(self.url + path, data=data, method="POST" if data is not None else "GET")
        if data is not None:
            req.add_header("Content-Type", "application/octet-stream")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return resp.read(MAX_RESPONSE_BYTES + 1)
        except urllib.error.HTTPError as exc:
            try:
                msg = json.loads(exc.read(65536)).get("error", "")
            except ValueError:
                msg = ""
            raise TacoError(f"{self.url}: HTTP {exc.code} {msg}".strip()) from None
        except (urllib.error.URLError, OSError) as exc:
            raise TacoError(f"{self.url}: cannot reach the generator server ({getattr(exc, 'reason', exc)})") from None

    def sample(self, anchor, seeds: list[int], horizon: int):
        body = self._request("/sample", encode_request(anchor, seeds, horizon))
        if len(body) > MAX_RESPONSE_BYTES:
            raise TacoError(f"{self.url}: the answer exceeds {MAX_RESPONSE_BYTES} bytes")
        try:
            return decode_segments(body)
        except Exception as exc:  # noqa: BLE001
            raise TacoError(f"{self.url}: malformed answer ({exc})") from None
