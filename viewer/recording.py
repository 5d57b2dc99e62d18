"""Build a Rerun recording of a dataset: which episodes and anchors to show, then log and save.

    from viewer import write_recording
    summary = write_recording("tacodata-demo/labelled", "labelled.rrd", episodes=[0, 3])

A dataset whose episodes sidecar has imagined rows with ``parent_episode`` and ``anchor_frame``
is a candidates dataset: its imagined episodes are grouped by anchor (parent episode, anchor
frame) and shown beside the real context, read from the parent dataset. The parent is
``--parent`` when given, else ``meta/tacodata/lineage.json`` ``parents[0].path`` (tried as
stored, then beside the dataset), the dataset ``imagine`` read.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import tacodata.dataset as td
from tacodata.dataset.lineage import stored_parent
from tacodata.errors import TacoError
from viewer.blueprint import AnchorView, EpisodeView, blueprint
from viewer.log import KEPT_COLOR, PRED_COLOR, REJECTED_COLOR, TACTILE, VideoAssets, camera_name, log_episode

APP_ID = "tacodata"


@dataclass
class Candidate:
    episode: int
    seed: int | None
    gain: float | None
    valid: bool | None
    reason: str | None
    kept: bool

    @property
    def verdict(self) -> str:
        if self.valid is None:
            return "not filtered"
        if self.kept:
            return "kept"
        return "valid, not kept" if self.valid else "rejected"

    def label(self) -> str:
        mark = {"kept": "✓", "rejected": "✗"}.get(self.verdict, "·")
        gain = f" g={self.gain:+.3f}" if self.gain is not None and np.isfinite(self.gain) else ""
        return f"{mark} cand {self.episode}{gain}"


@dataclass
class Anchor:
    parent_episode: int
    anchor_frame: int
    candidates: list[Candidate] = field(default_factory=list)


@dataclass
class Plan:
    """The episodes shown as their own tabs, and the anchors shown with their candidates."""

    episodes: list[int]
    anchors: list[Anchor]
    parent: object | None = None  # the parent Dataset, when there are anchors


@dataclass
class Summary:
    path: Path | None
    episodes: list[int]
    anchors: int
    candidates: int
    frames: int
    video_files: int
    video_bytes: int
    entities: list[str]


def _value(row: dict, key: str, kind):
    v = row.get(key)
    return None if v is None else kind(v)


def _lineage_parent(ds):
    """The dataset ``ds`` was made from (see :func:`tacodata.dataset.lineage_parent`), or None
    when its lineage names no parent; a parent named but not found is an error."""

    found = td.lineage_parent(ds)
    if found is not None:
        return td.open(found)
    stored = stored_parent(ds.root)
    if stored is None:
        return None
    raise TacoError(f"{ds.root}: parent dataset {stored} (lineage.json parents[0].path) not found; "
                    f"pass --parent DIR")


def _all_imagined(ds) -> bool:
    return set(ds.episodes_sidecar["source"].to_pylist()) == {"imagined"}


def resolve_parent(ds, parent: Path | str | None):
    """The real dataset the candidates were imagined from: ``parent``, else the lineage chain.

    The chain is followed through ``parents[0].path`` past versions that hold only imagined
    episodes (a filter output's parent is the candidates dataset, whose parent is the real one).
    """

    if parent is not None:
        return td.open(parent)
    current, seen = ds, {ds.root.resolve()}
    while True:
        found = _lineage_parent(current)
        if found is None:
            raise TacoError(f"{ds.root}: a candidates dataset without a real parent in "
                            f"{ds.sidecar_path('lineage.json')}; "
                            f"pass --parent DIR (the dataset the candidates were imagined from)")
        if found.root.resolve() in seen:
            raise TacoError(f"{ds.root}: the lineage chain loops at {found.root}; pass --parent DIR")
        seen.add(found.root.resolve())
        if not _all_imagined(found):
            return found
        current = found


def verdict_rows(verdicts: Path | str, num_episodes: int, where) -> dict[int, dict]:
    """A filter output's ``meta/tacodata/verdicts.parquet`` as {candidate_index: row}."""

    vds = td.open(verdicts)
    table = vds.sidecar("verdicts")
    where_v = vds.sidecar_path("verdicts")
    if table is None:
        raise TacoError(f"{verdicts}: no {where_v.relative_to(vds.root)} (is it the output of tacodata filter?)")
    if "candidate_index" not in table.column_names:
        raise TacoError(f"{where_v}: missing column candidate_index")
    rows = {int(r["candidate_index"]): r for r in table.to_pylist()}
    bad = [i for i in rows if not 0 <= i < num_episodes]
    if bad:
        raise TacoError(f"{where_v}: candidate_index {bad[0]} is not an episode "
                        f"of {where} ({num_episodes} episodes); were these verdicts made from it?")
    return rows


def plan(ds, episodes: list[int] | None = None, parent: Path | str | None = None,
         verdicts: Path | str | None = None) -> Plan:
    """Split the chosen episodes into real ones and imagined ones grouped by anchor.

    ``verdicts``: a filter output whose ``verdicts.parquet`` gives each candidate of ``ds`` its
    ``valid``, ``reason``, ``gain`` and ``kept``. Without it, ``kept`` is the sidecar's ``kept``
    if present, else ``valid`` (a filter output holds only kept candidates).
    """
    side = ds.episodes_sidecar
    chosen = list(range(ds.num_episodes)) if not episodes else list(dict.fromkeys(int(e) for e in episodes))
    for e in chosen:
        if not 0 <= e < ds.num_episodes:
            raise TacoError(f"{ds.root}: no episode {e} (dataset has {ds.num_episodes}, 0..{ds.num_episodes - 1})")
    rows = side.to_pylist()
    if verdicts is not None:
        for i, v in verdict_rows(verdicts, ds.num_episodes, ds.root).items():
            rows[i].update({k: v[k] for k in ("valid", "reason", "gain", "kept") if k in v})
    is_cand = "parent_episode" in side.column_names and "anchor_frame" in side.column_names
    real, groups = [], {}
    for e in chosen:
        row = rows[e]
        if is_cand and row["source"] == "imagined" and row.get("parent_episode") is not None:
            key = (int(row["parent_episode"]), int(row["anchor_frame"]))
            valid = _value(row, "valid", bool)
            kept = bool(row["kept"]) if row.get("kept") is not None else bool(valid)
            groups.setdefault(key, Anchor(*key)).candidates.append(Candidate(
                e, _value(row, "seed", int), _value(row, "gain", float), valid, _value(row, "reason", str), kept))
        else:
            real.append(e)
    anchors = [groups[k] for k in sorted(groups)]
    parent_ds = None
    if anchors:
        parent_ds = resolve_parent(ds, parent)
        for a in anchors:
            if not 0 <= a.parent_episode < parent_ds.num_episodes:
                raise TacoError(f"{ds.root}: candidate {a.candidates[0].episode} has parent_episode "
                                f"{a.parent_episode}, but {parent_ds.root} has {parent_ds.num_episodes} episodes")
            length = int(parent_ds.lengths[a.parent_episode])
            if not 0 <= a.anchor_frame < length:
                raise TacoError(f"{ds.root}: candidate {a.candidates[0].episode} has anchor_frame {a.anchor_frame} "
                                f"outside parent episode {a.parent_episode} ({length} frames)")
    return Plan(real, anchors, parent_ds)


def _view(ds, prefix: str, name: str, logged: dict) -> EpisodeView:
    return EpisodeView(prefix=prefix, name=name, cameras=logged["cameras"], tactile=bool(logged["series"]),
                       progress=logged["progress"], advantage=logged["advantage"], events=bool(logged.get("events")))


def _expected_view(ds, prefix: str, name: str, episode: int, anchors=None) -> EpisodeView:
    """The view of an episode before logging it (the blueprint must go first into the file)."""
    side = ds.episodes_sidecar
    onset = side["failure_onset"][episode].as_py()
    onset = -1 if onset is None else int(onset)
    has_anchor = anchors is not None and "episode_index" in anchors.column_names and \
        episode in set(anchors["episode_index"].to_pylist())
    return EpisodeView(
        prefix=prefix, name=name,
        cameras=[f"{prefix}/camera/{camera_name(c)}" for c in ds.camera_keys],
        tactile=TACTILE in ds.features,
        progress="progress" in ds.features or "progress_pred" in ds.features or onset >= 0 or has_anchor,
        advantage="advantage" in ds.features,
        events=onset >= 0 or has_anchor)


def _episode_name(ds, e: int) -> str:
    row = ds.episodes_sidecar.slice(e, 1).to_pylist()[0]
    return f"episode {e} · {row['source']} · {row['outcome']}"


def write_recording(path: Path | str, out: Path | str, *, episodes: list[int] | None = None,
                    parent: Path | str | None = None, verdicts: Path | str | None = None) -> Summary:
    """Write ``out`` (.rrd) for the dataset at ``path``; refuses to overwrite an existing file."""

    out = Path(out)
    if out.suffix != ".rrd":
        raise TacoError(f"{out}: the recording file must end in .rrd")
    if out.exists():
        raise TacoError(f"{out}: already exists (choose another --save path or remove it)")
    if not out.parent.is_dir():
        raise TacoError(f"{out.parent}: directory does not exist")
    ds = td.open(path)
    if not ds.camera_keys and TACTILE not in ds.features:
        raise TacoError(f"{ds.root}: nothing to show (no camera and no {TACTILE})")
    p = plan(ds, episodes, parent, verdicts)
    anchors_table = ds.sidecar("anchors")
    parent_anchors = p.parent.sidecar("anchors") if p.parent is not None else None

    # Views first: the blueprint goes into the file before the data.
    ep_views = [_expected_view(ds, f"/episode_{e}", _episode_name(ds, e), e, anchors_table) for e in p.episodes]
    anchor_views = []
    for a in p.anchors:
        root = f"/anchor_{a.parent_episode}_{a.anchor_frame}"
        real = _expected_view(p.parent, f"{root}/real", f"real ep {a.parent_episode}", a.parent_episode,
                              parent_anchors)
        real.progress = True  # the anchor marker and the candidates' progress_pred go on its progress plot
        cands = [_expected_view(ds, f"{root}/candidate_{c.episode}", c.label(), c.episode) for c in a.candidates]
        anchor_views.append(AnchorView(f"anchor: ep {a.parent_episode} @ frame {a.anchor_frame} "
                                       f"({len(a.candidates)} candidates)", real, cands))

    import rerun as rr

    rec = rr.RecordingStream(APP_ID, recording_id=str(uuid.uuid4()))
    with td.staged_path(out) as tmp:  # renamed into place when complete
        try:
            rec.save(tmp, default_blueprint=blueprint(ep_views, anchor_views, fps=ds.fps))
            rec.send_recording_name(f"{ds.root.name}")
            shown: dict[Path, set[int]] = {ds.root.resolve(): set(p.episodes)}
            shown[ds.root.resolve()] |= {c.episode for a in p.anchors for c in a.candidates}
            if p.parent is not None:
                shown.setdefault(p.parent.root.resolve(), set()).update(a.parent_episode for a in p.anchors)
            assets = VideoAssets(rec, shown)
            frames = 0
            for e in p.episodes:
                logged = log_episode(rec, ds, e, f"/episode_{e}", assets, anchors=anchors_table,
                                     title=_episode_name(ds, e))
                frames += logged["frames"]
            for a, view in zip(p.anchors, anchor_views, strict=True):
                root = f"/anchor_{a.parent_episode}_{a.anchor_frame}"
                logged = log_episode(
                    rec, p.parent, a.parent_episode, f"{root}/real", assets, anchors=parent_anchors,
                    title=f"real context: episode {a.parent_episode}, anchor at frame {a.anchor_frame}")
                rec.log(f"{root}/real/progress/anchor", rr.SeriesPoints(names="this anchor", colors=(0, 0, 0),
                                                                         markers="asterisk", marker_sizes=10.0),
                        static=True)
                _mark_anchor(rec, p.parent, a, root)
                frames += logged["frames"]
                for c, cview in zip(a.candidates, view.candidates, strict=True):
                    facts = (f"* **verdict**: {c.verdict}\n* **reason**: {c.reason or '-'}\n"
                             f"* **gain**: {'-' if c.gain is None else f'{c.gain:+.4f}'}\n* **seed**: {c.seed}\n"
                             f"* **anchor**: parent episode {a.parent_episode}, frame {a.anchor_frame} "
                             f"(candidate frame 0 is the real anchor frame)")
                    logged = log_episode(rec, ds, c.episode, cview.prefix, assets, offset=a.anchor_frame,
                                         extra_info=facts, title=f"candidate {c.episode}: {c.verdict}")
                    color = KEPT_COLOR if c.kept else REJECTED_COLOR if c.valid is False else PRED_COLOR
                    if logged["progress"]:
                        rec.log(f"{cview.prefix}/progress/pred", rr.SeriesLines(
                            names=c.label(), colors=color, widths=3.0 if c.kept else 1.0), static=True)
                    frames += logged["frames"]
            rec.flush()
        finally:
            rec.disconnect()
    entities = [v.prefix for v in ep_views] + [f"/anchor_{a.parent_episode}_{a.anchor_frame}" for a in p.anchors]
    return Summary(out, p.episodes, len(p.anchors), sum(len(a.candidates) for a in p.anchors), frames,
                   len(assets.logged), assets.bytes, entities)


def _mark_anchor(rec, parent, a: Anchor, root: str) -> None:
    """The anchor frame as a point on the real context's progress plot."""
    import rerun as rr

    curve = None
    for name in ("progress_pred", "progress"):
        if name in parent.features:
            curve = np.asarray(parent.column(name)[parent.episode_slice(a.parent_episode)], dtype=np.float64)
            break
    value = float(curve[a.anchor_frame]) if curve is not None else 0.0
    rec.send_columns(f"{root}/real/progress/anchor",
                     indexes=[rr.TimeColumn("frame", sequence=[a.anchor_frame]),
                              rr.TimeColumn("time", duration=[a.anchor_frame / parent.fps])],
                     columns=rr.Scalars.columns(scalars=[value]))
