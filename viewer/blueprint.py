"""The default Rerun blueprint: one tab per episode or per anchor, laid out so the file opens right.

An episode tab: the camera(s) and the episode's facts on the left; the four force–torque plots
(left force, left torque, right force, right torque) and the progress plot (target, prediction,
advantage label, anchors and failure onset) on the right.

An anchor tab (candidates dataset): the real context (the parent episode: video, forces, its
progress with the anchor marked) beside a grid of candidates, each with its video, forces and
verdict; the progress plot overlays the real ``progress_pred`` and every candidate's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

FORCE_UNITS = {"force": "N", "torque": "N·m"}


@dataclass
class EpisodeView:
    """What one logged episode has, as the blueprint needs it."""

    prefix: str
    name: str
    cameras: list[str] = field(default_factory=list)
    tactile: bool = False
    progress: bool = False
    advantage: bool = False
    events: bool = False


@dataclass
class AnchorView:
    name: str
    real: EpisodeView
    candidates: list[EpisodeView]


def _video(ep: EpisodeView):
    import rerun.blueprint as rrb

    return [rrb.Spatial2DView(origin=cam, name=f"{ep.name}: {cam.rsplit('/', 1)[-1]}") for cam in ep.cameras]


def _tactile(ep: EpisodeView, quantities=("force", "torque")):
    import rerun.blueprint as rrb

    return [rrb.TimeSeriesView(origin=f"{ep.prefix}/tactile/{side}/{q}", name=f"{side} {q} [{FORCE_UNITS[q]}]")
            for side in ("left", "right") for q in quantities] if ep.tactile else []


def _progress(ep: EpisodeView, extra: list[str] = ()):
    import rerun.blueprint as rrb

    if not (ep.progress or ep.advantage or extra):
        return []
    contents = [f"{ep.prefix}/progress/**", f"{ep.prefix}/advantage", *extra]
    return [rrb.TimeSeriesView(origin="/", contents=contents, name="progress, advantage, anchors")]


def episode_layout(ep: EpisodeView):
    """Video and facts | four force–torque plots and the progress plot."""
    import rerun.blueprint as rrb

    left = [*_video(ep), rrb.TextDocumentView(origin=f"{ep.prefix}/info", name="episode")]
    shares = [3] * len(ep.cameras) + [1]
    if ep.events:
        left.append(rrb.TextLogView(origin=f"{ep.prefix}/events", name="events"))
        shares.append(1)
    right = [*_tactile(ep), *_progress(ep)]
    return rrb.Horizontal(rrb.Vertical(*left, row_shares=shares), rrb.Vertical(*right),
                          column_shares=[2, 3], name=ep.name)


def _candidate_column(ep: EpisodeView):
    import rerun.blueprint as rrb

    force = rrb.TimeSeriesView(origin=f"{ep.prefix}/tactile",
                               contents=["$origin/left/force", "$origin/right/force"], name=f"{ep.name}: force [N]")
    parts = [*_video(ep)[:1], force, rrb.TextDocumentView(origin=f"{ep.prefix}/info", name=ep.name)]
    return rrb.Vertical(*parts, row_shares=[3, 2, 2][:len(parts)] if ep.cameras else [2, 2], name=ep.name)


def anchor_layout(anchor: AnchorView):
    """The real context beside every candidate of one anchor."""
    import rerun.blueprint as rrb

    real = anchor.real
    preds = [f"{c.prefix}/progress/pred" for c in anchor.candidates]
    real_col = rrb.Vertical(
        *_video(real)[:1], *_tactile(real, ("force",)), *_progress(real, preds),
        rrb.TextDocumentView(origin=f"{real.prefix}/info", name="real context"),
        name="real context")
    cands = [_candidate_column(c) for c in anchor.candidates]
    grid = rrb.Grid(*cands, grid_columns=min(4, max(1, len(cands))), name="candidates")
    return rrb.Horizontal(real_col, grid, column_shares=[1, 3], name=anchor.name)


def blueprint(episodes: list[EpisodeView], anchors: list[AnchorView], fps: float | None = None):
    """One tab per episode, then one per anchor; the time panel open on the ``frame`` timeline."""
    import rerun.blueprint as rrb

    tabs = [episode_layout(e) for e in episodes] + [anchor_layout(a) for a in anchors]
    root = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs, active_tab=0)
    return rrb.Blueprint(root, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="expanded", timeline="frame", fps=fps, play_state="paused"),
                         auto_views=False)
