"""replay: the MuJoCo FR3 tracks candidates; grasps are not self-collisions; the anchor's scene is
restored from observation.sim_state; an unknown instruction needs --scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tacodata.dataset as td
from tacodata.robot import FR3_HOME
from tacodata.stages.filter import KinematicCheck, commanded_poses
from tacodata.stages.replay import Replayer, replay, replay_pass

from .conftest import assert_user_error
from .conftest import cli as run
from .test_filter import T, candidate, gentle, write


def _track(rep, a, q0=FR3_HOME):
    chk = KinematicCheck(fps=10)
    reason, qs = chk.check(q0, a)
    assert reason is None  # kinematically fine: only the replay sees the scene
    return rep.run(qs, commanded_poses(chk.tcp(q0), a)[:, :3, 3], a[:, 6])


def test_replay_passes_gentle_and_rejects_table_collision():
    rep = Replayer("table", fps=10)
    gentle_a = np.zeros((20, 7))
    gentle_a[:, 0] = 0.003
    down = np.zeros((20, 7))
    down[:, 2] = -0.04  # straight down through the table top
    ok, hit = _track(rep, gentle_a), _track(rep, down)
    assert ok.passed and ok.max_tracking_error < 0.005
    assert not hit.passed and hit.code == "collision" and "with the table" in hit.reason


def test_closed_gripper_segment_passes_replay():
    rep = Replayer("table", fps=10)
    a = np.zeros((15, 7))
    a[:, 0] = 0.003
    a[:, 6] = 1.0  # commanded closed with nothing between the pads: they meet
    res = _track(rep, a)
    assert res.passed, res.reason
    # pads pressed into each other (1 mm each): a grasp while commanded closed, a self-collision when open
    rep.data.qpos[rep.fingers] = -0.001
    rep.mj.mj_forward(rep.model, rep.data)
    assert rep._step_check(closed=True)[0] is None
    code, what = rep._step_check(closed=False)[0]
    assert code == "self-collision" and what in ("left_pad with right_pad", "right_pad with left_pad")


@pytest.fixture(scope="module")
def sim_demo(tmp_path_factory):
    from tacodata.sim import generate

    return generate("wipe_whiteboard", tmp_path_factory.mktemp("replay") / "sim", demos=1, rollouts=0, seed=3,
                    size=32, length=30, workers=1, progress=False)


def _candidates(sim, out, frames, *, down=False, tactile=None, label_error=None):
    """Windows of the demo as imagined candidates (their recorded actions), with lineage to ``sim``;
    ``tactile`` corrupts each window's tactile; ``label_error`` (7,) is added to the actions, and
    the recorded ones are kept as ``action.commanded`` (what the sim generator writes)."""
    state, act, tac = (sim.column(c) for c in ("observation.state", "action", "observation.tactile"))
    eps = []
    for f in frames:
        sl = slice(f, f + 9)
        a = act[sl].copy()
        if down:
            a[:, 2] -= 0.03
        x = tac[sl] if tactile is None else tactile(tac[sl].copy())
        cols = {"observation.state": state[sl], "action": a, "observation.tactile": x}
        if label_error is not None:
            cols["action"], cols["action.commanded"] = (a + label_error).astype(np.float32), a
        eps.append(td.Episode(cols,
                              sim.episode_task(0),
                              {"source": "imagined", "parent_episode": 0, "anchor_frame": f, "seed": f,
                               "anchor_state": state[f].tolist(), "anchor_progress": 0.0}))
    feats = {k: sim.features[k] for k in ("observation.state", "action", "observation.tactile")}
    if label_error is not None:
        feats["action.commanded"] = sim.features["action"]
    return td.append_episodes(None, eps, out, stage="imagine", fps=10, features=feats, robot_type="fr3",
                              sidecars={"robot.json": sim.robot}, parents=[sim])


def test_replay_restores_the_anchor_scene_with_the_held_object(sim_demo, tmp_path):
    closed = np.flatnonzero(sim_demo.column("action")[:, 6] > 0.5)
    frames = [int(closed[2]), int(closed[6])]  # holding the eraser
    cands = _candidates(sim_demo, tmp_path / "cands", frames)
    doc = replay(cands)
    assert doc["scene"].startswith("the anchors' scenes restored")
    assert all(r["scene"] == "restored" for r in doc["candidates"])
    assert doc["passed"] == 2, doc["candidates"]
    down = _candidates(sim_demo, tmp_path / "down", frames, down=True)
    bad = replay(down)
    assert bad["passed"] == 0 and set(bad["failures"]) <= {"collision", "tracking", "no joint trajectory"}
    summary = replay_pass(cands)
    assert summary == {"rate": 1.0, "n": 2, "passed": 2, "failures": {}, "scene": doc["scene"]}
    # the tactile check ran on both and found the recorded physics
    assert doc["tactile_check"]["checked"] == 2 and doc["tactile_check"]["mismatched"] == 0
    assert all(r["tactile"] == "consistent" and r["tactile_max_error"] < 1e-4 for r in doc["candidates"])


def test_tactile_check_replays_the_commands_that_made_the_candidate(sim_demo, tmp_path):
    """With ``action.commanded`` (the generator's executed commands) the tactile is checked against
    their physics, not against the labelling model's actions."""
    closed = np.flatnonzero(sim_demo.column("action")[:, 6] > 0.5)
    err = np.array([0, 0, 0.002, 0, 0, 0, 0], np.float32)  # labels 2 mm off in z
    doc = replay(_candidates(sim_demo, tmp_path / "c", [int(closed[2])], label_error=err))
    assert doc["tactile_check"]["actions"] == "action.commanded" and doc["tactile_check"]["mismatched"] == 0
    assert doc["candidates"][0]["tactile"] == "consistent"


def _swap(x):
    x[1:] = np.concatenate([x[1:, 6:], x[1:, :6]], axis=1)
    return x


def _reverse(x):
    x[1:] = x[1:][::-1]
    return x


def _spike(x):
    x[4, 2] += 0.5 * 30.0  # left.fz, half its range (about 30 N in wipe data) at frame 4
    return x


@pytest.mark.parametrize("corrupt", [_swap, _reverse, _spike], ids=["swapped fingers", "time reversal", "spike"])
def test_tactile_that_the_physics_does_not_make_fails_replay(sim_demo, tmp_path, corrupt):
    """The pads' wrench, replayed from the anchor's state with the candidate's actions, disagrees
    with a swapped, reversed or spiked tactile stream while the eraser is held."""
    closed = np.flatnonzero(sim_demo.column("action")[:, 6] > 0.5)
    frames = [int(closed[2]), int(closed[6])]
    doc = replay(_candidates(sim_demo, tmp_path / "c", frames, tactile=corrupt))
    assert doc["passed"] == 0 and doc["failures"] == {"tactile mismatch": 2}, doc["candidates"]
    assert doc["tactile_check"]["mismatched"] == 2
    for r in doc["candidates"]:
        assert r["code"] == "tactile mismatch" and r["tactile"] == "mismatch" and r["tactile_max_error"] > 0.05
        frame = int(r["reason"].split(" at frame ")[1].split()[0])
        assert frame >= 1  # frame 0, the real anchor frame, is never judged
        if corrupt is _spike:
            assert frame == 4 and r["reason"].startswith("tactile mismatch: left.fz at frame 4")


def test_calibrate_tactile_on_real_episodes(sim_demo, tmp_path):
    from tacodata.errors import TacoError
    from tacodata.stages.replay import TACTILE_TOL, calibrate_tactile

    with pytest.raises(TacoError, match="observation.sim_state"):  # nothing to re-simulate
        calibrate_tactile(_candidates(sim_demo, tmp_path / "c", [3]))

    doc = calibrate_tactile(sim_demo, horizon=8)
    assert doc["schema"] == "tacodata.replay.tactile-consistency" and doc["version"] == 1
    assert doc["source"]["windows"] == {"demo": len(range(0, 30 - 8, 3))}
    assert doc["max_error"] < 1e-4 < TACTILE_TOL == doc["tolerance"]  # the simulator reproduces its episodes
    assert len(doc["quantiles"]["max"]) == 12 and len(doc["scale"]) == 12


def test_replay_cli_report_and_unknown_instruction(tmp_path):
    rng = np.random.default_rng(0)
    down = np.zeros((T, 7), np.float32)
    down[:, 2] = -0.045
    cands = write(tmp_path, [candidate(gentle(rng), seed=0), candidate(down, seed=1)])  # instruction "wipe"
    res = run("replay", cands.root, "--report", tmp_path / "r.json")
    assert_user_error(res, "'wipe' is not a simulated task's", "--scene")
    assert not (tmp_path / "r.json").exists()
    res = run("replay", cands.root, "--scene", "table", "--report", tmp_path / "r.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["replayed"] == 2 and doc["passed"] == 1 and doc["replay_pass_rate"] == 0.5
    assert doc["scene"].startswith("the arm and the table alone")
    # no restored scene: the tactile check says it did not run, for every candidate
    assert doc["tactile_check"]["checked"] == 0 and doc["tactile_check"]["note"].startswith("did not run")
    assert all(r["tactile"] == "not checked" and r["tactile_note"] == "no restored scene" for r in doc["candidates"])
    assert "did not run" in res.stdout
    assert doc["candidates"][0]["passed"] and doc["candidates"][1]["code"] == "collision"
    assert doc["failures"] == {"collision": 1}
    assert_user_error(run("replay", cands.root, "--scene", "table", "--report", tmp_path / "r.json"),
                      "already exists")
    assert_user_error(run("replay", cands.root, "--scene", "kitchen"), "--scene 'kitchen'")
    assert_user_error(run("replay", cands.root, "--scene", "table", "--sample", "0"), "--sample")
    assert_user_error(run("replay", cands.root, "--scene", "table", "--tactile-tol", "0", "--report",
                          tmp_path / "t.json"), "tactile tolerance")
    assert not (tmp_path / "t.json").exists()


def test_a_shared_instruction_needs_the_recorded_task():
    """The spring, servo and press boards share an instruction: replay takes the scene from the
    dataset's sim.json (passed as ``scene``) and refuses to guess without it."""
    from tacodata.errors import TacoError
    from tacodata.sim import TASKS
    from tacodata.stages.replay import scene_of

    text = TASKS["wipe_whiteboard_spring"]
    assert scene_of(text, "wipe_whiteboard_servo") == "wipe_whiteboard_servo"
    assert scene_of(TASKS["wipe_whiteboard"], None) == "wipe_whiteboard"
    with pytest.raises(TacoError, match="shared by wipe_whiteboard_spring, wipe_whiteboard_servo"):
        scene_of(text, None)
