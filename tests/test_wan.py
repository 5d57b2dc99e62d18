"""The wan generator: Wan2.2-TI2V-5B components (diffusers) with tactile tokens, LoRA and anchoring.

The 5B weights cannot be downloaded here, so a tiny random-weight diffusers directory stands in
for them: a 2-layer ``WanTransformer3DModel`` of width 24, a small Wan2.2 ``AutoencoderKLWan``
(patch 2, 16× spatial, 4× temporal), a 1-layer ``UMT5EncoderModel`` and a word-level tokenizer,
each saved with ``save_pretrained`` and loaded back with ``from_pretrained`` exactly as the real
directory is. Training data: real simulated wipe_whiteboard demonstrations (MuJoCo, AV1 video).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("diffusers")
pytest.importorskip("peft")

from tacodata.backends import Anchor, Generator, resolve  # noqa: E402
from tacodata.backends.wan import WanGenerator  # noqa: E402
from tacodata.errors import TacoError  # noqa: E402
from tacodata.models.wan import (  # noqa: E402
    WanConfig,
    build,
    latent_frames,
    load_checkpoint,
    save_checkpoint,
    save_tiny_base,
    tactile_positions,
    tactile_rotary,
)
from tacodata.models.wan_train import TrainOptions, resume_dir, train  # noqa: E402

from .conftest import assert_user_error, cli  # noqa: E402

SIZE = 64


def tiny_cfg(base, **kw) -> WanConfig:
    return WanConfig(base=str(base), height=SIZE, width=SIZE, horizon=4, lora_rank=4, lora_alpha=4.0,
                     tactile_hidden=16, max_text_len=16, sample_steps=3, flow_shift=1.0, **kw)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return save_tiny_base(tmp_path_factory.mktemp("wanbase") / "Wan2.2-TI2V-tiny")


@pytest.fixture(scope="module")
def sim_demos(tmp_path_factory):
    from tacodata.sim import generate

    return generate("wipe_whiteboard", tmp_path_factory.mktemp("wansim") / "ds", demos=2, rollouts=0, seed=0,
                    size=32, length=20, workers=1, progress=False)


@pytest.fixture(scope="module")
def ckpt(base, sim_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("wanck") / "ckpt"
    path, record, model = train(sim_demos, out, tiny_cfg(base), TrainOptions(steps=4, batch_size=2, lr=5e-3,
                                                                             save_every=0, val_fraction=0.5))
    return path, record, model


def _anchor(ds, ep=0, frame=3):
    image = ds.frames(ep)[frame]
    tac = ds.column("observation.tactile")[ds.episode_slice(ep)][frame].astype(np.float32)
    return Anchor(episode=ep, frame=frame, task=ds.episode_task(ep), image=image, tactile=tac)


# ---- shapes, positions, anchoring ---------------------------------------------------------------
def test_latent_frames_and_tactile_positions():
    assert [latent_frames(t) for t in (1, 5, 9, 49)] == [1, 2, 3, 13]
    with pytest.raises(TacoError, match="1 \\+ 4k"):
        latent_frames(8)
    assert tactile_positions(49).tolist() == [int(np.ceil(i / 4)) for i in range(49)]
    assert tactile_positions(9).tolist() == [0, 1, 1, 1, 1, 2, 2, 2, 2]


def test_forward_shapes_and_tactile_rope(base):
    model = build(tiny_cfg(base))
    tr = model.net.transformer
    frames = torch.rand(2, 9, 3, SIZE, SIZE)
    z = model.encode(frames)
    assert z.shape == (2, 8, 3, SIZE // 16, SIZE // 16)  # 4× in time (first frame alone), 16× in space
    tac = torch.randn(2, 9, 12)
    sv, sf = model._sigmas(torch.tensor([0.3, 0.8]), 3, 9)
    assert sv.shape == (2, 3 * model.tokens_per_latent_frame()) and sf.shape == (2, 9)
    assert (sv[:, :4] == 0).all() and (sf[:, 0] == 0).all() and (sf[:, 1:] > 0).all()
    vz, vf = model.net(z, tac, sv, sf, model.text_embeddings(["wipe the whiteboard", "insert peg"]))
    assert vz.shape == z.shape and vf.shape == (2, 9, 12)
    # tactile token i rotates like video latent frame ρ(i) on the time channels, identity elsewhere
    cos_v, sin_v = tr.rope(z)
    cos_f, sin_f = tactile_rotary(tr.rope, 9)
    t_dim, n0 = tr.rope.t_dim, model.tokens_per_latent_frame()
    for i, rho in enumerate(tactile_positions(9)):
        torch.testing.assert_close(cos_f[0, i, 0, :t_dim], cos_v[0, rho * n0, 0, :t_dim])
        torch.testing.assert_close(sin_f[0, i, 0, :t_dim], sin_v[0, rho * n0, 0, :t_dim])
    assert (cos_f[..., t_dim:] == 1).all() and (sin_f[..., t_dim:] == 0).all()
    assert not torch.equal(cos_f[0, 1], cos_f[0, 5])  # ρ(1) = 1, ρ(5) = 2
    # the tactile tokens take part in attention: another F changes the video velocity
    tr_heads = model.net.heads
    torch.nn.init.normal_(tr_heads.tactile_out.weight)
    vz2, vf2 = model.net(z, tac + 1, sv, sf, model.text_embeddings(["wipe the whiteboard", "insert peg"]))
    assert not torch.allclose(vz2, vz) and not torch.allclose(vf2, vf)


def test_three_training_steps_lower_the_loss_on_a_fixed_batch(base):
    torch.manual_seed(0)
    model = build(tiny_cfg(base))
    frames, tac = torch.rand(2, 9, 3, SIZE, SIZE), torch.randn(2, 9, 12)
    z = model.encode(frames)
    tasks = ["wipe the whiteboard", "insert peg"]
    params = [p for p in model.net.parameters() if p.requires_grad]
    names = {n for n, p in model.net.named_parameters() if p.requires_grad}
    assert names and all(".lora_" in n or n.startswith("heads.") for n in names)  # LoRA + tactile heads only
    opt = torch.optim.AdamW(params, lr=1e-2)

    def loss():
        return model.flow_loss(frames, tac, tasks, torch.Generator().manual_seed(7), latents=z)

    first = loss()[0].item()
    for _ in range(3):
        value, _ = loss()
        opt.zero_grad()
        value.backward()
        opt.step()
    assert loss()[0].item() < first


def test_samples_keep_the_anchor_frame_and_f0(ckpt, sim_demos):
    _, _, model = ckpt
    a = _anchor(sim_demos)
    img = torch.as_tensor(a.image).permute(2, 0, 1).float() / 255
    # the flow itself keeps F_0: the model's own tactile row 0 is F_0
    _, tac = model.sample(torch.nn.functional.interpolate(img[None], size=(SIZE, SIZE))[0],
                          torch.as_tensor(a.tactile), a.task, [1, 2], 9)
    torch.testing.assert_close(tac[:, 0], torch.as_tensor(a.tactile)[None].expand(2, -1), atol=1e-4, rtol=0)
    gen = resolve(f"wan:{ckpt[0]}", Generator)
    with pytest.warns(UserWarning, match="longer than the 4 frames"):
        segs = gen.sample(a, [3, 4, 5], 6)  # not a multiple of 4: sampled at 8, cut to 6
    assert len(segs) == 3
    for s in segs:
        assert s.frames.shape == (7, 32, 32, 3) and s.frames.dtype == np.uint8 and s.tactile.shape == (7, 12)
        np.testing.assert_array_equal(s.frames[0], a.image)
        np.testing.assert_array_equal(s.tactile[0], a.tactile)
    with pytest.warns(UserWarning):
        again = gen.sample(a, [4], 6)[0]
    np.testing.assert_allclose(again.tactile, segs[1].tactile, atol=1e-4)  # alone = in a batch
    gen.batch = 2  # seeds integrated two at a time: the same candidates
    with pytest.warns(UserWarning):
        chunked = gen.sample(a, [3, 4, 5], 6)
    for x, y in zip(chunked, segs, strict=True):
        np.testing.assert_allclose(x.tactile, y.tactile, atol=1e-4)
        assert np.abs(x.frames.astype(int) - y.frames.astype(int)).max() <= 1
    # classifier-free guidance against the empty instruction changes the candidates, not the anchor
    guided = WanGenerator(str(ckpt[0]), guidance=3.0)
    with pytest.warns(UserWarning):
        g = guided.sample(a, [3], 6)[0]
    np.testing.assert_array_equal(g.tactile[0], a.tactile)
    assert not np.allclose(g.tactile[1:], segs[0].tactile[1:], atol=1e-4)
    assert not np.array_equal(segs[0].tactile[1:], segs[1].tactile[1:])


def test_checkpoint_round_trip(ckpt, sim_demos, tmp_path):
    path, record, model = ckpt
    files = sorted(p.name for p in path.iterdir())
    assert files == ["config.json", "model.safetensors"]
    doc = json.loads((path / "config.json").read_text())
    assert doc["format"] == "tacodata-wan" and doc["config"]["base"].endswith("Wan2.2-TI2V-tiny")
    loaded, _ = load_checkpoint(path)
    a, b = model.net.trained_state(), loaded.net.trained_state()
    assert a.keys() == b.keys() and any(".lora_B" in k for k in a)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=0, rtol=0)
    assert any(a[k].abs().sum() > 0 for k in a if ".lora_B" in k)  # training moved the (zero-initialized) B
    img = torch.rand(3, SIZE, SIZE)
    f0 = torch.randn(12)
    fa, ta = model.sample(img, f0, "wipe the whiteboard", [11], 5)
    fb, tb = loaded.sample(img, f0, "wipe the whiteboard", [11], 5)
    torch.testing.assert_close(ta, tb)
    torch.testing.assert_close(fa, fb)
    assert record["heldout"]["windows"] > 0 and np.isfinite(record["heldout"]["nrmse"])
    # saving again into an existing directory is refused
    with pytest.raises(TacoError, match="already exists"):
        save_checkpoint(model, path)


def test_training_resumes_to_the_uninterrupted_result(base, sim_demos, tmp_path):
    opts = dict(steps=3, batch_size=1, lr=5e-3, save_every=1, val_fraction=0.0)
    _, _, full = train(sim_demos, tmp_path / "full", tiny_cfg(base), TrainOptions(**opts))

    def stop_after_two(step, total, parts):
        if step == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(sim_demos, tmp_path / "cut", tiny_cfg(base), TrainOptions(**opts), on_step=stop_after_two)
    assert not (tmp_path / "cut").exists() and (resume_dir(tmp_path / "cut") / "state.json").is_file()
    with pytest.raises(TacoError, match="other settings"):
        train(sim_demos, tmp_path / "cut", tiny_cfg(base), TrainOptions(**{**opts, "lr": 1e-3}))
    _, record, resumed = train(sim_demos, tmp_path / "cut", tiny_cfg(base), TrainOptions(**opts))
    assert record["resumed_from_step"] == 2 and not resume_dir(tmp_path / "cut").exists()
    a, b = full.net.trained_state(), resumed.net.trained_state()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5)


def test_bad_inputs(base, ckpt, sim_demos, tmp_path):
    with pytest.raises(TacoError, match="no such directory"):
        build(tiny_cfg(tmp_path / "nope"))
    (tmp_path / "half" / "vae").mkdir(parents=True)
    with pytest.raises(TacoError, match="missing transformer/"):
        build(tiny_cfg(tmp_path / "half"))
    with pytest.raises(TacoError, match="multiples of 32"):
        WanConfig(base=str(base), height=40)
    with pytest.raises(TacoError, match="multiple of 4"):
        WanConfig(base=str(base), horizon=6)
    with pytest.raises(TacoError, match="a checkpoint is needed"):
        resolve("wan")
    with pytest.raises(TacoError, match="no wan checkpoint"):
        resolve(f"wan:{tmp_path / 'none'}")
    with pytest.raises(TacoError, match="not a wan checkpoint"):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "config.json").write_text(json.dumps({"format": "tacodata-vtdit"}))
        resolve(f"wan:{tmp_path / 'other'}")
    with pytest.raises(TacoError, match="diffusers base directory, not a wan checkpoint"):
        resolve(f"wan:{base}")
    gen = resolve(f"wan:{ckpt[0]}")
    a = _anchor(sim_demos)
    with pytest.raises(TacoError, match="uint8"):
        gen.sample(Anchor(0, 0, "x", a.image.astype(np.float32), a.tactile), [1], 4)
    with pytest.raises(TacoError, match="12 finite"):
        gen.sample(Anchor(0, 0, "x", a.image, np.full(12, np.nan, np.float32)), [1], 4)
    with pytest.raises(TacoError, match="horizon"):
        gen.sample(a, [1], 0)
    with pytest.raises(TacoError, match="already exists"):
        train(sim_demos, ckpt[0], tiny_cfg(base), TrainOptions(steps=1))
    with pytest.raises(TacoError, match="no training window"):
        train(sim_demos, tmp_path / "long", WanConfig(**{**tiny_cfg(base).__dict__, "horizon": 40}),
              TrainOptions(steps=1, val_fraction=0.0))


def test_cli_bad_base_is_one_error_line(sim_demos, tmp_path):
    assert_user_error(cli("wan", "train", sim_demos.root, "-o", tmp_path / "ck", "--base", tmp_path / "missing",
                          timeout=300), "no such directory")
    assert not (tmp_path / "ck").exists()


def test_cli_train_writes_a_checkpoint(base, sim_demos, tmp_path):
    from typer.testing import CliRunner

    from tacodata.cli import app

    res = CliRunner().invoke(app, ["wan", "train", str(sim_demos.root), "-o", str(tmp_path / "ck"), "--base",
                                   str(base), "--horizon", "4", "--height", "32", "--width", "32", "--steps", "2",
                                   "--lora-rank", "2", "--max-text-len", "8", "--sample-steps", "2",
                                   "--val-fraction", "0"])
    assert res.exit_code == 0, res.output
    assert "wan train" in res.output and (tmp_path / "ck" / "model.safetensors").is_file()
    doc = json.loads((tmp_path / "ck" / "config.json").read_text())
    assert doc["config"]["lora_rank"] == 2 and doc["config"]["height"] == 32
    res = CliRunner().invoke(app, ["wan", "sample", str(sim_demos.root), "--model", str(tmp_path / "ck"), "-o",
                                   str(tmp_path / "strip.png"), "--frame", "2", "--seeds", "1,2", "--horizon", "4"])
    assert res.exit_code == 0, res.output
    import cv2

    strip = cv2.imread(str(tmp_path / "strip.png"))
    assert strip.shape[0] == 3 * 66 and strip.shape[1] == 5 * 64 + 128  # real + 2 rows; 5 frames + the fz plot


def test_gpu_check_refuses_without_cuda(capsys, monkeypatch):
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    import gpu_check

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the refusal, also on a CUDA host
    assert gpu_check.main([]) == 2 and "no CUDA device" in capsys.readouterr().err
    assert gpu_check.main(["--device", "cpu", "--sizes", "huge"]) == 2


@pytest.mark.slow
def test_gpu_check_dry_run_on_cpu(tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    import gpu_check

    assert gpu_check.main(["--device", "cpu", "--sizes", "tiny", "--k", "2", "--steps", "2", "--json",
                           str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())["results"][0]
    assert r["size"] == "tiny" and r["tokens"] == 3 * 4 + 9 and r["train_step_s"] > 0 and r["sample_s"] > 0


# ---- serving ------------------------------------------------------------------------------------
def test_serve_and_remote_give_the_local_candidates(ckpt, sim_demos):
    from tacodata.backends.remote import RemoteGenerator, make_server

    served = resolve(f"wan:{ckpt[0]}", Generator)  # what `tacodata serve wan:CKPT` builds
    srv = make_server(served, "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    a = _anchor(sim_demos, ep=1, frame=5)
    try:
        remote = RemoteGenerator(f"http://127.0.0.1:{srv.server_address[1]}").sample(a, [5, 9], 4)
    finally:
        srv.shutdown()
        srv.server_close()
        srv.close_generator()
    local = resolve(f"wan:{ckpt[0]}", Generator).sample(a, [5, 9], 4)
    assert len(remote) == 2
    for x, y in zip(local, remote, strict=True):
        np.testing.assert_array_equal(x.frames, y.frames)
        np.testing.assert_array_equal(x.tactile, y.tactile)


# ---- the loop's stages with the wan generator and a dinov2 IDVM ------------------------------------
@pytest.fixture(scope="module")
def anchored(tmp_path_factory):
    """Simulated wipes, annotated, labelled by an IDVM on the tiny DINOv2, anchored (1 anchor per failure)."""
    from tacodata.models.train import TrainOptions as IDVMOptions
    from tacodata.models.train import train as train_idvm
    from tacodata.sim import generate
    from tacodata.stages.anchor import anchor
    from tacodata.stages.annotate import annotate
    from tacodata.stages.progress import progress

    from .test_dinov2 import SIZE as DINO_SIZE
    from .test_dinov2 import save_tiny_dinov2

    root = tmp_path_factory.mktemp("wanpipe")
    src = generate("wipe_whiteboard", root / "sim", demos=1, rollouts=3, seed=3, size=32, length=30,
                   progress=False, workers=1)
    ann = annotate(src, out=root / "annotated", subtasks=2)
    dino = save_tiny_dinov2(root / "dinov2")
    train_idvm(ann, root / "idvm", IDVMOptions(steps=6, batch_size=16, image_size=DINO_SIZE,
                                               backbone=f"dinov2:{dino}", val_fraction=0.0))
    spec = f"idvm:{root / 'idvm'}"
    prog = progress(ann, resolve(spec), out=root / "progress", spec=spec)
    anc = anchor(prog, out=root / "anchored", window=2, eps=10.0, max_anchors=1)
    assert anc.sidecar("anchors").num_rows > 0
    return {"annotated": ann, "anchored": anc, "model": spec}


def test_imagine_filter_label_with_wan_and_dinov2_local_and_remote(anchored, ckpt, tmp_path):
    import tacodata.dataset as td
    from tacodata.backends import ProgressModel
    from tacodata.backends.remote import make_server
    from tacodata.stages.calibrate import calibrate
    from tacodata.stages.filter import filter_candidates
    from tacodata.stages.imagine import imagine
    from tacodata.stages.label import label

    anc, spec = anchored["anchored"], anchored["model"]
    labeler = resolve(spec, ProgressModel)
    gspec = f"wan:{ckpt[0]}"
    local = imagine(anc, resolve(gspec, Generator), labeler, out=tmp_path / "local", k1=2, horizon=4, seed=1,
                    generator_spec=gspec, model_spec=spec)
    srv = make_server(resolve(gspec, Generator), "127.0.0.1", 0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        url = f"remote:http://127.0.0.1:{srv.server_address[1]}"
        remote = imagine(anc, resolve(url, Generator), labeler, out=tmp_path / "remote", k1=2, horizon=4, seed=1,
                         generator_spec=url, model_spec=spec)
    finally:
        srv.shutdown()
        srv.server_close()
        srv.close_generator()
    n = 2 * anc.sidecar("anchors").num_rows
    assert local.num_episodes == remote.num_episodes == n and set(local.lengths) == {5}
    for col in ("observation.tactile", "action", "progress_pred"):
        np.testing.assert_array_equal(local.column(col), remote.column(col))
    np.testing.assert_array_equal(local.frames(1), remote.frames(1))
    # frame 0 of each candidate is its anchor's tactile reading; the rest is the generator's
    a0 = anc.sidecar("anchors").to_pylist()[0]
    row = anc.episode_slice(a0["episode_index"]).start + a0["frame_index"]
    np.testing.assert_array_equal(local.column("observation.tactile")[0], anc.column("observation.tactile")[row])
    assert not np.array_equal(local.column("observation.tactile")[1], local.column("observation.tactile")[0])

    bounds = calibrate(anchored["annotated"], margin=100.0, floor=100.0, residual_margin=100.0,
                       noise_factor=100.0)  # wide: the tiny model's forces are noise
    kept, _ = filter_candidates(local, out=tmp_path / "kept", bounds=bounds, k2=1, tau_p=-1e9)
    assert 1 <= kept.num_episodes <= n // 2  # at most K2 = 1 per anchor
    labelled = label(anc, out=tmp_path / "labelled", corrections=kept)
    assert labelled.num_episodes == anc.num_episodes + kept.num_episodes
    adv = labelled.column("advantage")
    assert np.isfinite(adv).all() and (adv[-kept.num_frames:] == 1).all()  # kept corrections are positive
    assert td.open(tmp_path / "labelled").lineage["stage"] == "label"


# ---- a paper recipe on the paper's backends --------------------------------------------------------
RECIPE = """
name: wan_dinov2_tiny
subtasks: [grasp the eraser, wipe off the mark]
iterations: 1
data:
  sim: {task: wipe_whiteboard, demos: 1, rollouts: 3, size: 32, length: 30, seed: 3}
anchor: {window: 2, eps: 10.0, max_anchors: 1}
imagine: {k1: 2, horizon: 4}
calibrate: {margin: 100.0, floor: 100.0, residual_margin: 100.0, noise_factor: 100.0}
filter: {k2: 1, tau_p: -1000000000}
backends:
  value: {type: idvm, train: {steps: 6, batch_size: 16, image_size: 28, val_fraction: 0.0, backbone: "dinov2:DINO"}}
  generator: {type: wan, checkpoint: ckpt/wan}
"""


def test_recipe_with_the_wan_generator_and_a_dinov2_value_model_runs(ckpt, tmp_path):
    """`tacodata run` on a recipe naming generator {type: wan, checkpoint} and value backbone dinov2:PATH."""
    import shutil

    import tacodata.dataset as td

    from .test_dinov2 import save_tiny_dinov2

    shutil.copytree(ckpt[0], tmp_path / "ckpt" / "wan")
    dino = save_tiny_dinov2(tmp_path / "dinov2")
    (tmp_path / "r.yaml").write_text(RECIPE.replace("DINO", str(dino)))
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    res = subprocess.run([sys.executable, "-m", "tacodata.cli", "run", str(tmp_path / "r.yaml"), "-o",
                          str(tmp_path / "out")], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    out = tmp_path / "out"
    idvm = json.loads((out / "base" / "idvm" / "config.json").read_text())
    assert idvm["config"]["backbone"] == f"dinov2:{dino}"
    it = json.loads((out / "summary.json").read_text())["iterations"][0]
    assert it["generator"] == f"wan:{tmp_path / 'ckpt' / 'wan'}"
    cands = td.open(out / "iter-1" / "candidates")
    assert cands.num_episodes == it["candidates"] == 2 * it["anchors"] > 0 and set(cands.lengths) == {5}
    assert it["kept"] >= 1 and it["train_imagined"] == it["kept"]  # wan corrections reached D_train
    assert td.open(out / "iter-1" / "kept").num_episodes == it["kept"]
