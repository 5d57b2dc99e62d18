"""``tacodata view`` / :mod:`viewer`: real .rrd files, checked with the ``rerun rrd`` CLI of rerun-sdk.

The datasets are written by lerobot's own writer (``lerobot_ds``) and by ``tacodata.dataset``; the
columns and sidecars that the annotate/progress/anchor/label/imagine/filter stages will write
(CONTRACT §2) are added here with ``with_columns`` / ``append_episodes``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import tacodata.dataset as td
from tacodata import synthetic
from tacodata.errors import TacoError
from viewer import write_recording

BIN = Path(sys.executable).parent
CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows \([^)]*\) - (\S+) - data columns: \[(.*)\]$")


def rrd(*args: str) -> str:
    out = subprocess.run([str(BIN / "rerun"), "rrd", *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def chunks(path: Path) -> list[tuple[str, int, list[str]]]:
    """(entity, rows, components) of every chunk, from ``rerun rrd print -v``."""
    found = []
    for line in rrd("print", "-v", str(path)).splitlines():
        m = CHUNK.match(line.strip())
        if m:
            comps = [c.split("@", 1)[1] for c in m.group(3).split()]
            found.append((m.group(2), int(m.group(1)), comps))
    assert found, "no chunks printed"
    return found


def rows_of(found, entity: str, component: str) -> int:
    return sum(n for e, n, comps in found if e == entity and component in comps)


def table(path: Path, entity: str) -> list[list[str]]:
    """Rows [row id, frame, time, value] of the temporal chunks of ``entity`` (``rerun rrd print -vvv``)."""
    rows, header = [], []
    for line in rrd("print", "-vvv", "--entity", entity, str(path)).splitlines():
        cells = [c.strip(" │") for c in line.strip().split("┆")]
        if cells[0] == "RowId":
            header = cells
        elif cells[0].startswith("row_") and header[1:3] == ["frame", "time"]:
            rows.append(cells)
    return rows


def text_of(path: Path, entity: str) -> str:
    """A TextDocument in full (``rrd print`` truncates long cells), via rerun's own RrdReader."""
    from rerun.experimental import RrdReader

    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            if "TextDocument:text" in batch.schema.names:
                return batch.column("TextDocument:text").to_pylist()[0][0]
    raise AssertionError(f"no TextDocument at {entity}")


# ---- datasets -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def annotated(lerobot_ds, tmp_path_factory) -> td.Dataset:
    """lerobot's 5-episode dataset plus progress, progress_pred, advantage and an anchors sidecar."""
    ds = td.open(lerobot_ds)
    n = ds.num_frames
    rng = np.random.default_rng(1)
    ep = ds.frame_episode()
    fi = np.concatenate([np.arange(L) for L in ds.lengths])
    progress = (fi / ds.lengths[ep]).astype(np.float32)
    anchors = pa.table({"episode_index": pa.array([3, 3, 4], pa.int64()),
                        "frame_index": pa.array([11, 6, 9], pa.int64()),
                        "progress_pred": pa.array([0.41, 0.30, 0.5], pa.float32()),
                        "window": pa.array([3, 3, 3], pa.int64()), "eps": pa.array([0.01] * 3)})
    out = tmp_path_factory.mktemp("view") / "annotated"
    return td.with_columns(ds, {"progress": progress,
                                "progress_pred": (progress + rng.normal(0, 0.02, n)).astype(np.float32),
                                "advantage": (fi < 12).astype(np.int64)},
                           out, stage="test-annotate", params={}, sidecars={"anchors": anchors})


VERDICTS = [(True, "ok", 0.2), (False, "tactile: frame 4 right.fz 41.0 > bound 20.0", 0.3),
            (True, "ranked out: gain below τ_p", -0.05)]


def candidates_of(parent: td.Dataset, out: Path, *, anchor=(3, 6), k=3, horizon=8, lineage=True,
                  filtered=True) -> td.Dataset:
    """A candidates dataset as imagine (+ filter's columns when ``filtered``) writes it (CONTRACT §2)."""
    eps = []
    for j, (cols, task, _side) in enumerate(synthetic.episodes(0, k, length=horizon + 1, size=32, seed=7)):
        valid, reason, gain = VERDICTS[j % 3]
        side = {"source": "imagined", "outcome": "unknown", "parent_episode": anchor[0],
                "anchor_frame": anchor[1], "seed": 100 + j, "gain": gain}
        eps.append(td.Episode(cols, task, {**side, "valid": valid, "reason": reason} if filtered else side))
    td.append_episodes(None, eps, out, stage="imagine", params={}, fps=parent.fps,
                       features=synthetic.features(32), robot_type="fr3")
    if lineage:  # imagine records its input as parents[0]; append_episodes(None, ...) cannot yet.
        path = out / "meta" / "tacodata" / "lineage.json"
        record = json.loads(path.read_text())
        record["parents"] = [{"id": parent.lineage["id"], "path": str(parent.root)}]
        path.write_text(json.dumps(record))
    return td.open(out)


@pytest.fixture(scope="module")
def recording(annotated, tmp_path_factory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("rrd") / "all.rrd"
    return out, write_recording(annotated.root, out)


# ---- episodes ---------------------------------------------------------------------------------
def test_every_episode_has_video_references_forces_progress_rows_per_frame(annotated, recording):
    path, summary = recording
    rrd("verify", str(path))
    found = chunks(path)
    assert summary.episodes == list(range(annotated.num_episodes))
    for e, length in enumerate(annotated.lengths):
        p = f"/episode_{e}"
        assert rows_of(found, f"{p}/camera/front", "VideoFrameReference:timestamp") == length
        assert rows_of(found, f"{p}/camera/front", "VideoFrameReference:video_reference") == 1  # static
        for s in ("left/force", "left/torque", "right/force", "right/torque"):
            assert rows_of(found, f"{p}/tactile/{s}", "Scalars:scalars") == length
            assert rows_of(found, f"{p}/tactile/{s}", "SeriesLines:names") == 1
        for s in ("progress/target", "progress/pred", "advantage"):
            assert rows_of(found, f"{p}/{s}", "Scalars:scalars") == length
        assert rows_of(found, f"{p}/info", "TextDocument:text") == 1
    # Anchors are markers on the episodes that have them; failed episodes mark their onset.
    assert rows_of(found, "/episode_3/progress/anchors", "Scalars:scalars") == 2
    assert rows_of(found, "/episode_4/progress/anchors", "Scalars:scalars") == 1
    assert rows_of(found, "/episode_0/progress/anchors", "Scalars:scalars") == 0
    onsets = annotated.episodes_sidecar["failure_onset"].to_pylist()
    for e, onset in enumerate(onsets):
        assert rows_of(found, f"/episode_{e}/progress/failure_onset", "Scalars:scalars") == (1 if onset >= 0 else 0)


def test_one_mp4_asset_shared_by_all_episodes_and_no_images(annotated, recording):
    path, summary = recording
    found = chunks(path)
    assets = {e for e, _, comps in found if "AssetVideo:blob" in comps}
    files = {annotated.video_path("observation.images.front", e)[0] for e in range(annotated.num_episodes)}
    assert len(files) == 1 and len(assets) == 1 and summary.video_files == 1  # lerobot packs all in one mp4
    assert all(rows_of(found, a, "AssetVideo:blob") == 1 for a in assets)
    # Every episode references that asset; nothing is logged per frame as an image.
    comps = {c for _, _, cs in found for c in cs}
    assert not any(c.startswith(("Image:", "EncodedImage:")) for c in comps)
    asset = next(iter(assets))
    ref = rrd("print", "-vvv", "--entity", "/episode_2/camera/front", str(path))
    assert asset in ref
    # The file carries the mp4 itself, not a re-encoding: it is at least as big as the mp4 bytes.
    assert path.stat().st_size >= next(iter(files)).stat().st_size * 0.5


def test_video_references_start_at_each_episodes_from_timestamp(annotated, recording):
    path, _ = recording
    for e in (0, 2, 4):
        _, start, _stop = annotated.video_path("observation.images.front", e)
        rows = table(path, f"/episode_{e}/camera/front")
        rows = [r for r in rows]
        frames = [int(r[1]) for r in rows]
        ts_ns = np.array([int(r[3].strip("[]")) for r in rows])
        assert frames == list(range(annotated.lengths[e]))
        expected = (start + np.arange(annotated.lengths[e]) / annotated.fps) * 1e9
        np.testing.assert_allclose(ts_ns, expected, atol=1e6)  # within 1 ms of from_timestamp + i / fps


def test_twelve_tactile_values_per_frame_equal_the_dataset(annotated, recording):
    path, _ = recording
    e = 1
    tactile = annotated.column("observation.tactile")[annotated.episode_slice(e)].astype(np.float64)
    got = []
    for s in ("left/force", "left/torque", "right/force", "right/torque"):
        rows = [r for r in table(path, f"/episode_{e}/tactile/{s}")]
        assert [int(r[1]) for r in rows] == list(range(annotated.lengths[e]))
        assert [r[2] for r in rows[:2]] == ["P0D", "PT0.1S"]  # the seconds timeline at 10 fps
        got.append(np.array([json.loads(r[3]) for r in rows]))
    values = np.concatenate(got, axis=1)
    assert values.shape == (annotated.lengths[e], 12)
    np.testing.assert_allclose(values, tactile, rtol=1e-6)
    names = rrd("print", "-vvv", "--entity", f"/episode_{e}/tactile/right/torque", str(path))
    assert "[right.tx, right.ty, right.tz]" in names


def test_anchor_markers_sit_at_their_frames_with_progress_pred(recording):
    path, _ = recording
    rows = [r for r in table(path, "/episode_3/progress/anchors")]
    assert [int(r[1]) for r in rows] == [6, 11]
    np.testing.assert_allclose([json.loads(r[3])[0] for r in rows], [0.30, 0.41], rtol=1e-6)
    events = rrd("print", "-vvv", "--entity", "/episode_3/events", str(path))
    assert "anchor at frame 6" in events and "t*" in events


def test_text_says_task_source_outcome(annotated, recording):
    path, _ = recording
    side = annotated.episodes_sidecar.to_pylist()
    text = text_of(path, "/episode_1/info")
    assert annotated.episode_task(1) in text
    assert f"source**: {side[1]['source']}" in text and f"outcome**: {side[1]['outcome']}" in text


def test_default_blueprint_has_the_four_force_plots_and_progress(recording):
    path, _ = recording
    text = rrd("print", "-vvv", str(path))
    assert "make_default: true" in text
    for name in ("left force [N]", "left torque [N·m]", "right force [N]", "right torque [N·m]",
                 "progress, advantage, anchors"):
        assert name in text
    assert "episode 3 · " in text  # one tab per episode, named by source and outcome


def test_episode_selection(annotated, tmp_path):
    out = tmp_path / "two.rrd"
    summary = write_recording(annotated.root, out, episodes=[4, 1])
    found = chunks(out)
    shown = {e.split("/")[1] for e, _, _ in found if e.startswith("/episode_")}
    assert shown == {"episode_4", "episode_1"} and summary.frames == int(annotated.lengths[[1, 4]].sum())


def test_an_episode_of_a_packed_mp4_gets_a_clip_that_decodes_to_the_same_frames(annotated, tmp_path):
    """One episode of a file holding five: its packets are copied into a small mp4, not re-encoded."""
    import io

    import av

    from viewer.log import episode_clip

    path, start, stop = annotated.video_path("observation.images.front", 3)
    data, lead = episode_clip(path, start, stop, annotated.fps)
    with av.open(io.BytesIO(data)) as clip:
        frames = np.stack([f.to_ndarray(format="rgb24") for f in clip.decode(video=0)])
    np.testing.assert_array_equal(frames[lead:], annotated.frames(3))  # bit-identical: the same packets
    assert len(data) < path.stat().st_size / 2

    out = tmp_path / "ep3.rrd"
    summary = write_recording(annotated.root, out, episodes=[3])
    found = chunks(out)
    assets = [e for e, _, comps in found if "AssetVideo:blob" in comps]
    assert assets == ["/videos/annotated/observation_images_front/chunk-000/file-000/episode_3"]
    assert summary.video_bytes == len(data)
    rows = table(out, "/episode_3/camera/front")
    assert [int(r[1]) for r in rows] == list(range(annotated.lengths[3]))
    ts = np.array([int(r[3].strip("[]")) for r in rows])
    np.testing.assert_allclose(np.diff(ts), 1e9 / annotated.fps, atol=1e6)


# ---- candidates -------------------------------------------------------------------------------
def test_candidates_beside_the_real_context_with_verdicts(annotated, tmp_path):
    cands = candidates_of(annotated, tmp_path / "cands")
    out = tmp_path / "cands.rrd"
    summary = write_recording(cands.root, out)  # parent found through lineage.json parents[0].path
    assert (summary.anchors, summary.candidates) == (1, 3)
    rrd("verify", str(out))
    found = chunks(out)
    root = "/anchor_3_6"
    assert rows_of(found, f"{root}/real/camera/front", "VideoFrameReference:timestamp") == annotated.lengths[3]
    assert rows_of(found, f"{root}/real/progress/anchor", "Scalars:scalars") == 1
    for j in range(3):
        p = f"{root}/candidate_{j}"
        assert rows_of(found, f"{p}/camera/front", "VideoFrameReference:timestamp") == 9
        for s in ("left/force", "left/torque", "right/force", "right/torque"):
            assert rows_of(found, f"{p}/tactile/{s}", "Scalars:scalars") == 9
        # Candidate frame 0 is the real anchor frame: its rows start at frame 6 of the parent.
        rows = [r for r in table(out, f"{p}/tactile/left/force")]
        assert [int(r[1]) for r in rows] == list(range(6, 15))
    assets = {e for e, _, comps in found if "AssetVideo:blob" in comps}
    assert len(assets) == 2  # the parent's mp4 and the candidates' mp4, each once
    rejected = text_of(out, f"{root}/candidate_1/info")
    assert "rejected" in rejected and "right.fz 41.0 > bound 20.0" in rejected and "+0.3000" in rejected
    kept = text_of(out, f"{root}/candidate_0/info")
    assert "kept" in kept and "+0.2000" in kept and "seed**: 100" in kept
    text = rrd("print", "-vvv", str(out))
    assert "✓ cand 0 g=+0.200" in text and "✗ cand 1 g=+0.300" in text  # view names mark the kept ones


def test_candidates_parent_option_and_missing_parent(annotated, tmp_path):
    cands = candidates_of(annotated, tmp_path / "orphans", lineage=False)
    with pytest.raises(TacoError, match="pass --parent DIR"):
        write_recording(cands.root, tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists()
    summary = write_recording(cands.root, tmp_path / "y.rrd", parent=annotated.root)
    assert summary.candidates == 3
    bad = candidates_of(annotated, tmp_path / "bad", anchor=(3, 500), lineage=False)
    with pytest.raises(TacoError, match="anchor_frame 500 outside parent episode 3"):
        write_recording(bad.root, tmp_path / "z.rrd", parent=annotated.root)
    assert not (tmp_path / "z.rrd").exists()


def filter_output(cands: td.Dataset, out: Path) -> td.Dataset:
    """What ``tacodata filter`` writes: the kept candidates, plus every candidate's verdict."""
    from tacodata.dataset.sidecar import rows_to_table

    side = cands.episodes_sidecar.to_pylist()
    verdicts = [{**{k: v for k, v in r.items() if k != "episode_index"}, "candidate_index": i,
                 "valid": VERDICTS[i][0], "reason": VERDICTS[i][1], "gain": VERDICTS[i][2], "kept": i == 0}
                for i, r in enumerate(side)]
    kept = [{**side[0], "episode_index": 0, "valid": True, "reason": "ok", "gain": 0.2}]
    return td.select_episodes(cands, [0], out, stage="filter", params={},
                              sidecars={"episodes": rows_to_table(kept), "verdicts": pa.Table.from_pylist(verdicts)})


def test_filter_output_and_verdicts(annotated, tmp_path):
    cands = candidates_of(annotated, tmp_path / "cands", filtered=False)
    kept = filter_output(cands, tmp_path / "kept")
    # The filter output's parent is the candidates dataset; the real context is found past it.
    summary = write_recording(kept.root, tmp_path / "kept.rrd")
    assert (summary.anchors, summary.candidates) == (1, 1)
    assert "kept" in text_of(tmp_path / "kept.rrd", "/anchor_3_6/candidate_0/info")
    assert rows_of(chunks(tmp_path / "kept.rrd"), "/anchor_3_6/real/camera/front",
                   "VideoFrameReference:timestamp") == annotated.lengths[3]
    # Every candidate with the filter's verdict: the candidates dataset plus --verdicts.
    out = tmp_path / "all.rrd"
    res = cli("view", str(cands.root), "--verdicts", str(kept.root), "--save", str(out))
    assert res.returncode == 0, res.stderr
    texts = [text_of(out, f"/anchor_3_6/candidate_{j}/info") for j in range(3)]
    assert "**verdict**: kept" in texts[0]
    assert "**verdict**: rejected" in texts[1] and "right.fz 41.0" in texts[1]
    assert "**verdict**: valid, not kept" in texts[2] and "ranked out" in texts[2]
    without = tmp_path / "plain.rrd"
    write_recording(cands.root, without)
    assert "not filtered" in text_of(without, "/anchor_3_6/candidate_1/info")
    res = cli("view", str(cands.root), "--verdicts", str(annotated.root), "--save", str(tmp_path / "bad.rrd"))
    assert res.returncode == 2 and "no meta/tacodata/verdicts.parquet" in res.stderr


# ---- the command ------------------------------------------------------------------------------
def cli(*args: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "tacodata"), *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def test_cli_saves_and_reports(annotated, tmp_path):
    out = tmp_path / "ep.rrd"
    res = cli("view", str(annotated.root), "--episode", "2", "--save", str(out))
    assert res.returncode == 0, res.stderr
    assert "1 episodes" in res.stderr and out.is_file()
    assert {e.split("/")[1] for e, _, _ in chunks(out) if e.startswith("/episode_")} == {"episode_2"}


@pytest.mark.parametrize("case", ["no-episode", "exists", "suffix", "not-a-dataset", "no-display"])
def test_cli_bad_input_one_error_line(annotated, tmp_path, case):
    out = tmp_path / "out.rrd"
    args, env = ["view", str(annotated.root), "--save", str(out)], None
    if case == "no-episode":
        args += ["--episode", "7"]
    elif case == "exists":
        out.write_bytes(b"keep me")
    elif case == "suffix":
        args[-1] = str(tmp_path / "out.mp4")
    elif case == "not-a-dataset":
        args[1] = str(tmp_path)
    else:
        args, env = ["view", str(annotated.root)], {"DISPLAY": "", "WAYLAND_DISPLAY": ""}
    res = cli(*args, env=env)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.stderr
    if case == "exists":
        assert out.read_bytes() == b"keep me"
    else:
        assert not out.exists() and not list(tmp_path.glob(".*"))  # no staged leftover either


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listeners(port: int) -> set[str]:
    """Local addresses listening on ``port`` (from /proc/net/tcp{,6})."""
    found = set()
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                found.add(addr)
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc to see listening sockets")
def test_cli_web_serves_on_localhost_only(annotated):
    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen([str(BIN / "tacodata"), "view", str(annotated.root), "-e", "0", "--web",
                             "--web-port", str(web), "--grpc-port", str(grpc)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline, body = time.time() + 60, None
        while time.time() < deadline and body is None:
            try:
                body = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).read()
            except OSError:
                time.sleep(0.5)
        assert body and b"<html" in body.lower()
        assert _listeners(web) == {"0100007F"} and _listeners(grpc) == {"0100007F"}  # 127.0.0.1, nothing else
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_two_cameras_no_stage_columns(tmp_path):
    """A plain dataset (no progress, anchors or labels) with two cameras: both videos, no progress plot."""
    feats = synthetic.features(32)
    feats["observation.images.wrist"] = dict(feats[synthetic.CAMERA])
    eps = []
    for cols, task, side in synthetic.episodes(1, 1, length=12, size=32, seed=3):
        cols["observation.images.wrist"] = cols[synthetic.CAMERA][:, ::-1].copy()
        eps.append(td.Episode(cols, task, {**side, "failure_onset": -1}))
    ds = td.append_episodes(None, eps, tmp_path / "two", stage="test", params={}, fps=10, features=feats)
    out = tmp_path / "two.rrd"
    summary = write_recording(ds.root, out)
    found = chunks(out)
    for e in range(2):
        for cam in ("front", "wrist"):
            assert rows_of(found, f"/episode_{e}/camera/{cam}", "VideoFrameReference:timestamp") == 12
        assert not any(ent.startswith(f"/episode_{e}/progress") for ent, _, _ in found)
    assert summary.video_files == 2  # one mp4 per camera, each logged once
    text = rrd("print", "-vvv", str(out))
    assert "progress, advantage, anchors" not in text and "episode 1 · rollout" in text


def test_missing_mp4_is_a_clear_error(annotated, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(annotated.root, copy)
    mp4 = td.open(copy).video_path("observation.images.front", 0)[0]
    mp4.unlink()
    with pytest.raises(TacoError, match="video file missing"):
        write_recording(copy, tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists() and not list(tmp_path.glob(".x.rrd*"))  # no staged leftover
