"""A contact sheet of one episode (frames above, tactile traces below) as a PNG, so a person can
check what happened without a video player."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def contact_sheet(frames: np.ndarray, tactile: np.ndarray, side: dict, task: str, path: Path | str, *,
                  picks: list[int] | None = None, tile: int = 160) -> Path:
    """Write ``path``: up to 6 frames (``picks``, default evenly spaced) and, below, the pads'
    approach-axis force (``normal_force``), the lateral force and the grip (mean pad normal force)
    over the episode, with keyframes (green) and the failure onset (red) marked."""
    from PIL import Image, ImageDraw

    from tacodata.sim import lateral_force, normal_force

    n = len(frames)
    picks = picks if picks is not None else list(np.linspace(0, n - 1, 6).round().astype(int))
    width = tile * len(picks)
    plot_h = 150
    sheet = Image.new("RGB", (width, tile + plot_h + 22), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for i, f in enumerate(picks):
        im = Image.fromarray(frames[f]).resize((tile, tile), Image.NEAREST)
        sheet.paste(im, (i * tile, 0))
        draw.text((i * tile + 4, 4), f"frame {f}", fill=(255, 255, 0))
    top, left, right = tile + 8, 40, width - 10
    bottom = top + plot_h - 16
    series = {"press (N)": (normal_force(tactile), (30, 60, 200)),
              "lateral (N)": (lateral_force(tactile), (200, 120, 0)),
              "grip (N)": ((tactile[:, 2] + tactile[:, 8]) / 2, (120, 120, 120))}
    lo = min(0.0, min(float(v.min()) for v, _ in series.values()))
    hi = max(1.0, max(float(v.max()) for v, _ in series.values()))
    x = lambda t: left + (right - left) * t / max(1, n - 1)  # noqa: E731
    y = lambda v: bottom - (bottom - top) * (v - lo) / (hi - lo)  # noqa: E731
    draw.line([(left, y(0)), (right, y(0))], fill=(200, 200, 200))
    for k in side.get("keyframes", []):
        draw.line([(x(k), top), (x(k), bottom)], fill=(0, 170, 0), width=2)
    if side.get("failure_onset", -1) >= 0:
        t = side["failure_onset"]
        draw.line([(x(t), top), (x(t), bottom)], fill=(220, 0, 0), width=2)
    for i, (name, (v, colour)) in enumerate(series.items()):
        draw.line([(x(t), y(float(v[t]))) for t in range(n)], fill=colour, width=2)
        draw.text((left + 6 + 110 * i, top - 2), name, fill=colour)
    draw.text((4, top - 2), f"{hi:.0f}", fill=(0, 0, 0))
    draw.text((4, bottom - 10), f"{lo:.0f}", fill=(0, 0, 0))
    label = f"{task}  {side.get('source', '')}  {side.get('outcome', '')}  keyframes {side.get('keyframes')}"
    if side.get("failure_onset", -1) >= 0:
        label += f"  failure onset {side['failure_onset']}"
    draw.text((left, bottom + 6), label, fill=(0, 0, 0))
    path = Path(path)
    sheet.save(path)
    return path
