"""replay: execute candidates' joint trajectories on the MuJoCo FR3 (the paper's Replay Pass).

Each sampled candidate's joint trajectory (the filter's continuous IK solution of its commanded
TCP trajectory, from the anchor's recorded configuration) is tracked in the simulated table
scene by the FR3's position-controlled joints, one frame per 1/fps s. A candidate passes when

- the TCP stays within ``tol_tracking`` (m) of its commanded position at every frame, and
- no arm geometry (links, hand, fingers) touches the table or the floor, and no two arm parts
  that do not touch at the home pose touch each other.

The replay scene enables collisions for the arm's links, which the data-collection scene leaves
visual-only.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tacodata.errors import TacoError

SUBSTEPS_PER_SECOND = 500  # the scene's 2 ms timestep


@dataclass
class ReplayResult:
    passed: bool
    reason: str
    max_tracking_error: float
    frames: np.ndarray | None = None


class Replayer:
    """A replay scene for one task (its objects included), reused across candidates."""

    def __init__(self, task: str = "wipe_whiteboard", *, fps: int = 10, tol_tracking: float = 0.02,
                 render_size: int = 0):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        from tacodata.robot import FR3_HOME
        from tacodata.sim.scene import scene_xml

        self.mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(scene_xml(task, max(64, render_size)))
        self.data = mujoco.MjData(self.model)
        self.fps, self.tol = fps, tol_tracking
        m = self.model
        self.substeps = max(1, round(SUBSTEPS_PER_SECOND / fps))
        self.arm_q = np.array([m.joint(f"fr3_joint{i}").qposadr[0] for i in range(1, 8)])
        self.fingers = np.array([m.joint(f"{s}_finger").qposadr[0] for s in ("left", "right")])
        self.tcp = m.site("tcp").id
        arm_bodies = {m.body(f"fr3_link{i}").id for i in range(1, 8)} | {
            m.body(n).id for n in ("hand", "left_finger", "right_finger", "left_pad", "right_pad")}
        self.arm_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] in arm_bodies}
        for g in self.arm_geoms:  # make every arm part collide (the data scene keeps links visual-only)
            m.geom_contype[g], m.geom_conaffinity[g] = 2, 2
        self.ground = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("table", "floor")}
        for g in self.ground:
            m.geom_conaffinity[g] |= 2
            m.geom_contype[g] |= 2
        self._excluded = set()
        self._reset(FR3_HOME, 0.0)
        self._excluded = {pair for pair, _ in self._contacts()
                          if pair[0] in self.arm_geoms and pair[1] in self.arm_geoms}
        self.renderer = mujoco.Renderer(m, render_size, render_size) if render_size else None

    def _reset(self, q0: np.ndarray, grip: float) -> None:
        mj, m, d = self.mj, self.model, self.data
        mj.mj_resetData(m, d)
        d.qpos[self.arm_q] = q0
        d.qpos[self.fingers] = 0.04 * (1 - grip)
        d.ctrl[:7] = q0
        d.ctrl[7:9] = 0.04 * (1 - grip)
        mj.mj_forward(m, d)

    def _contacts(self):
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            pair = tuple(sorted((int(c.geom1), int(c.geom2))))
            yield pair, float(c.dist)

    def _collision(self) -> str | None:
        m = self.model
        for (g1, g2), dist in self._contacts():
            if dist > 0:
                continue
            a1, a2 = g1 in self.arm_geoms, g2 in self.arm_geoms
            if (a1 and g2 in self.ground) or (a2 and g1 in self.ground):
                arm, ground = (g1, g2) if a1 else (g2, g1)
                name = self.mj.mj_id2name(m, self.mj.mjtObj.mjOBJ_GEOM, ground)
                return f"collision: {self._body(arm)} with the {name}"
            if a1 and a2 and (g1, g2) not in self._excluded:
                return f"self-collision: {self._body(g1)} with {self._body(g2)}"
        return None

    def _body(self, geom: int) -> str:
        return self.mj.mj_id2name(self.model, self.mj.mjtObj.mjOBJ_BODY, int(self.model.geom_bodyid[geom]))

    def run(self, qs: np.ndarray, commanded_tcp: np.ndarray, grip: np.ndarray | None = None,
            render: bool = False) -> ReplayResult:
        """Track joint targets ``qs`` (T, 7); ``commanded_tcp`` (T, 3) is what the TCP should reach."""
        mj, m, d = self.mj, self.model, self.data
        grip = np.zeros(len(qs)) if grip is None else np.clip(np.asarray(grip, float), 0, 1)
        self._reset(qs[0], float(grip[0]))
        frames = [] if render and self.renderer is not None else None
        worst = 0.0
        for s in range(len(qs)):
            if s > 0:
                d.ctrl[:7] = qs[s]
                d.ctrl[7:9] = 0.04 * (1 - grip[s])
                for _ in range(self.substeps):
                    mj.mj_step(m, d)
                    hit = self._collision()
                    if hit:
                        return ReplayResult(False, f"{hit} at frame {s}", worst, self._stack(frames))
            err = float(np.linalg.norm(d.site_xpos[self.tcp] - commanded_tcp[s]))
            worst = max(worst, err)
            if frames is not None:
                self.renderer.update_scene(d, camera="front")
                frames.append(self.renderer.render().copy())
            if err > self.tol:
                return ReplayResult(False, f"tracking: TCP {err * 1000:.1f} mm from its command at frame {s}",
                                    worst, self._stack(frames))
        return ReplayResult(True, "", worst, self._stack(frames))

    @staticmethod
    def _stack(frames):
        return np.stack(frames) if frames else None

    def close(self):
        if self.renderer is not None:
            self.renderer.close()


def replay(cands, *, sample: int | None = None, seed: int = 0, render_dir: Path | None = None,
           tol_tracking: float = 0.02, parent=None, progress=None) -> dict:
    """Replay a sample of candidates; the report of CONTRACT's Replay Pass rate."""
    from tacodata.sim.env import TASKS
    from tacodata.stages.filter import KinematicCheck, Workspace, anchor_context, commanded_poses

    cands.require("action")
    n = cands.num_episodes
    order = np.arange(n)
    if sample is not None:
        if sample < 1:
            raise TacoError(f"--sample must be at least 1, got {sample}")
        order = np.sort(np.random.default_rng(seed).permutation(n)[:sample])
    by_instruction = {v: k for k, v in TASKS.items()}
    q0, _ = anchor_context(cands, parent)
    action_space = (cands.robot or {}).get("action_space", "delta_ee")
    chk = KinematicCheck(fps=cands.fps, workspace=Workspace.parse("-10,10,-10,10,-10,10"))
    actions = cands.column("action")
    scenes: dict[str, Replayer] = {}
    size = 128 if render_dir else 0
    results = []
    if render_dir:
        Path(render_dir).mkdir(parents=True, exist_ok=True)
    try:
        for e in (order if progress is None else progress(order)):
            task = by_instruction.get(cands.episode_task(int(e)), "wipe_whiteboard")
            rep = scenes.get(task) or scenes.setdefault(task, Replayer(task, fps=cands.fps, tol_tracking=tol_tracking,
                                                                        render_size=size))
            act = actions[cands.episode_slice(int(e))]
            reason, qs = chk.check(q0[e], act, action_space)
            row = {"episode_index": int(e), "task": task}
            if reason and not reason.startswith("joint"):
                row.update(passed=False, reason=f"no joint trajectory ({reason})", max_tracking_error_m=None)
            else:
                if len(qs) < len(act):
                    row.update(passed=False, reason=f"no joint trajectory ({reason})", max_tracking_error_m=None)
                else:
                    tcp = commanded_poses(chk.tcp(q0[e]), act, action_space)[:, :3, 3]
                    res = rep.run(qs, tcp, act[:, 6], render=bool(render_dir))
                    row.update(passed=res.passed, reason=res.reason,
                               max_tracking_error_m=round(res.max_tracking_error, 5))
                    if render_dir and res.frames is not None:
                        _write_mp4(Path(render_dir) / f"candidate-{int(e):05d}.mp4", res.frames, cands.fps)
            results.append(row)
    finally:
        for rep in scenes.values():
            rep.close()
    passed = sum(r["passed"] for r in results)
    return {"dataset": str(Path(cands.root).resolve()), "lineage_id": (cands.lineage or {}).get("id"),
            "replayed": len(results), "passed": passed, "replay_pass_rate": passed / max(1, len(results)),
            "tol_tracking_m": tol_tracking, "candidates": results}


def _write_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    from tacodata.dataset.video import VideoWriter

    w = VideoWriter(path, fps, frames.shape[2], frames.shape[1], None)
    try:
        w.write(frames)
    finally:
        w.close()
