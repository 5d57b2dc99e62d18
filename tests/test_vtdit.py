"""The vtdit generator: token shapes, RoPE positions, first-frame anchoring, training, checkpoints.

The training data are real simulated wipe_whiteboard demonstrations (MuJoCo, `tacodata.sim.generate`),
decoded from their AV1 videos; the model is a tiny configuration of the same code so that a few
dozen CPU steps show the flow-matching loss falling.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tacodata.backends import Anchor, Generator, resolve
from tacodata.backends.vtdit import VTDiTGenerator
from tacodata.errors import TacoError
from tacodata.models.vtdit import (
    VTDiT,
    VTDiTConfig,
    apply_rope,
    latent_frames,
    load_checkpoint,
    rope_angles,
    rope_split,
    tactile_positions,
)
from tacodata.models.vtdit_train import TrainOptions, train

from .conftest import cli

TINY = dict(image_size=16, horizon=8, ae_channels=(8, 16), latent_channels=4, dim=64, depth=2, heads=4,
            tactile_hidden=32, task_buckets=64, sample_steps=8)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Two contended cores: one torch thread is several times faster than two here."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ---- shapes and positions ----------------------------------------------------------------------
@pytest.mark.parametrize("num,f", [(1, 1), (5, 2), (9, 3), (17, 5), (49, 13)])
def test_latent_frames_first_alone_then_groups_of_four(num, f):
    assert latent_frames(num) == f == 1 + (num - 1) // 4


@pytest.mark.parametrize("num", [0, 2, 4, 8, 48])
def test_latent_frames_refuses_lengths_that_are_not_1_plus_4k(num):
    with pytest.raises(TacoError, match="1 \\+ 4k"):
        latent_frames(num)


def test_autoencoder_and_token_shapes():
    cfg = VTDiTConfig(**TINY)
    model = VTDiT(cfg)
    frames = torch.rand(2, 9, 3, 16, 16)
    z = model.ae.encode(frames)
    assert z.shape == (2, cfg.latent_channels, 3, 4, 4)  # f = 3, 16 px / 2^2
    assert model.ae.decode(z).shape == frames.shape
    # the first latent frame sees only the first frame; group j sees only frames 4j-3..4j
    changed = frames.clone()
    changed[:, 5:] = torch.rand(2, 4, 3, 16, 16)
    z2 = model.ae.encode(changed)
    assert torch.equal(z2[:, :, :2], z[:, :, :2]) and not torch.allclose(z2[:, :, 2], z[:, :, 2])
    tokens = model.dit.patchify(z)
    assert tokens.shape == (2, 3 * (4 // cfg.patch) ** 2, cfg.latent_channels * cfg.patch ** 2)
    assert torch.equal(model.dit.unpatchify(tokens, 3), z)
    angles = rope_angles(9, 4 // cfg.patch, cfg.head_dim)
    assert angles.shape == (tokens.shape[1] + 9, cfg.head_dim // 2)  # one sequence [X^v; X^f]
    uv, uf = model.dit(z, torch.randn(2, 9, 12), torch.rand(2), model.dit.condition(torch.rand(2), ["a", "b"]))
    assert uv.shape == z.shape and uf.shape == (2, 9, 12)


@given(st.integers(1, 200))
def test_tactile_rope_positions_are_ceil_i_over_4(num):
    assert tactile_positions(num).tolist() == [math.ceil(i / 4) for i in range(num)]


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([1, 5, 9, 13]), st.integers(1, 4), st.sampled_from([8, 16, 24, 32]), st.integers(0, 2 ** 31))
def test_rope_is_norm_preserving_and_identity_on_tactile_spatial_axes(num, grid, head_dim, seed):
    g = torch.Generator().manual_seed(seed)
    angles = rope_angles(num, grid, head_dim)
    nv = latent_frames(num) * grid * grid
    x = torch.randn(3, angles.shape[0], head_dim, generator=g, dtype=torch.float64)
    y = apply_rope(x, angles)
    assert torch.allclose(y.norm(dim=-1), x.norm(dim=-1), rtol=1e-10)
    dt, _, _ = rope_split(head_dim)
    # tactile tokens: spatial channel groups untouched (1 + 0j), time group rotated like video frame ρ(i)
    assert torch.equal(y[:, nv:, dt:], x[:, nv:, dt:])
    rho = tactile_positions(num)
    video_t0 = [int(r) * grid * grid for r in rho]  # video token (ρ(i), 0, 0)
    assert torch.allclose(angles[nv:, : dt // 2], angles[video_t0, : dt // 2])
    if num > 1:  # a later tactile token really is rotated in time
        assert not torch.allclose(y[:, nv + 1:, :dt], x[:, nv + 1:, :dt])
    if grid > 1:  # video tokens off the origin are rotated in space
        assert angles[1, dt // 2:].abs().sum() > 0


def test_rope_scores_depend_on_the_temporal_offset_only():
    angles = rope_angles(9, 1, 16)  # f = 3 latent frames of one token, then 9 tactile tokens
    q, k = torch.randn(16, dtype=torch.float64), torch.randn(16, dtype=torch.float64)
    qr, kr = apply_rope(q.expand(12, 16), angles), apply_rope(k.expand(12, 16), angles)
    # video frame 2 vs tactile token 4 (ρ = 1) scores as video frame 1 vs tactile token 0 (ρ = 0)
    assert torch.allclose(qr[2] @ kr[3 + 4], qr[1] @ kr[3 + 0])
    assert not torch.allclose(qr[2] @ kr[3 + 4], qr[2] @ kr[3 + 0])


def test_config_refuses_bad_sizes():
    with pytest.raises(TacoError, match="horizon must be a positive multiple of 4"):
        VTDiTConfig(horizon=6)
    with pytest.raises(TacoError, match="image_size 30"):
        VTDiTConfig(image_size=30)
    with pytest.raises(TacoError, match="unknown vtdit config keys"):
        VTDiTConfig.from_dict({"dims": 3})


# ---- training on simulated demonstrations -------------------------------------------------------
@pytest.fixture(scope="module")
def sim_demos(tmp_path_factory):
    from tacodata.sim import generate

    return generate("wipe_whiteboard", tmp_path_factory.mktemp("vtsim") / "ds", demos=3, rollouts=0, seed=0,
                    size=32, workers=1, progress=False)


@pytest.fixture(scope="module")
def trained(sim_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("vtck") / "ckpt"
    path, record, model = train(sim_demos, out, VTDiTConfig(**TINY),
                                TrainOptions(steps=60, ae_steps=40, batch_size=8, lr=2e-3, val_fraction=0.34))
    return path, record, model


def _anchor(ds, ep=0, frame=3):
    image = ds.frames(ep)[frame]
    tac = ds.column("observation.tactile")[ds.episode_slice(ep)][frame].astype(np.float32)
    return Anchor(episode=ep, frame=frame, task=ds.episode_task(ep), image=image, tactile=tac)


def test_flow_matching_loss_falls(trained):
    _, record, _ = trained
    first, last = record["loss_first_last"]
    assert last < 0.75 * first, (first, last)
    ae_first, ae_last = record["ae_loss_first_last"]
    assert ae_last < 0.7 * ae_first
    assert record["train_windows"] > 0 and len(record["val_episodes"]) == 1
    held = record["heldout"]
    assert held["windows"] > 0 and np.isfinite(held["nrmse"]) and np.isfinite(held["nrmse_hold_f0"])


def test_samples_keep_the_anchor_exactly(trained, sim_demos):
    path, _, _ = trained
    gen = resolve(f"vtdit:{path}", Generator)
    assert gen.name == "vtdit"
    anchor = _anchor(sim_demos)
    segs = gen.sample(anchor, [0, 1, 2], horizon=8)
    assert len(segs) == 3
    for seg in segs:
        assert seg.frames.shape == (9, 32, 32, 3) and seg.frames.dtype == np.uint8
        assert seg.tactile.shape == (9, 12) and seg.tactile.dtype == np.float32
        assert seg.state is None
        assert np.array_equal(seg.frames[0], anchor.image)
        assert np.array_equal(seg.tactile[0], anchor.tactile)
    # the model itself kept F_0 unnoised through the flow (not only the backend's copy of it)
    model = gen.model
    img = torch.as_tensor(anchor.image[::2, ::2].copy()).permute(2, 0, 1).float() / 255
    _, tac = model.sample(img, torch.as_tensor(anchor.tactile), anchor.task, [5], 9)
    assert torch.allclose(tac[0, 0], torch.as_tensor(anchor.tactile), atol=1e-4)


def test_same_seed_same_sample_different_seeds_differ(trained, sim_demos):
    path, _, _ = trained
    gen = VTDiTGenerator(str(path))
    anchor = _anchor(sim_demos, ep=1, frame=10)
    a = gen.sample(anchor, [7, 8], horizon=8)
    b = gen.sample(anchor, [7, 8], horizon=8)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.frames, y.frames) and np.array_equal(x.tactile, y.tactile)
    assert not np.array_equal(a[0].tactile, a[1].tactile)
    assert not np.array_equal(a[0].frames[1:], a[1].frames[1:])
    anchor.task = "open the drawer"  # the instruction conditions the flow
    other = gen.sample(anchor, [7], horizon=8)[0]
    assert not np.allclose(other.tactile, a[0].tactile, atol=1e-3)
    # a seed's candidate does not depend on its batch-mates
    alone = gen.sample(_anchor(sim_demos, ep=1, frame=10), [8], horizon=8)[0]
    np.testing.assert_allclose(alone.tactile, a[1].tactile, atol=1e-4)
    assert np.abs(alone.frames.astype(int) - a[1].frames).max() <= 1


def test_checkpoint_reloads_and_samples_identically(trained, sim_demos):
    path, _, model = trained
    again, doc = load_checkpoint(path)
    assert doc["format"] == "tacodata-vtdit" and doc["config"]["dim"] == TINY["dim"]
    ref, new = model.state_dict(), again.state_dict()
    assert ref.keys() == new.keys() and all(torch.equal(ref[k], new[k]) for k in ref)
    anchor = _anchor(sim_demos)
    img = torch.as_tensor(anchor.image[::2, ::2].copy()).permute(2, 0, 1).float() / 255
    out1 = model.sample(img, torch.as_tensor(anchor.tactile), anchor.task, [3, 4], 9)
    out2 = again.sample(img, torch.as_tensor(anchor.tactile), anchor.task, [3, 4], 9)
    assert all(torch.equal(x, y) for x, y in zip(out1, out2, strict=True))
    assert not (path / "config.json").read_text().count("pickle")


def test_other_horizons_and_anchor_sizes(trained, sim_demos):
    path, _, _ = trained
    gen = VTDiTGenerator(str(path))
    anchor = _anchor(sim_demos)
    import cv2

    anchor.image = cv2.resize(anchor.image, (48, 40))
    segs = gen.sample(anchor, [0], horizon=6)  # sampled at 8, cut to 6
    assert segs[0].frames.shape == (7, 40, 48, 3) and segs[0].tactile.shape == (7, 12)
    assert np.array_equal(segs[0].frames[0], anchor.image)
    assert gen.sample(anchor, [], horizon=8) == []
    with pytest.warns(UserWarning, match="longer than the 8 frames"):
        assert gen.sample(anchor, [0], horizon=12)[0].frames.shape == (13, 40, 48, 3)


def test_bad_generator_input(trained, sim_demos, tmp_path):
    path, _, _ = trained
    with pytest.raises(TacoError, match="a checkpoint is needed"):
        resolve("vtdit")
    with pytest.raises(TacoError, match="no vtdit checkpoint"):
        resolve(f"vtdit:{tmp_path / 'nope'}")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text(json.dumps({"format": "tacodata-idvm"}))
    with pytest.raises(TacoError, match="not a vtdit checkpoint"):
        load_checkpoint(tmp_path / "bad")
    gen = VTDiTGenerator(str(path))
    anchor = _anchor(sim_demos)
    anchor.tactile = np.zeros(6, np.float32)
    with pytest.raises(TacoError, match="12 finite values"):
        gen.sample(anchor, [0], 8)
    anchor = _anchor(sim_demos)
    with pytest.raises(TacoError, match="horizon must be at least 1"):
        gen.sample(anchor, [0], 0)
    with pytest.raises(TacoError, match="already exists"):
        train(sim_demos, path, VTDiTConfig(**TINY), TrainOptions(steps=1, ae_steps=0))


# ---- the CLI -----------------------------------------------------------------------------------
def _cli(*args):
    return cli("vtdit", *args, timeout=300)


def test_cli_train_writes_a_checkpoint(sim_demos, tmp_path):
    out = tmp_path / "ck"
    res = _cli("train", sim_demos.root, "-o", out, "--steps", 3, "--ae-steps", 2, "--image-size", 16, "--dim", 32,
               "--depth", 1, "--val-fraction", 0, "--threads", 1)
    assert res.returncode == 0, res.stderr
    assert "vtdit train" in res.stdout and "flow loss" in res.stdout
    doc = json.loads((out / "config.json").read_text())
    assert doc["config"]["image_size"] == 16 and doc["training"]["options"]["steps"] == 3
    assert (out / "model.safetensors").is_file()


def test_cli_train_bad_input_is_one_error_line(sim_demos, tmp_path):
    out = tmp_path / "ck"
    res = _cli("train", sim_demos.root, "-o", out, "--steps", 1, "--ae-steps", 0, "--horizon", 6)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "multiple of 4" in lines[0], res.stderr
    assert not out.exists()


@pytest.mark.parametrize("cfg,needle", [(dict(horizon=200), "no training window"),
                                        (dict(camera="observation.images.side"), "not in the dataset")])
def test_train_bad_input(sim_demos, tmp_path, cfg, needle):
    out = tmp_path / "ck"
    with pytest.raises(TacoError, match=needle):
        train(sim_demos, out, VTDiTConfig(**{**TINY, **cfg}), TrainOptions(steps=1, ae_steps=0))
    assert not out.exists()


def test_train_needs_demonstrations(tmp_path):
    import tacodata.synthetic as synthetic

    ds = synthetic.write(tmp_path / "roll", n_demos=0, n_rollouts=2, length=12, size=32)
    with pytest.raises(TacoError, match="no demonstration episodes"):
        train(ds, tmp_path / "ck", VTDiTConfig(**TINY), TrainOptions(steps=1, ae_steps=0))
    assert not (tmp_path / "ck").exists()


def test_cli_sample_writes_a_strip(trained, sim_demos, tmp_path):
    import cv2

    path, _, _ = trained
    out = tmp_path / "strip.png"
    res = _cli("sample", sim_demos.root, "--model", path, "--episode", 1, "--frame", 4, "--seeds", "0,1",
               "--horizon", 8, "--cell", 32, "-o", out)
    assert res.returncode == 0, res.stderr
    img = cv2.imread(str(out))
    assert img.shape == (3 * 34, 9 * 32 + 64, 3)  # real row + 2 candidates; 9 frames + the force plot
    real = sim_demos.frames(1)[4]
    first = cv2.cvtColor(img[35:67, :32], cv2.COLOR_BGR2RGB)  # candidate 1, frame 0 = the anchor
    assert np.array_equal(first[:, 2:], cv2.resize(real, (32, 32), interpolation=cv2.INTER_NEAREST)[:, 2:])
    from tacodata.commands.vtdit import sample

    with pytest.raises(TacoError, match="--frame 999"):
        sample(sim_demos.root, path, tmp_path / "x.png", frame=999)
    with pytest.raises(TacoError, match="--seeds must be"):
        sample(sim_demos.root, path, tmp_path / "x.png", seeds="1,a")
    assert not (tmp_path / "x.png").exists()
