"""The shared body of ``tacodata vtdit sample`` and ``tacodata wan sample``: candidates from one
real anchor as a PNG strip under the real continuation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

# The options both sample commands take.
Src = Annotated[Path, typer.Argument(help="Dataset version to take the anchor from.", show_default=False)]
StripOut = Annotated[Path, typer.Option("-o", "--out", help="PNG contact strip to write.", show_default=False)]
Episode = Annotated[int, typer.Option(help="Episode of the anchor.")]
Frame = Annotated[int, typer.Option(help="Anchor frame t within the episode.")]
Seeds = Annotated[str, typer.Option(help="Comma-separated candidate seeds.")]
Cell = Annotated[int, typer.Option(help="Cell size in px of the strip.")]


def sample_strip(src: Path, make_generator, *, out: Path, episode: int, frame: int, seeds: str, horizon: int,
                 cell: int) -> None:
    """``make_generator()`` builds the generator (after the cheap checks); prints what was written."""
    import numpy as np

    import tacodata.dataset as td
    from tacodata.backends import Anchor
    from tacodata.backends.vtdit import contact_strip
    from tacodata.errors import TacoError

    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise TacoError(f"--seeds must be comma-separated integers, got {seeds!r}") from None
    if out.exists():
        raise TacoError(f"{out}: already exists")
    ds = td.open(src)
    if not 0 <= episode < ds.num_episodes:
        raise TacoError(f"--episode {episode}: the dataset has episodes 0..{ds.num_episodes - 1}")
    gen = make_generator()
    cam = gen.model.cfg.camera if gen.model.cfg.camera in ds.camera_keys else None
    frames = ds.frames(episode, cam)
    tactile = ds.column("observation.tactile")[ds.episode_slice(episode)].astype(np.float32)
    if not 0 <= frame < len(frames):
        raise TacoError(f"--frame {frame}: episode {episode} has frames 0..{len(frames) - 1}")
    anchor = Anchor(episode=episode, frame=frame, task=ds.episode_task(episode), image=frames[frame],
                    tactile=tactile[frame], fps=ds.fps)
    segs = gen.sample(anchor, seed_list, horizon)
    real = (frames[frame:frame + horizon + 1], tactile[frame:frame + horizon + 1])
    contact_strip(real, [(s.frames, s.tactile) for s in segs], out, cell=cell)
    print(f"{out}: real continuation + {len(segs)} candidates of {horizon + 1} frames "
          f"(episode {episode}, frame {frame}, seeds {', '.join(map(str, seed_list))})")
