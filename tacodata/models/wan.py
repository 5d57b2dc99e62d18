"""The paper's compositional tactile world model (Section 3.2) on diffusers' Wan2.2-TI2V-5B parts.

The video side is Wan2.2-TI2V-5B as diffusers ships it, loaded from a local diffusers directory
(``model_index.json`` with ``transformer/``, ``vae/``, ``text_encoder/``, ``tokenizer/``; nothing is
downloaded):

- ``AutoencoderKLWan`` (frozen) compresses T = 1 + 4k frames to f = 1 + k latent frames (4× in
  time, causal: latent frame 0 is the first frame alone) and 16× in space; latents are standardized
  with the VAE config's ``latents_mean`` / ``latents_std``, as the Wan pipelines do;
- ``WanTransformer3DModel`` carries the sequence. Its patch embedding makes the video tokens X^v;
  each frame's 12-D reading F_t goes through a tactile MLP T_η to the transformer width: one tactile
  token per frame, X^f, joined after the video tokens. Self-attention runs over [X^v; X^f]
  (bidirectional), cross-attention reads the instruction;
- RoPE: video tokens keep Wan's 3-D rotary embedding; tactile token i gets the temporal rotation of
  latent frame ρ(i) = ⌈i/4⌉ and the identity rotation (cos 1, sin 0) on both spatial channel groups;
- anchoring: per-token timesteps, as TI2V does: the tokens of latent frame 0 (the anchor image) and
  tactile token 0 (F_0) are clean, at timestep 0, in training and in sampling, and are not in the loss;
- flow matching as Wan trains it: x_σ = (1 − σ)·x + σ·ε with one σ shared by video and tactile,
  timestep 1000·σ, the model predicts v = ε − x; L = MSE_v + λ_f·MSE_f;
- the instruction is encoded by the (frozen) UMT5 encoder, once per task: embeddings are cached;
- trained parts: LoRA adapters (peft) on the transformer's attention projections, and the tactile
  input MLP and output head in full (``tactile_out`` after Wan's own final norm and modulation).

A checkpoint (``wan:CKPT``) is a directory with ``model.safetensors`` holding only what was trained
(LoRA weights, tactile MLP and head, tactile normalization) and ``config.json`` recording the
diffusers directory it adapts; the 5B base weights are read from there, not copied.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from tacodata.errors import TacoError
from tacodata.models.timeline import config_from_dict, tactile_positions  # noqa: F401 - re-exported
from tacodata.models.timeline import latent_frames as _latent_frames

FORMAT = "tacodata-wan"
VERSION = 1
TACTILE_DIM = 12
COMPONENTS = ("transformer", "vae", "text_encoder", "tokenizer")
LORA_TARGETS = ("to_q", "to_k", "to_v", "to_out.0")


@dataclass
class WanConfig:
    """What a checkpoint needs besides the base weights; saved in its config.json."""

    base: str  # the local diffusers directory (Wan2.2-TI2V-5B-Diffusers, or a tiny one in tests)
    height: int = 480  # frames are resized to height × width (multiples of 32: 16× VAE, 2× patch)
    width: int = 640
    horizon: int = 48  # training windows have T = horizon + 1 frames; a multiple of 4
    lora_rank: int = 32
    lora_alpha: float = 32.0
    lora_targets: tuple[str, ...] = LORA_TARGETS
    tactile_hidden: int = 256  # T_η: 12 → hidden → transformer width
    lambda_f: float = 1.0
    flow_shift: float = 5.0  # σ' = s·σ / (1 + (s − 1)·σ), Wan's timestep shift (1: none)
    sample_steps: int = 30  # Euler steps when sampling
    guidance: float = 1.0  # classifier-free guidance scale against the empty instruction (1: off)
    max_text_len: int = 512  # UMT5 tokens (Wan uses 512)
    camera: str | None = None

    def __post_init__(self):
        self.lora_targets = tuple(str(t) for t in self.lora_targets)
        problems = []
        if self.horizon < 4 or self.horizon % 4:
            problems.append(f"horizon must be a positive multiple of 4 (T = 1 + 4k), got {self.horizon}")
        if self.height < 32 or self.width < 32 or self.height % 32 or self.width % 32:
            problems.append(f"height and width must be multiples of 32 (at least 32), got {self.height}×{self.width}")
        if self.lora_rank < 1:
            problems.append(f"lora_rank must be at least 1, got {self.lora_rank}")
        if self.sample_steps < 1 or self.max_text_len < 1 or self.tactile_hidden < 1:
            problems.append("sample_steps, max_text_len and tactile_hidden must be positive")
        if not self.flow_shift > 0:
            problems.append(f"flow_shift must be positive, got {self.flow_shift}")
        if problems:
            raise TacoError("wan config: " + "; ".join(problems))

    @classmethod
    def from_dict(cls, doc: dict, where: str = "config") -> WanConfig:
        return config_from_dict(cls, doc, where, "wan")


# ---- shapes and positions ----------------------------------------------------------------------
def latent_frames(num_frames: int) -> int:
    """f = 1 + (T − 1)/4 (see :mod:`tacodata.models.timeline`)."""
    return _latent_frames(num_frames, "wan")


def tactile_rotary(rope, num_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos, sin), each (1, T, 1, head_dim), for the tactile tokens in Wan's rotary layout.

    ``rope`` is the transformer's ``WanRotaryPosEmbed``: its table's time channels are read at
    ρ(i); the row and column channels get angle 0 (cos 1, sin 0: the identity rotation).
    """
    rho = torch.as_tensor(tactile_positions(num_frames), device=rope.freqs_cos.device)
    if int(rho.max()) >= rope.freqs_cos.shape[0]:
        raise TacoError(f"wan: {num_frames} frames need {int(rho.max()) + 1} temporal positions; the transformer's "
                        f"rope_max_seq_len is {rope.freqs_cos.shape[0]}")
    t = rope.t_dim
    cos = torch.ones(num_frames, rope.freqs_cos.shape[1], dtype=rope.freqs_cos.dtype, device=rho.device)
    sin = torch.zeros_like(cos)
    cos[:, :t] = rope.freqs_cos[rho, :t]
    sin[:, :t] = rope.freqs_sin[rho, :t]
    return cos[None, :, None], sin[None, :, None]


def shifted_sigmas(sigmas: torch.Tensor, shift: float) -> torch.Tensor:
    return shift * sigmas / (1 + (shift - 1) * sigmas)


# ---- loading the diffusers directory -----------------------------------------------------------
def _require_libraries() -> None:
    missing = []
    for mod in ("diffusers", "transformers", "peft"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise TacoError(f"wan: needs {', '.join(missing)} (install the extra: pip install 'tacodata[wan]')")


def check_base(path) -> Path:
    """The local diffusers directory, or one clear error naming what is missing."""
    p = Path(path).expanduser()
    if not p.is_dir():
        raise TacoError(f"wan: {p}: no such directory (expected a local diffusers Wan2.2-TI2V-5B directory; "
                        "nothing is downloaded)")
    missing = [c for c in COMPONENTS if not (p / c).is_dir()]
    if missing:
        raise TacoError(f"wan: {p}: not a diffusers Wan directory (missing {', '.join(c + '/' for c in missing)})")
    return p


@dataclass
class Base:
    """The frozen parts (VAE, text encoder, tokenizer) and the transformer of a diffusers directory."""

    path: Path
    transformer: object
    vae: object
    text_encoder: object
    tokenizer: object


def load_base(path, dtype: torch.dtype = torch.float32) -> Base:
    """Read the four components from ``path`` (local files only)."""
    _require_libraries()
    p = check_base(path)
    from diffusers import AutoencoderKLWan, WanTransformer3DModel
    from diffusers.utils import logging as d_logging
    from transformers import AutoTokenizer, UMT5EncoderModel
    from transformers.utils import logging as t_logging

    d_logging.disable_progress_bar()
    t_logging.disable_progress_bar()
    try:
        transformer = WanTransformer3DModel.from_pretrained(p / "transformer", torch_dtype=dtype,
                                                            local_files_only=True)
        vae = AutoencoderKLWan.from_pretrained(p / "vae", torch_dtype=dtype, local_files_only=True)
        text_encoder = UMT5EncoderModel.from_pretrained(p / "text_encoder", dtype=dtype, local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(p / "tokenizer", local_files_only=True)
    except (OSError, ValueError, KeyError) as exc:
        raise TacoError(f"wan: {p}: cannot load the diffusers components: {exc}") from None
    if transformer.config.in_channels != vae.config.z_dim:
        raise TacoError(f"wan: {p}: the transformer takes {transformer.config.in_channels} channels, the VAE makes "
                        f"{vae.config.z_dim}")
    if transformer.config.text_dim != text_encoder.config.d_model:
        raise TacoError(f"wan: {p}: the transformer reads {transformer.config.text_dim}-d text, the encoder gives "
                        f"{text_encoder.config.d_model}")
    for m in (transformer, vae, text_encoder):
        m.requires_grad_(False).eval()
    return Base(p, transformer, vae, text_encoder, tokenizer)


def save_tiny_base(path, *, width: int = 24, heads: int = 2, layers: int = 2, ffn: int | None = None, z_dim: int = 8,
                   vae_dim: int = 8, vae_mult: tuple[int, ...] = (1, 1, 1, 1), vae_res_blocks: int = 1,
                   text_dim: int = 16, text_layers: int = 1, words: list[str] | None = None) -> Path:
    """A diffusers directory of random-weight Wan2.2 components built from small configs.

    The same classes and layout as Wan2.2-TI2V-5B-Diffusers (a Wan2.2 VAE: patch 2, residual,
    16× spatial, 4× temporal; a UMT5 encoder; a tokenizer), saved with ``save_pretrained`` so it
    loads exactly as the real directory would. For tests and ``benchmarks/gpu_check.py``: it stands
    in for the 5B weights, which cannot be downloaded here.
    """
    from diffusers import AutoencoderKLWan, WanTransformer3DModel
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, UMT5Config, UMT5EncoderModel

    p = Path(path)
    if p.exists():
        raise TacoError(f"{p}: already exists")
    if width % heads or (width // heads) % 2:
        raise TacoError(f"wan tiny base: width {width} must split into {heads} heads of an even size")
    p.mkdir(parents=True)
    vae = AutoencoderKLWan(base_dim=vae_dim, decoder_base_dim=vae_dim, z_dim=z_dim, dim_mult=list(vae_mult),
                           num_res_blocks=vae_res_blocks, temperal_downsample=[False, True, True],
                           latents_mean=[0.0] * z_dim, latents_std=[1.0] * z_dim, is_residual=True,
                           in_channels=12, out_channels=12, patch_size=2, scale_factor_spatial=16,
                           scale_factor_temporal=4)
    vae.save_pretrained(p / "vae")
    WanTransformer3DModel(patch_size=(1, 2, 2), num_attention_heads=heads, attention_head_dim=width // heads,
                          in_channels=z_dim, out_channels=z_dim, text_dim=text_dim, freq_dim=32,
                          ffn_dim=ffn or 2 * width, num_layers=layers, cross_attn_norm=True,
                          rope_max_seq_len=64).save_pretrained(p / "transformer")
    vocab = {"<pad>": 0, "</s>": 1, "<unk>": 2}
    for w in words or "wipe the whiteboard pick up eraser and off star insert peg into hole a second task".split():
        vocab.setdefault(w.lower(), len(vocab))
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>",
                            unk_token="<unk>").save_pretrained(p / "tokenizer")
    cfg = UMT5Config(vocab_size=max(64, len(vocab)), d_model=text_dim, d_kv=text_dim // 2, d_ff=2 * text_dim,
                     num_layers=text_layers, num_heads=2, relative_attention_num_buckets=8,
                     relative_attention_max_distance=16)
    UMT5EncoderModel(cfg).save_pretrained(p / "text_encoder")
    (p / "model_index.json").write_text(json.dumps({
        "_class_name": "WanPipeline", "expand_timesteps": True, "transformer": ["diffusers", "WanTransformer3DModel"],
        "vae": ["diffusers", "AutoencoderKLWan"], "text_encoder": ["transformers", "UMT5EncoderModel"],
        "tokenizer": ["transformers", "T5TokenizerFast"], "note": "tiny random-weight stand-in (tacodata)"},
        indent=2) + "\n")
    return p


# ---- the model ---------------------------------------------------------------------------------
class TactileHeads(nn.Module):
    """T_η (12 → hidden → d, on standardized readings) and H_η (d → 12), trained in full."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.tactile_in = nn.Sequential(nn.Linear(TACTILE_DIM, hidden), nn.SiLU(), nn.Linear(hidden, dim))
        self.tactile_out = nn.Linear(dim, TACTILE_DIM)
        nn.init.zeros_(self.tactile_out.weight)  # starts by predicting v = 0: the base video model is unchanged
        nn.init.zeros_(self.tactile_out.bias)
        self.register_buffer("tactile_mean", torch.zeros(TACTILE_DIM))
        self.register_buffer("tactile_std", torch.ones(TACTILE_DIM))


class WanTactile(nn.Module):
    """The velocity field over [X^v; X^f]: Wan's transformer (with LoRA) plus the tactile heads."""

    def __init__(self, transformer, cfg: WanConfig):
        super().__init__()
        from peft import LoraConfig

        self.cfg = cfg
        self.transformer = transformer
        tc = transformer.config
        self.dim = tc.num_attention_heads * tc.attention_head_dim
        transformer.requires_grad_(False)
        transformer.add_adapter(LoraConfig(r=cfg.lora_rank, lora_alpha=cfg.lora_alpha, init_lora_weights=True,
                                           target_modules=list(cfg.lora_targets)))
        for p in transformer.parameters():  # adapters train in float32 even on a bf16 base
            if p.requires_grad:
                p.data = p.data.float()
        self.heads = TactileHeads(self.dim, cfg.tactile_hidden)
        self.gradient_checkpointing = False

    def trained_state(self) -> dict[str, torch.Tensor]:
        """Only what training changes: LoRA weights and the tactile heads (with their normalization)."""
        lora = {f"transformer.{k}": v for k, v in self.transformer.state_dict().items() if ".lora_" in k}
        return {**lora, **{f"heads.{k}": v for k, v in self.heads.state_dict().items()}}

    def load_trained_state(self, state: dict[str, torch.Tensor]) -> None:
        own = self.state_dict()
        for k, v in state.items():
            own[k].copy_(v.to(own[k].dtype))

    def forward(self, latents: torch.Tensor, tactile: torch.Tensor, sigma_video: torch.Tensor,
                sigma_tactile: torch.Tensor, text: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Latents (B, C, f, h, w) and standardized tactile (B, T, 12) with per-token σ (B, N_v), (B, T)
        and text embeddings (B, L, text_dim) → velocities of the same shapes as the inputs."""
        tr = self.transformer
        b, _, f, h, w = latents.shape
        num = tactile.shape[1]
        p_t, p_h, p_w = tr.config.patch_size
        cos_v, sin_v = tr.rope(latents)
        cos_f, sin_f = tactile_rotary(tr.rope, num)
        rotary = (torch.cat([cos_v, cos_f], dim=1), torch.cat([sin_v, sin_f], dim=1))
        dtype = tr.patch_embedding.weight.dtype
        xv = tr.patch_embedding(latents.to(dtype)).flatten(2).transpose(1, 2)
        xf = self.heads.tactile_in(tactile.float()).to(xv.dtype)
        x = torch.cat([xv, xf], dim=1).contiguous()
        n = x.shape[1]
        timestep = torch.cat([sigma_video, sigma_tactile], dim=1) * 1000.0  # (B, N)
        temb, proj, enc, _ = tr.condition_embedder(timestep.flatten(), text.to(dtype), None, timestep_seq_len=n)
        proj = proj.unflatten(2, (6, -1))
        for block in tr.blocks:
            if self.gradient_checkpointing and torch.is_grad_enabled():
                x = torch.utils.checkpoint.checkpoint(block, x, enc, proj, rotary, use_reentrant=False)
            else:
                x = block(x, enc, proj, rotary)
        shift, scale = (tr.scale_shift_table.unsqueeze(0).to(temb.device) + temb.unsqueeze(2)).chunk(2, dim=2)
        x = (tr.norm_out(x.float()) * (1 + scale.squeeze(2)) + shift.squeeze(2))
        nv = xv.shape[1]
        video = tr.proj_out(x[:, :nv].to(dtype))
        video = video.reshape(b, f // p_t, h // p_h, w // p_w, p_t, p_h, p_w, -1).permute(0, 7, 1, 4, 2, 5, 3, 6)
        video = video.flatten(6, 7).flatten(4, 5).flatten(2, 3)
        return video.float(), self.heads.tactile_out(x[:, nv:].float())


class WanGeneratorModel:
    """The trained net with the frozen VAE and text encoder: encoding, the loss, sampling."""

    def __init__(self, cfg: WanConfig, base: Base, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.base = base
        self.device = torch.device(device)
        self.net = WanTactile(base.transformer, cfg).to(self.device)
        self.vae = base.vae.to(self.device)
        self.text_encoder = base.text_encoder.to(self.device)
        self.tokenizer = base.tokenizer
        z = base.vae.config.z_dim
        self.latent_mean = torch.tensor(base.vae.config.latents_mean, dtype=torch.float32).view(1, z, 1, 1, 1)
        self.latent_std = torch.tensor(base.vae.config.latents_std, dtype=torch.float32).view(1, z, 1, 1, 1)
        self._text: dict[str, torch.Tensor] = {}
        p = base.transformer.config.patch_size
        if p[0] != 1 or cfg.height % (16 * p[1]) or cfg.width % (16 * p[2]):
            raise TacoError(f"wan: {cfg.height}×{cfg.width} does not fit the VAE (16×) and patch {tuple(p)}")

    @property
    def latent_side(self) -> tuple[int, int]:
        s = int(self.vae.config.scale_factor_spatial)
        return self.cfg.height // s, self.cfg.width // s

    def tokens_per_latent_frame(self) -> int:
        _, ph, pw = self.base.transformer.config.patch_size
        h, w = self.latent_side
        return (h // ph) * (w // pw)

    # -- conditioning
    @torch.no_grad()
    def text_embeddings(self, tasks: list[str]) -> torch.Tensor:
        """(B, L, text_dim) UMT5 embeddings, zero past each prompt's length (as WanPipeline pads);
        each task is encoded once and cached."""
        for task in dict.fromkeys(tasks):
            if task not in self._text:
                tok = self.tokenizer([task], padding="max_length", max_length=self.cfg.max_text_len,
                                     truncation=True, add_special_tokens=True, return_attention_mask=True,
                                     return_tensors="pt")
                dev = next(self.text_encoder.parameters()).device  # the GPU, or the CPU once offloaded
                ids, mask = tok.input_ids.to(dev), tok.attention_mask.to(dev)
                emb = self.text_encoder(ids, mask).last_hidden_state[0].float().to(self.device)
                emb[int(mask.sum()):] = 0
                self._text[task] = emb
        return torch.stack([self._text[t] for t in tasks])

    # -- the VAE, standardized
    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Frames (B, T, 3, H, W) in [0, 1] → standardized latents (B, C, f, h, w), one window at a time
        (the VAE's activations at 49 frames are large)."""
        x = (frames.permute(0, 2, 1, 3, 4) * 2 - 1).to(self.device, self.vae.dtype)
        z = torch.cat([self.vae.encode(x[i:i + 1]).latent_dist.mode().float() for i in range(len(x))])
        return (z - self.latent_mean.to(z.device)) / self.latent_std.to(z.device)

    def offload_text_encoder(self) -> None:
        """Move UMT5 (5.7 B parameters) to the CPU once the tasks it is needed for are cached."""
        self.text_encoder.to("cpu")

    @torch.no_grad()
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        z = z * self.latent_std.to(z.device) + self.latent_mean.to(z.device)
        x = self.vae.decode(z.to(self.vae.dtype)).sample.float()
        return ((x.clamp(-1, 1) + 1) / 2).permute(0, 2, 1, 3, 4)

    def norm_tactile(self, f: torch.Tensor) -> torch.Tensor:
        h = self.net.heads
        return (f.to(h.tactile_mean.device) - h.tactile_mean) / h.tactile_std

    def denorm_tactile(self, f: torch.Tensor) -> torch.Tensor:
        h = self.net.heads
        return f * h.tactile_std + h.tactile_mean

    def _sigmas(self, sigma: torch.Tensor, f: int, num: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-token σ: the anchor latent frame's tokens and tactile token 0 at 0, the rest at σ."""
        n0 = self.tokens_per_latent_frame()
        sv = sigma[:, None].expand(-1, f * n0).clone()
        sv[:, :n0] = 0
        sf = sigma[:, None].expand(-1, num).clone()
        sf[:, 0] = 0
        return sv, sf

    # -- training
    def flow_loss(self, frames: torch.Tensor, tactile: torch.Tensor, tasks: list[str],
                  gen: torch.Generator | None = None, latents: torch.Tensor | None = None,
                  net: nn.Module | None = None) -> tuple[torch.Tensor, dict]:
        """Joint flow matching on a batch of windows (frames in [0, 1], raw tactile (B, T, 12)).
        ``net``: the same net as wrapped for distributed training, if it is."""
        x1 = self.encode(frames) if latents is None else latents
        f1 = self.norm_tactile(tactile.float())
        b, dev = x1.shape[0], x1.device
        sigma = shifted_sigmas(torch.rand(b, generator=gen, device=dev), self.cfg.flow_shift)
        ez = torch.randn(x1.shape, generator=gen, device=dev)
        ef = torch.randn(f1.shape, generator=gen, device=dev)
        s5, s3 = sigma.view(b, 1, 1, 1, 1), sigma.view(b, 1, 1)
        zt = (1 - s5) * x1 + s5 * ez
        ft = (1 - s3) * f1 + s3 * ef
        zt[:, :, 0] = x1[:, :, 0]  # the anchor image's latent frame stays clean
        ft[:, 0] = f1[:, 0]  # F_0 stays clean
        sv, sf = self._sigmas(sigma, x1.shape[2], f1.shape[1])
        vz, vf = (net or self.net)(zt, ft, sv, sf, self.text_embeddings(tasks))
        lv = F.mse_loss(vz[:, :, 1:], (ez - x1)[:, :, 1:])
        lf = F.mse_loss(vf[:, 1:], (ef - f1)[:, 1:])
        loss = lv + self.cfg.lambda_f * lf
        return loss, {"loss": float(loss.detach()), "video": float(lv.detach()), "tactile": float(lf.detach())}

    # -- sampling
    @torch.no_grad()
    def sample(self, image: torch.Tensor, tactile0: torch.Tensor, task: str, seeds: list[int], num_frames: int,
               steps: int | None = None, batch: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
        """K candidates: image (3, H, W) in [0, 1] and F_0 (12,) → frames (K, T, 3, H, W), F (K, T, 12).

        Each seed draws its noise from its own CPU generator, so a candidate depends only on
        (anchor, seed, checkpoint); up to ``batch`` seeds are integrated together (Euler on the
        shifted σ schedule, 1 → 0), and candidates are decoded one at a time (the VAE's
        activations at 49 frames are large). With ``guidance`` ≠ 1 in the config, classifier-free
        guidance against the empty instruction, as the Wan pipelines do.
        """
        steps = steps or self.cfg.sample_steps
        f = latent_frames(num_frames)
        h, w = self.latent_side
        c = self.vae.config.z_dim
        noise = []
        for seed in seeds:
            g = torch.Generator(device="cpu").manual_seed(int(seed))
            noise.append((torch.randn((c, f, h, w), generator=g), torch.randn((num_frames, TACTILE_DIM), generator=g)))
        anchor = self.encode(image[None, None].to(self.device))[:, :, 0]
        f_anchor = self.norm_tactile(tactile0.to(self.device).float())
        text = self.text_embeddings([task])
        uncond = self.text_embeddings([""]) if self.cfg.guidance != 1 else None
        sig = shifted_sigmas(torch.linspace(1.0, 0.0, steps + 1), self.cfg.flow_shift).tolist()
        self.net.eval()
        frames, tactile = [], []
        for start in range(0, len(noise), max(1, int(batch))):
            chunk = noise[start:start + max(1, int(batch))]
            k = len(chunk)
            z = torch.stack([n[0] for n in chunk]).to(self.device)
            ft = torch.stack([n[1] for n in chunk]).to(self.device)
            for s_now, s_next in zip(sig[:-1], sig[1:], strict=True):
                z[:, :, 0] = anchor
                ft[:, 0] = f_anchor
                sv, sf = self._sigmas(torch.full((k,), s_now, device=self.device), f, num_frames)
                with self.autocast():
                    vz, vf = self.net(z, ft, sv, sf, text.expand(k, -1, -1))
                    if uncond is not None:
                        uz, uf = self.net(z, ft, sv, sf, uncond.expand(k, -1, -1))
                        vz, vf = uz + self.cfg.guidance * (vz - uz), uf + self.cfg.guidance * (vf - uf)
                z = z + (s_next - s_now) * vz.float()
                ft = ft + (s_next - s_now) * vf.float()
            z[:, :, 0] = anchor
            ft[:, 0] = f_anchor
            frames += [self.decode(z[j:j + 1]) for j in range(k)]
            tactile.append(self.denorm_tactile(ft))
        return torch.cat(frames), torch.cat(tactile)

    def autocast(self):
        """bf16 autocast on CUDA (the base is stored in bf16 there), nothing on CPU."""
        if self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        import contextlib

        return contextlib.nullcontext()


def default_dtype(device: torch.device | str) -> torch.dtype:
    device = torch.device(device)
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return torch.float32


def build(cfg: WanConfig, device: torch.device | str = "cpu", dtype: torch.dtype | None = None) -> WanGeneratorModel:
    """A fresh model (LoRA at init, untrained tactile heads) on the base weights ``cfg.base``."""
    base = load_base(cfg.base, dtype or default_dtype(device))
    return WanGeneratorModel(cfg, base, device)


# ---- checkpoints -------------------------------------------------------------------------------
class _Trained:
    """The trained tensors of a model, in the shape ``tacodata.models.checkpoint`` saves and checks."""

    def __init__(self, model: WanGeneratorModel):
        self.net = model.net

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.net.trained_state()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.net.load_trained_state(state)


def config_doc(cfg: WanConfig) -> dict:
    doc = asdict(cfg)
    doc["lora_targets"] = list(doc["lora_targets"])
    return doc


def save_checkpoint(model: WanGeneratorModel, path: Path, training: dict | None = None) -> Path:
    """Write ``path/model.safetensors`` (trained tensors only) and ``path/config.json``."""
    from tacodata.models import checkpoint

    return checkpoint.save(_Trained(model), config_doc(model.cfg), path, fmt=FORMAT, version=VERSION,
                           training=training)


def read_config(path: Path) -> dict:
    from tacodata.models import checkpoint

    return checkpoint.read_doc(path, fmt=FORMAT, version=VERSION, kind="a wan", command="tacodata wan train")


def load_checkpoint(path: Path, device: torch.device | str = "cpu",
                    dtype: torch.dtype | None = None) -> tuple[WanGeneratorModel, dict]:
    """(model ready to sample, config.json document). The base weights come from the recorded
    diffusers directory (relative paths are relative to the checkpoint); safetensors only."""
    from tacodata.models import checkpoint

    path = Path(path)
    if (path / "model_index.json").is_file() and not (path / checkpoint.CONFIG).is_file():
        raise TacoError(f"wan: {path} is a diffusers base directory, not a wan checkpoint; train one on it with "
                        f"`tacodata wan train DATASET -o CKPT --base {path}`")
    doc = read_config(path)
    cfg = WanConfig.from_dict(doc["config"], str(path / checkpoint.CONFIG))
    base = Path(cfg.base).expanduser()
    if not base.is_absolute():
        base = path / base
    cfg.base = str(base)
    model = build(cfg, device, dtype)
    checkpoint.load_weights(_Trained(model), path)
    model.net.eval()
    return model, doc


def parameter_counts(model: WanGeneratorModel) -> dict[str, int]:
    """Parameters per part, and how many of them train."""
    count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    lora = sum(p.numel() for n, p in model.net.transformer.named_parameters() if ".lora_" in n)
    return {"transformer": count(model.net.transformer) - lora, "lora": lora, "tactile": count(model.net.heads),
            "vae": count(model.vae), "text_encoder": count(model.text_encoder),
            "trained": lora + count(model.net.heads)}

