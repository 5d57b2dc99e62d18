"""The IDVM's dinov2 backbone: a tiny random-weight ``Dinov2WithRegistersModel`` (2 layers, 4 registers)
saved with ``save_pretrained`` and loaded from its directory as real DINOv2 weights would be (the real
ones cannot be downloaded here). Frozen by default; ``tune_blocks`` fine-tunes its last blocks.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")

from tacodata.errors import TacoError  # noqa: E402
from tacodata.models.idvm import IDVM, IDVMConfig, load_checkpoint, loss_fn, save_checkpoint  # noqa: E402

SIZE = 28  # two 14-px patches a side


def save_tiny_dinov2(path, layers: int = 2, registers: int = 4):
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    cfg = Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=layers, num_attention_heads=2,
                                    intermediate_size=64, patch_size=14, image_size=SIZE,
                                    num_register_tokens=registers)
    torch.manual_seed(0)
    Dinov2WithRegistersModel(cfg).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def dino(tmp_path_factory):
    return save_tiny_dinov2(tmp_path_factory.mktemp("dinov2") / "dinov2-with-registers-tiny")


def _cfg(dino, **kw):
    return IDVMConfig(backbone=f"dinov2:{dino}", image_size=SIZE, decoder_width=16, visual_dim=32, tactile_hidden=16,
                      tactile_dim=16, action_hidden=32, progress_hidden=16, **kw)


def test_forward_shapes_and_patch_features(dino):
    from transformers import AutoModel

    model = IDVM(_cfg(dino)).eval()
    x = torch.rand(3, 3, SIZE, SIZE)
    fmap = model.backbone(x)
    assert fmap.shape == (3, 32, 2, 2)  # hidden size, S/14 × S/14 patches
    ref = AutoModel.from_pretrained(dino, local_files_only=True).eval()(pixel_values=x).last_hidden_state
    assert ref.shape[1] == 1 + 4 + 4  # CLS, 4 registers, 4 patches: the backbone keeps only the patches
    torch.testing.assert_close(fmap.flatten(2).transpose(1, 2), ref[:, 5:])
    actions, progress = model(x, torch.randn(3, 12))
    assert actions.shape == (3, 7) and progress.shape == (3,)


def test_two_frames_run_the_backbone_on_each_and_stack_the_difference(dino):
    """frames = 2 with DINOv2: each frame through the backbone alone, the decoder reads
    [f(I_t); f(I_t+1) − f(I_t)]; a pair of equal frames has a zero second half."""
    model = IDVM(_cfg(dino, frames=2)).eval()
    assert model.decoder.reduce[0].in_channels == 2 * 32 and model.tactile[0].in_features == 24
    x, y = torch.rand(2, 3, SIZE, SIZE), torch.rand(2, 3, SIZE, SIZE)
    with torch.no_grad():
        same = model._visual(torch.cat([x, x], 1))
        moved = model._visual(torch.cat([x, y], 1))
        torch.testing.assert_close(same[:, :32], model.backbone(x))
        assert same[:, 32:].abs().max() == 0 and moved[:, 32:].abs().max() > 0
        a, p = model(torch.cat([x, y], 1), torch.randn(2, 24))
    assert a.shape == (2, 7) and p.shape == (2,)


def test_frozen_by_default_and_last_blocks_fine_tune(dino):
    frozen = IDVM(_cfg(dino))
    assert not any(k.startswith("backbone.") for k in frozen.state_dict())  # not copied into checkpoints
    assert not any(n.startswith("backbone.") for n, p in frozen.named_parameters())
    tuned = IDVM(_cfg(dino, tune_blocks=1))
    names = [n for n, p in tuned.named_parameters() if n.startswith("backbone.") and p.requires_grad]
    assert names and all(n.startswith(("backbone.tuned.0.", "backbone.norm.")) for n in names)
    a, p = tuned(torch.rand(2, 3, SIZE, SIZE), torch.randn(2, 12))
    (a.sum() + p.sum()).backward()
    assert tuned.backbone.tuned[0].mlp.fc1.weight.grad.abs().sum() > 0
    frozen_layer = tuned.backbone._frozen_layers[0]
    assert all(q.grad is None and not q.requires_grad for q in frozen_layer.parameters())
    with pytest.raises(TacoError, match="only 2 blocks"):
        IDVM(_cfg(dino, tune_blocks=3))
    with pytest.raises(TacoError, match="has none"):
        IDVMConfig(backbone="cnn", tune_blocks=1).check()


@pytest.mark.parametrize("tune", [0, 1])
def test_three_training_steps_lower_the_loss(dino, tune):
    torch.manual_seed(0)
    model = IDVM(_cfg(dino, tune_blocks=tune)).train()
    images, tactile = torch.rand(8, 3, SIZE, SIZE), torch.randn(8, 12)
    actions, progress = torch.randn(8, 7), torch.rand(8)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    first = loss_fn(model, images, tactile, actions, progress)[0].item()
    for _ in range(3):
        loss, _ = loss_fn(model, images, tactile, actions, progress)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss_fn(model, images, tactile, actions, progress)[0].item() < first


def test_checkpoint_round_trip_keeps_the_fine_tuned_blocks(dino, tmp_path):
    torch.manual_seed(1)
    model = IDVM(_cfg(dino, tune_blocks=1))
    with torch.no_grad():
        model.backbone.tuned[0].mlp.fc1.weight.add_(0.5)  # as training would move it off the base weights
    path = save_checkpoint(model, tmp_path / "idvm")
    loaded, doc = load_checkpoint(path)
    assert doc["config"]["backbone"] == f"dinov2:{dino}" and doc["config"]["tune_blocks"] == 1
    x, tac = torch.rand(4, 3, SIZE, SIZE), torch.randn(4, 12)
    model.eval()
    with torch.no_grad():
        for got, want in zip(loaded(x, tac), model(x, tac), strict=True):
            torch.testing.assert_close(got, want)
    base = IDVM(_cfg(dino, tune_blocks=1)).backbone.tuned[0].mlp.fc1.weight
    assert not torch.equal(loaded.backbone.tuned[0].mlp.fc1.weight, base)  # the tuned block, not the base's
    # a frozen-backbone checkpoint holds no DINOv2 weights and still reloads from the recorded path
    frozen = save_checkpoint(IDVM(_cfg(dino)), tmp_path / "frozen")
    m, _ = load_checkpoint(frozen)
    assert m.backbone.tuned is None


def test_missing_weights_are_one_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(TacoError, match="no DINOv2 weights"):
        IDVM(IDVMConfig(backbone=f"dinov2:{tmp_path / 'empty'}", image_size=SIZE))
    from transformers import BertConfig, BertModel

    BertModel(BertConfig(hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                         intermediate_size=16)).save_pretrained(tmp_path / "bert")
    with pytest.raises(TacoError, match="not a DINOv2 model"):
        IDVM(IDVMConfig(backbone=f"dinov2:{tmp_path / 'bert'}", image_size=SIZE))


def test_idvm_backend_trains_and_labels_with_dinov2(dino, tmp_path):
    """`tacodata idvm train --backbone dinov2:PATH` path: train, then the idvm backend predicts."""
    from tacodata.backends import EpisodeInput, resolve
    from tacodata.models.train import TrainOptions, train
    from tacodata.sim import generate
    from tacodata.stages.annotate import annotate

    raw = generate("wipe_whiteboard", tmp_path / "sim", demos=1, rollouts=2, seed=3, size=32, length=20,
                   progress=False, workers=1)
    ann = annotate(raw, out=tmp_path / "ann", subtasks=2)
    train(ann, tmp_path / "idvm", TrainOptions(steps=4, batch_size=8, image_size=SIZE, backbone=f"dinov2:{dino}",
                                               val_fraction=0.0))
    model = resolve(f"idvm:{tmp_path / 'idvm'}")
    actions, progress = model.predict(EpisodeInput(ann, 0))
    assert actions.shape == (20, 7) and progress.shape == (20,) and np.isfinite(progress).all()
