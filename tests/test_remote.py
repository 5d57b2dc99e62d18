"""The remote generator against `tacodata serve`'s server on 127.0.0.1; the sim generator's seeds."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

from tacodata.backends import Anchor
from tacodata.backends.remote import RemoteGenerator, make_server
from tacodata.backends.sim import SimGenerator
from tacodata.errors import TacoError


@pytest.fixture(scope="module")
def anchor():
    from tacodata.sim import TASKS, SimEnv

    with SimEnv("wipe_whiteboard", size=32) as env:
        env.reset(seed=4, length=30)
        for _ in range(8):
            env.step(env.expert_action())
        return Anchor(episode=0, frame=8, task=TASKS["wipe_whiteboard"], image=env.render(),
                      tactile=env.tactile().astype(np.float32),
                      state=env.state().astype(np.float32), sim_state=env.get_state(), progress=0.3, fps=10)


@pytest.fixture(scope="module")
def server():
    gen = SimGenerator()
    srv = make_server(gen, "127.0.0.1", 0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()
    srv.close_generator()


def test_sim_seeds(anchor):
    gen = SimGenerator()
    a = gen.sample(anchor, [1, 2], 4)
    b = gen.sample(anchor, [1, 2], 4)
    assert np.array_equal(a[0].frames, b[0].frames) and np.array_equal(a[0].tactile, b[0].tactile)
    assert not np.array_equal(a[0].extra["action.commanded"], a[1].extra["action.commanded"])
    assert not np.array_equal(a[0].tactile[1:], a[1].tactile[1:])
    np.testing.assert_array_equal(a[0].frames[0], anchor.image)  # frame 0 is the anchor's
    np.testing.assert_array_equal(a[1].tactile[0], anchor.tactile)
    gen.close()


def test_remote_equals_local(anchor, server):
    gen = SimGenerator()
    local = gen.sample(anchor, [5, 9, 11], 4)
    gen.close()
    remote = RemoteGenerator(server).sample(anchor, [5, 9, 11], 4)
    assert len(remote) == 3
    for a, b in zip(local, remote, strict=True):
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.tactile, b.tactile)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.extra["action.commanded"], b.extra["action.commanded"])


def _post(url, body, headers=None):
    req = urllib.request.Request(url, data=body, method="POST", headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_malformed_requests_get_4xx_and_the_server_keeps_serving(anchor, server):
    code, body = _post(server + "/sample", b"not an npz at all")
    assert code == 400 and "malformed" in json.loads(body)["error"]
    import io

    buf = io.BytesIO()
    np.savez(buf, image=np.zeros((4, 4), np.uint8), tactile=np.zeros(12, np.float32), seeds=np.array([1]),
             meta=np.frombuffer(b'{"horizon": 3}', np.uint8))
    code, body = _post(server + "/sample", buf.getvalue())
    assert code == 400 and "image" in json.loads(body)["error"]
    buf = io.BytesIO()
    np.savez(buf, x=np.array([object()], dtype=object))
    code, _ = _post(server + "/sample", buf.getvalue())
    assert code == 400  # pickled arrays are refused, never loaded
    code, _ = _post(server + "/nope", b"x")
    assert code == 404
    with urllib.request.urlopen(server + "/health", timeout=30) as r:
        assert json.loads(r.read()) == {"generator": "sim"}
    assert len(RemoteGenerator(server).sample(anchor, [1], 2)) == 1  # still serving


def test_token_and_binding(anchor, monkeypatch):
    monkeypatch.delenv("TACODATA_TOKEN", raising=False)
    with pytest.raises(TacoError, match="needs a token"):
        make_server(SimGenerator(), "0.0.0.0", 0)  # refused before anything renders
    srv = make_server(SimGenerator(), "127.0.0.1", 0, token="s3cret")
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}"
    try:
        with pytest.raises(TacoError, match="HTTP 401"):
            RemoteGenerator(url).sample(anchor, [1], 2)
        monkeypatch.setenv("TACODATA_TOKEN", "s3cret")
        assert len(RemoteGenerator(url).sample(anchor, [1], 2)) == 1
    finally:
        srv.shutdown()
        srv.server_close()
        srv.close_generator()
    with pytest.raises(TacoError, match="cannot reach"):
        RemoteGenerator(url).sample(anchor, [1], 2)
    with pytest.raises(TacoError, match="needs a URL"):
        RemoteGenerator("localhost:1")
