"""Time one training step and one sample of the wan generator at growing sizes, on a GPU.

    uv run python benchmarks/gpu_check.py                 # CUDA, every size that fits
    uv run python benchmarks/gpu_check.py --device cpu --sizes tiny   # a dry run without a GPU

Each size is a random-weight diffusers directory of the real Wan2.2 classes (``save_tiny_base``),
loaded the way ``wan:PATH`` loads Wan2.2-TI2V-5B. It runs the same code as ``tacodata wan train``
(bf16 base, fp32 LoRA and tactile heads, gradient checkpointing, AdamW) and ``WanGenerator``
sampling, and prints, per size: parameters, tokens per window, seconds per training step (batch 1,
after one warm-up step), seconds per sample (K candidates × steps), and peak CUDA memory. The
``paper-width`` size is the 5B model's width, heads and FFN with fewer blocks: per-block costs scale
to the 30 blocks of the real model (``docs/gpu.md`` says how). Results go to stdout as a markdown
table and, with ``--json``, to a file.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

# name: (width, heads, layers, ffn, z_dim, vae_dim, height, width_px, T)
SIZES = {
    "tiny": (24, 2, 2, 48, 8, 8, 64, 64, 9),
    "small": (256, 4, 4, 1024, 16, 16, 128, 128, 17),
    "medium": (1024, 8, 8, 4096, 48, 32, 256, 320, 49),
    "paper-width": (3072, 24, 2, 14336, 48, 64, 480, 640, 49),
    "paper-width-8": (3072, 24, 8, 14336, 48, 64, 480, 640, 49),
}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def run_size(name: str, device: torch.device, k: int, steps: int, tmp: Path) -> dict:
    from tacodata.models.wan import WanConfig, build, latent_frames, parameter_counts, save_tiny_base

    width, heads, layers, ffn, z_dim, vae_dim, h, w, t = SIZES[name]
    base = save_tiny_base(tmp / name, width=width, heads=heads, layers=layers, ffn=ffn, z_dim=z_dim,
                          vae_dim=vae_dim, text_dim=64)
    cfg = WanConfig(base=str(base), height=h, width=w, horizon=t - 1, lora_rank=32, lora_alpha=32.0,
                    max_text_len=64, sample_steps=steps)
    torch.manual_seed(0)
    model = build(cfg, device)
    model.net.gradient_checkpointing = True
    params = [p for p in model.net.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    frames = torch.rand(1, t, 3, h, w, device=device)
    tac = torch.randn(1, t, 12, device=device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()

    def step(model=model, opt=opt):
        with model.autocast():
            loss, _ = model.flow_loss(frames, tac, ["wipe the whiteboard"])
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    step()  # warm-up (kernels, the text cache)
    _sync(device)
    t0 = time.perf_counter()
    step()
    _sync(device)
    train_s = time.perf_counter() - t0
    train_mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    img = torch.rand(3, h, w)
    t0 = time.perf_counter()
    model.sample(img, torch.randn(12), "wipe the whiteboard", list(range(k)), t)
    _sync(device)
    sample_s = time.perf_counter() - t0
    sample_mem = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    counts = parameter_counts(model)
    tokens = latent_frames(t) * (h // 32) * (w // 32) + t
    model = opt = step = None  # free the GPU before the next size
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return {"size": name, "width": width, "layers": layers, "resolution": f"{h}x{w}", "T": t, "tokens": tokens,
            "transformer_params": counts["transformer"], "trained_params": counts["trained"],
            "train_step_s": train_s, "train_peak_gib": train_mem, "k": k, "sample_steps": steps,
            "sample_s": sample_s, "sample_peak_gib": sample_mem}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated, of {', '.join(SIZES)}")
    ap.add_argument("--k", type=int, default=4, help="candidates per sample")
    ap.add_argument("--steps", type=int, default=4, help="Euler steps per sample")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("no CUDA device here: run on a GPU host, or --device cpu --sizes tiny for a dry run", file=sys.stderr)
        return 2
    names = [s.strip() for s in args.sizes.split(",") if s.strip()]
    unknown = [s for s in names if s not in SIZES]
    if unknown:
        print(f"unknown sizes {unknown}; known: {', '.join(SIZES)}", file=sys.stderr)
        return 2
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"# wan gpu_check on {gpu}, torch {torch.__version__}\n")
    print("| size | width × layers | resolution, T | tokens | transformer params | trained | train step (s) "
          "| train peak (GiB) | sample K × steps | sample (s) | sample peak (GiB) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            try:
                r = run_size(name, device, args.k, args.steps, Path(tmp))
            except torch.cuda.OutOfMemoryError:
                print(f"| {name} | out of memory | | | | | | | | | |")
                torch.cuda.empty_cache()
                break
            results.append(r)
            print(f"| {r['size']} | {r['width']} × {r['layers']} | {r['resolution']}, {r['T']} | {r['tokens']} "
                  f"| {r['transformer_params'] / 1e6:.1f} M | {r['trained_params'] / 1e6:.2f} M "
                  f"| {r['train_step_s']:.3f} | {r['train_peak_gib']:.2f} | {r['k']} × {r['sample_steps']} "
                  f"| {r['sample_s']:.3f} | {r['sample_peak_gib']:.2f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"device": gpu, "torch": torch.__version__, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
