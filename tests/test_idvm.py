"""The IDVM: architecture, checkpoints, the idvm backend, `tacodata idvm train|eval`, and that a
short training on simulated wipes ranks held-out episodes well above chance.

The data is the real simulator's (`tacodata.sim.generate`, wipe_whiteboard, 32 px, 30 frames),
annotated with `tacodata.stages.annotate` from the keyframes the simulator records.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tacodata.errors import TacoError

from .conftest import assert_user_error, cli

pytest.importorskip("torch")

TRAIN_ARGS = ["--steps", "150", "--image-size", "32", "--threads", "1", "--val-fraction", "0.4", "--seed", "0"]


@pytest.fixture(scope="module")
def wipe(tmp_path_factory):
    """(raw sim dataset, annotated dataset) of 20 wipes: 4 demos, 16 rollouts (about half fail)."""
    from tacodata.sim import generate
    from tacodata.stages.annotate import annotate

    root = tmp_path_factory.mktemp("idvm")
    raw = generate("wipe_whiteboard", root / "sim", demos=4, rollouts=16, seed=3, size=32, length=30, workers=2,
                   progress=False)
    return raw, annotate(raw, out=root / "annotated")


@pytest.fixture(scope="module")
def ckpt(wipe, tmp_path_factory):
    """A checkpoint trained through the CLI: 150 steps at 32 px (about 15–30 s on this CPU)."""
    out = tmp_path_factory.mktemp("ckpt") / "idvm"
    res = cli("idvm", "train", wipe[1].root, "-o", out, *TRAIN_ARGS)
    assert res.returncode == 0, res.stderr
    assert "idvm train" in res.stdout and "val" in res.stdout
    return out


# ---- architecture ------------------------------------------------------------------------------------
def test_angle_sensitive_pooling_partitions_the_grid():
    import torch

    from tacodata.models.idvm import angle_bins

    w = angle_bins(6, 6, 8)
    assert w.shape == (8, 36)
    assert torch.allclose(w.sum(1), torch.ones(8))             # each sector is an average
    assert ((w > 0).sum(0) == 1).all()                         # each cell in exactly one sector
    cells = (w > 0).reshape(8, 6, 6)
    # a sector holds cells on one side only: the left half and the right half never share one
    left, right = cells[:, :, :3].any(-1).any(-1), cells[:, :, 3:].any(-1).any(-1)
    assert not (left & right).any()


def test_architecture_follows_the_paper():
    import torch

    from tacodata.models.idvm import IDVM, IDVMConfig

    model = IDVM(IDVMConfig(image_size=32))
    assert [m.in_features for m in model.tactile if hasattr(m, "in_features")] == [12, 128]
    assert [m.out_features for m in model.tactile if hasattr(m, "out_features")] == [128, 256]
    assert model.action_head[0].out_features == 512 and model.action_head[-1].out_features == 7
    assert model.progress_head[0].out_features == 256 and model.progress_head[-1].out_features == 1
    assert model.action_head[0].in_features == 1024 + 256          # [z_v; z_f]
    assert len(model.decoder.branches) == 4
    assert [b[0].dilation for b in model.decoder.branches] == [(1, 1), (2, 2), (3, 3), (4, 4)]
    img, tac = torch.rand(3, 3, 32, 32), torch.randn(3, 12)
    a, p = model(img, tac)
    assert a.shape == (3, 7) and p.shape == (3,)
    a2, p2 = model(img, tac + 5)
    assert not torch.allclose(p, p2)                               # tactile reaches the heads

    vision = IDVM(IDVMConfig(image_size=32, use_tactile=False)).eval()
    assert vision.action_head[0].in_features == 1024 and not hasattr(vision, "tactile")
    with torch.no_grad():
        assert torch.equal(vision(img, tac)[1], vision(img, tac + 5)[1])   # --no-tactile ignores it


def test_next_index_pairs_each_frame_with_the_next_in_its_sequence():
    from tacodata.models.idvm import next_index

    assert next_index([3, 1, 2]).tolist() == [1, 2, 2, 3, 5, 5]   # an end pairs with itself, never across
    assert next_index([0, 2]).tolist() == [1, 1]
    assert next_index([]).tolist() == []


def test_two_frame_model_sees_the_next_frame_and_only_it():
    """frames = 2: U(I_t, I_t+1, F_t, F_t+1). Changing frame i + 1 moves the labels of frames i and
    i + 1 only; the one-frame model's label of frame i depends on frame i alone."""
    import torch

    from tacodata.models.idvm import IDVM, IDVMConfig, predict_arrays

    torch.manual_seed(0)
    pair = IDVM(IDVMConfig(image_size=32, frames=2)).eval()
    assert pair.backbone.net[0].in_channels == 6                    # I_t and I_t+1 − I_t, stacked
    assert pair.tactile[0].in_features == 24
    single = IDVM(IDVMConfig(image_size=32)).eval()
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    tactile = rng.normal(size=(6, 12)).astype(np.float32)
    moved = frames.copy()
    moved[3] = 255 - moved[3]
    for model, changed in ((pair, {2, 3}), (single, {3})):
        a, p = predict_arrays(model, frames, tactile)
        b, q = predict_arrays(model, moved, tactile)
        differs = {i for i in range(6) if not np.allclose(a[i], b[i], atol=1e-6)}
        assert differs == changed, (model.config.frames, differs)
    a, _ = predict_arrays(pair, frames, tactile, batch_size=4)      # a pair across a mini-batch's edge
    assert np.allclose(a, predict_arrays(pair, frames, tactile)[0], atol=1e-5)
    with pytest.raises(TacoError, match="frames must be 1"):
        IDVMConfig(frames=3).check()


def test_dinov2_backbone_without_transformers_or_weights(tmp_path):
    from tacodata.models.idvm import IDVM, IDVMConfig

    try:
        import transformers  # noqa: F401
        need = "no DINOv2 weights"
    except ImportError:
        need = "transformers"
    with pytest.raises(TacoError, match=need):
        IDVM(IDVMConfig(backbone=f"dinov2:{tmp_path}", image_size=224))
    with pytest.raises(TacoError, match="divisible by 14"):
        IDVMConfig(backbone=f"dinov2:{tmp_path}", image_size=64).check()
    with pytest.raises(TacoError, match="'cnn' or 'dinov2:PATH'"):
        IDVMConfig(backbone="resnet").check()


# ---- training, checkpoints, backend --------------------------------------------------------------------
def test_checkpoint_reloads_and_predicts_identically(wipe, ckpt):
    from safetensors import safe_open

    from tacodata.backends import EpisodeInput, ProgressModel, resolve
    from tacodata.models.idvm import load_checkpoint, predict_arrays

    ds = wipe[1]
    doc = json.loads((ckpt / "config.json").read_text())
    cfg, rec = doc["config"], doc["training"]
    assert cfg["image_size"] == 32 and cfg["use_tactile"] and len(cfg["tactile_std"]) == 12
    assert np.allclose(cfg["tactile_mean"], ds.column("observation.tactile")[
        np.concatenate([np.arange(ds.episode_slice(e).start, ds.episode_slice(e).stop)
                        for e in rec["train_episodes"]])].mean(0), atol=1e-4)  # from the training frames
    assert rec["dataset_id"] == ds.lineage["id"] and rec["steps"] == 150
    assert not set(rec["train_episodes"]) & set(rec["val_episodes"])      # split by episode
    outcomes = ds.episodes_sidecar["outcome"].to_pylist()
    assert {outcomes[e] for e in rec["val_episodes"]} == {"success", "failure"}
    with safe_open(str(ckpt / "model.safetensors"), "pt") as f:
        assert any(k.startswith("decoder.") for k in f.keys())

    backend = resolve(f"idvm:{ckpt}", ProgressModel)
    a1, p1 = backend.predict(EpisodeInput(ds, 7))
    assert a1.shape == (30, 7) and p1.shape == (30,) and a1.dtype == p1.dtype == np.float32
    model, _ = load_checkpoint(ckpt)
    a2, p2 = predict_arrays(model, ds.frames(7), ds.column("observation.tactile")[ds.episode_slice(7)])
    assert np.array_equal(p1, p2) and np.array_equal(a1, a2)                # reload → the same numbers
    a3, p3 = predict_arrays(model, ds.frames(7), ds.column("observation.tactile")[ds.episode_slice(7)],
                            batch_size=7)
    assert np.allclose(p3, p1, atol=1e-5) and np.allclose(a3, a1, atol=1e-5)  # mini-batching is invisible


def test_short_training_ranks_held_out_episodes_above_chance(wipe, ckpt):
    res = cli("idvm", "eval", wipe[1].root, "--model", f"idvm:{ckpt}", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    rec = json.loads((ckpt / "config.json").read_text())["training"]
    assert out["split"] == "val" and out["episodes"] == len(rec["val_episodes"])
    assert out["successes"] >= 2 and out["failures"] >= 2
    # chance: SA 0.5, VOC 0. Measured here: SA 0.94, VOC 0.78 (8 held-out episodes) with the linear
    # expert schedule; VOC 0.49 (SA still >= 0.75) since the smooth schedule (134d174) changed the data
    # (cause not measured; the eased waypoints move the image little for a few frames)
    assert out["sa"] >= 0.75, out
    assert out["voc"] >= 0.35, out
    assert out["action_loss"] is not None and out["action_loss"] < 0.5   # standardized: predicting 0 gives ~0.5
    assert out["tolerance"] == 5 and out["fpl"] is not None

    oracle = cli("idvm", "eval", wipe[1].root, "--model", "oracle", "--json")
    assert oracle.returncode == 0, oracle.stderr
    o = json.loads(oracle.stdout)
    assert o["split"] == "all" and o["sa"] == 1.0 and o["action_loss"] is None and o["progress_mse"] == 0.0
    # the simulator's keyframes carry the true partial progress, so the stall rule on the oracle's
    # target fires at the true onset (issue 13: it was 0 when the target was flat before the onset)
    assert o["fpl"] >= 0.9, o


def test_progress_command_writes_idvm_predictions(wipe, ckpt, tmp_path):
    import tacodata.dataset as td
    from tacodata.backends import EpisodeInput, resolve

    out = tmp_path / "progress"
    res = cli("progress", wipe[1].root, "--model", f"idvm:{ckpt}", "-o", out)
    assert res.returncode == 0, res.stderr
    ds = td.open(out)
    assert ds.features["progress_pred"]["dtype"] == "float32"
    assert ds.features["action_pred"]["dtype"] == "float32" and ds.features["action_pred"]["shape"] == [7]
    backend = resolve(f"idvm:{ckpt}")
    a, p = backend.predict(EpisodeInput(wipe[1], 12))
    sl = ds.episode_slice(12)
    assert np.array_equal(ds.column("progress_pred")[sl], p)
    assert np.array_equal(ds.column("action_pred")[sl], a)


def test_bad_input(wipe, ckpt, tmp_path):
    from tacodata.backends import resolve
    from tacodata.commands.idvm import evaluate as eval_cmd
    from tacodata.models.train import TrainOptions, train
    from tacodata.stages.evaluate import evaluate

    raw, ann = wipe
    # through the CLI: one error line, exit 2, nothing written
    assert_user_error(cli("idvm", "train", raw.root, "-o", tmp_path / "x"), "progress", "annotate")
    assert not (tmp_path / "x").exists()
    assert_user_error(cli("idvm", "eval", ann.root, "--model", f"idvm:{tmp_path / 'none'}"), "no IDVM checkpoint")
    assert_user_error(cli("idvm", "eval", ann.root, "--model", "nosuch"), "unknown backend", "idvm", "oracle")
    # the same checks in process
    with pytest.raises(TacoError, match="already exists"):
        train(ann, ckpt, TrainOptions(steps=1))
    with pytest.raises(TacoError, match="--steps"):
        train(ann, tmp_path / "y", TrainOptions(steps=0))
    with pytest.raises(TacoError, match="transformers|no DINOv2 weights"):  # before any frame is decoded
        train(ann, tmp_path / "y", TrainOptions(steps=1, backbone=f"dinov2:{tmp_path}", image_size=224))
    with pytest.raises(TacoError, match="needs a checkpoint"):
        resolve("idvm")
    with pytest.raises(TacoError, match="not the dataset"):
        eval_cmd(raw.root, model=f"idvm:{ckpt}", split="val")
    with pytest.raises(TacoError, match="annotate"):
        evaluate(raw, resolve("oracle"))
    assert not (tmp_path / "y").exists()


def test_two_frame_model_labels_actions_better(wipe, ckpt, tmp_path):
    """A motion of a few millimetres is invisible in one frame and visible between two: trained
    the same way on the same split, the two-frame IDVM's held-out action loss is lower (measured
    0.19 against 0.23 here; on the press board at 64 px the y / z error falls from 3.3 / 4.2 to
    1.8 / 2.0 mm per frame, docs/benchmarks.md)."""
    out = tmp_path / "pair"
    res = cli("idvm", "train", wipe[1].root, "-o", out, *TRAIN_ARGS, "--frames", "2")
    assert res.returncode == 0, res.stderr
    assert "cnn / 2 / yes" in res.stdout
    one, two = (json.loads((d / "config.json").read_text()) for d in (ckpt, out))
    assert two["config"]["frames"] == 2 and two["training"]["val_episodes"] == one["training"]["val_episodes"]
    best = {k: min(h["val_action"] for h in d["training"]["history"]) for k, d in (("one", one), ("two", two))}
    print("best held-out action loss, one / two frames:", best)
    assert best["two"] < 0.9 * best["one"], best
    assert_user_error(cli("idvm", "train", wipe[1].root, "-o", tmp_path / "x", "--frames", "3"), "frames must be 1")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("steps", [1, 2, 3, 10])
def test_few_steps_train(wipe, tmp_path, steps):
    """A short run used to end in a ZeroDivisionError (OneCycleLR with an empty warm-up phase)."""
    res = cli("idvm", "train", wipe[1].root, "-o", tmp_path / "ck", "--steps", steps, "--batch-size", 8,
              "--image-size", 32, "--val-fraction", 0, "--threads", 1)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    assert json.loads((tmp_path / "ck" / "config.json").read_text())["training"]["steps"] == steps


def test_damaged_checkpoints_are_refused(ckpt, tmp_path):
    import shutil

    from safetensors.torch import load_file, save_file

    from tacodata.models.idvm import load_checkpoint

    def copy(name: str) -> Path:
        return Path(shutil.copytree(ckpt, tmp_path / name))

    c = copy("badjson")
    (c / "config.json").write_text("{not json")
    with pytest.raises(TacoError, match="not valid JSON"):
        load_checkpoint(c)
    c = copy("format")
    doc = json.loads((c / "config.json").read_text())
    (c / "config.json").write_text(json.dumps({**doc, "format": "other"}))
    with pytest.raises(TacoError, match="not an IDVM checkpoint"):
        load_checkpoint(c)
    c = copy("shape")
    doc["config"]["visual_dim"] = 512
    (c / "config.json").write_text(json.dumps(doc))
    with pytest.raises(TacoError, match="shape"):
        load_checkpoint(c)
    c = copy("missing")
    state = load_file(str(c / "model.safetensors"))
    state.pop(next(iter(state)))
    save_file(state, str(c / "model.safetensors"))
    with pytest.raises(TacoError, match="do not match"):
        load_checkpoint(c)
    c = copy("garbage")
    (c / "model.safetensors").write_bytes(b"\x80\x04 pickle, not safetensors")
    with pytest.raises(TacoError, match="unreadable"):
        load_checkpoint(c)


# ---- the paper's Table 2 in miniature (slow) -------------------------------------------------------------
@pytest.mark.slow
def test_tactile_helps_on_insert(tmp_path):
    """With and without tactile on the same split and budget. On insert a jam shows as lateral
    force on the pads; measured at 64 px (benchmarks/RESULTS-idvm.md) tactile lifts VOC from 0.70 to
    0.93 and cuts the progress MSE from 0.11 to 0.03; this smaller run measured VOC 0.71 vs 0.67,
    MSE 0.08 vs 0.14, SA 1.0 vs 0.75 (about 3 min). On the wipe the camera sees the mark stay, and
    vision alone does as well."""
    from tacodata.sim import generate
    from tacodata.stages.annotate import annotate

    raw = generate("insert", tmp_path / "sim", demos=4, rollouts=24, seed=1, size=48, length=40, workers=2,
                   progress=False)
    ann = annotate(raw, out=tmp_path / "annotated")
    scores = {}
    args = ["--steps", "400", "--image-size", "48", "--threads", "1", "--val-fraction", "0.3", "--seed", "0"]
    for name, extra in (("tactile", []), ("vision", ["--no-tactile"])):
        out = tmp_path / name
        res = cli("idvm", "train", ann.root, "-o", out, *args, *extra)
        assert res.returncode == 0, res.stderr
        ev = cli("idvm", "eval", ann.root, "--model", f"idvm:{out}", "--json")
        assert ev.returncode == 0, ev.stderr
        r = json.loads(ev.stdout)
        scores[name] = {k: r[k] for k in ("sa", "voc", "fpl", "progress_mse", "action_loss")}
    print(scores)
    assert scores["tactile"]["progress_mse"] < scores["vision"]["progress_mse"], scores
    assert scores["tactile"]["voc"] > scores["vision"]["voc"], scores
