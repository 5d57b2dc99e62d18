"""Dataset → MCAP: what Foxglove and Rerun read, and the round trip back through ingest."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tacodata.errors import TacoError
from tests.conftest import tree_digest
from tests.test_mcap_ingest import assert_error, cli

EXPORT_MAPPING = Path(__file__).resolve().parents[1] / "recipes" / "mappings" / "tacodata-export.yaml"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from tacodata import synthetic

    d = tmp_path_factory.mktemp("export")
    synthetic.write(d / "ds", n_demos=1, n_rollouts=2, length=12, size=48, seed=3)
    digest = tree_digest(d / "ds")
    code, out, err = cli("export", d / "ds", "--format", "mcap", "-o", d / "ds.mcap")
    assert code == 0, err
    assert tree_digest(d / "ds") == digest            # the input is only read
    return d


def test_round_trip_keeps_frames_and_tactile(exported, tmp_path):
    import tacodata.dataset as td

    code, out, err = cli("ingest", exported / "ds.mcap", "-o", tmp_path / "back", "--mapping", EXPORT_MAPPING)
    assert code == 0, err
    a, b = td.open(exported / "ds"), td.open(tmp_path / "back")
    assert b.num_episodes == a.num_episodes == 3
    assert b.lengths.tolist() == a.lengths.tolist()
    np.testing.assert_array_equal(b.column("observation.tactile"), a.column("observation.tactile"))
    np.testing.assert_array_equal(b.column("observation.state"), a.column("observation.state"))
    np.testing.assert_array_equal(b.column("action"), a.column("action"))
    assert [b.episode_task(i) for i in range(3)] == [a.episode_task(i) for i in range(3)]
    cols = ["source", "outcome"]
    assert b.episodes_sidecar.select(cols).to_pylist() == a.episodes_sidecar.select(cols).to_pylist()
    # Camera frames went through JPEG (q 90) and AV1 twice: close, not equal.
    for ep in range(3):
        diff = np.abs(a.frames(ep).astype(int) - b.frames(ep).astype(int))
        assert diff.mean() < 4, diff.mean()


def test_exported_file_layout(exported):
    from mcap.reader import make_reader

    from tacodata.io.mcap_read import decode_foxglove_image_proto, decode_image

    with open(exported / "ds.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        image_schema = summary.schemas[by_topic["/camera/front"].schema_id]
        assert (image_schema.name, image_schema.encoding) == ("foxglove.CompressedImage", "protobuf")
        assert by_topic["/tactile/left"].message_encoding == "json"
        assert counts["/camera/front"] == counts["/tactile/right"] == counts["/action"] == 36
        assert counts["/tacodata/episode"] == 6                       # a start and an end per episode
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["tacodata"]["fps"] == "10"
        msgs = list(reader.iter_messages(topics=["/camera/front", "/tactile/left"]))
    img = decode_foxglove_image_proto(msgs[0][2].data)
    assert img["format"] == "jpeg" and img["data"][:2] == b"\xff\xd8"
    assert decode_image(img, (48, 48)).shape == (48, 48, 3)
    times = sorted({m.log_time for _, c, m in msgs if c.topic == "/tactile/left"})
    assert np.diff(times)[:11].tolist() == [100_000_000] * 11        # frames exactly 1/fps apart
    left = json.loads(next(m.data for _, c, m in msgs if c.topic == "/tactile/left"))
    assert set(left) >= {"timestamp", "force", "torque"} and set(left["force"]) == {"x", "y", "z"}


def rerun_bin() -> str:
    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else shutil.which("rerun")


def test_rerun_opens_the_export(exported, tmp_path):
    """Rerun's own MCAP importer (``rerun mcap convert``) reads the file and decodes the camera."""
    rrd = tmp_path / "ds.rrd"
    r = subprocess.run([rerun_bin(), "mcap", "convert", str(exported / "ds.mcap"), "-o", str(rrd)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([rerun_bin(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([rerun_bin(), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    cam = [ln for ln in lines if "- /camera/front -" in ln and "EncodedImage:blob" in ln]
    assert cam and "with 36 rows" in cam[0]                        # every frame became an image
    for topic in ("/tactile/left", "/tactile/right", "/joint_states", "/action", "/tacodata/episode"):
        assert any(f"- {topic} -" in ln and "McapMessage:data" in ln for ln in lines), topic


def test_export_errors_leave_nothing(exported, tmp_path):
    target = tmp_path / "exists.mcap"
    target.write_bytes(b"keep")
    assert_error(*cli("export", exported / "ds", "--format", "mcap", "-o", target)[::2], "already exists")
    assert target.read_bytes() == b"keep"
    assert_error(*cli("export", exported / "ds", "--format", "zip", "-o", tmp_path / "x")[::2], "zip")
    assert_error(*cli("export", tmp_path / "nope", "-o", tmp_path / "y.mcap")[::2])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y.mcap").exists()


def test_failed_export_removes_its_temp_file(exported, tmp_path, monkeypatch):
    import cv2

    from tacodata.io import export

    calls = {"n": 0}
    real = cv2.imencode

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] > 20:
            raise RuntimeError("disk full")
        return real(*a, **k)

    monkeypatch.setattr(cv2, "imencode", flaky)
    with pytest.raises(RuntimeError):
        export(exported / "ds", "mcap", tmp_path / "out.mcap")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(TacoError, match="unknown export format"):
        export(exported / "ds", "rlinf", tmp_path / "out")


def test_export_of_a_lerobot_recorded_dataset_with_added_columns(lerobot_ds, tmp_path):
    """A dataset lerobot wrote, plus a per-frame column: every frame and the column reach the file."""
    from mcap.reader import make_reader

    import tacodata.dataset as td
    from tacodata.io import export_mcap

    src = td.open(lerobot_ds)
    progress = np.linspace(0, 1, src.num_frames, dtype=np.float32)
    ds = td.with_columns(src, {"progress": progress}, tmp_path / "with", stage="test")
    export_mcap(ds, tmp_path / "x.mcap")
    with open(tmp_path / "x.mcap", "rb") as fh:
        rows = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/tacodata/frame"])]
        fh.seek(0)
        summary = make_reader(fh).get_summary()
    counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
    assert counts["/camera/front"] == src.num_frames and len(rows) == src.num_frames
    got = np.array([r["progress"] for r in sorted(rows, key=lambda r: (r["episode_index"], r["frame_index"]))])
    np.testing.assert_array_equal(got.astype(np.float32), progress)
    assert [r["frame_index"] for r in rows[:3]] == [0, 1, 2]
