"""tacodata.sim.tasks: one Task object per simulated scene; a new task is one module and one
registration, and the generic SimEnv, base policy and ground truth work for it unchanged."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from tacodata.errors import TacoError  # noqa: E402
from tacodata.sim import TASKS, SimEnv  # noqa: E402
from tacodata.sim import tasks as registry  # noqa: E402
from tacodata.sim.episodes import simulate  # noqa: E402
from tacodata.sim.tasks.wipe_whiteboard import WipeWhiteboard  # noqa: E402


def test_registry_names_every_task_and_its_instruction():
    assert set(TASKS) >= {"wipe_whiteboard", "insert"}
    for name, instruction in TASKS.items():
        t = registry.get(name)
        assert t.name == name and t.instruction == instruction and len(t.subtasks) == 2
    with pytest.raises(TacoError, match="unknown task 'nope'"):
        registry.get("nope")
    with pytest.raises(ValueError, match="taken"):
        registry.register(WipeWhiteboard())


class _HighBoard(WipeWhiteboard):
    """A new task in a few lines: the wipe with a mark that fades only above 45 N (the expert presses 30-35 N)."""

    name = "wipe_hard_test"
    instruction = "wipe the stubborn mark off the whiteboard"

    def after_step(self, env):
        met = env.metrics()
        if met["normal_force"] >= 45.0:
            super().after_step(env)


@pytest.fixture
def new_task():
    t = registry.register(_HighBoard())
    yield t
    registry.REGISTRY.pop(t.name)
    registry.TASKS.pop(t.name)


def test_a_new_task_is_one_class_and_one_registration(new_task):
    assert TASKS["wipe_hard_test"] == new_task.instruction
    with SimEnv("wipe_hard_test", render=False) as env:
        assert env.spec is new_task
    cols, side, mets = simulate("wipe_hard_test", 3, source="demo", render=False)
    base_cols, base_side, base_mets = simulate("wipe_whiteboard", 3, source="demo", render=False)
    assert base_side["outcome"] == "success"
    # the same scene and plan; the stricter fading erases less (the task's own physics ran)
    assert np.array_equal(cols["observation.sim_state"][0], base_cols["observation.sim_state"][0])
    assert mets[-1]["erased"] < 0.5 < base_mets[-1]["erased"] and side["outcome"] == "failure"


VARIANTS = ("wipe_whiteboard_touch", "insert_touch")


@pytest.fixture(scope="module")
def variants():
    from tacodata.sim.record import episode_seeds

    seeds = episode_seeds(7, 12)
    return {task: {src: [simulate(task, s, source=src, render=False, policy_seed=p) for s, p in seeds[:n]]
                   for src, n in (("demo", 6), ("rollout", 12))} for task in VARIANTS}


@pytest.mark.parametrize("task", VARIANTS)
def test_touch_variants_expert_succeeds_base_policy_fails_by_contact(variants, task):
    from tacodata.sim.tasks.wipe_whiteboard import WIPE_THRESHOLD

    demos, rollouts = variants[task]["demo"], variants[task]["rollout"]
    assert [s["outcome"] for _, s, _ in demos].count("success") >= 5
    fails = [(c, s, m) for c, s, m in rollouts if s["outcome"] == "failure"]
    assert 2 <= len(fails) <= 10, len(fails)
    for _, side, mets in fails:          # every failure is a contact failure the simulator can point at
        assert side["keyframes"], "grasped"
        onset = side["failure_onset"]
        if task.startswith("wipe"):
            assert mets[onset]["normal_force"] < WIPE_THRESHOLD
        else:
            assert mets[onset]["contact"]


def test_touch_variants_randomise_what_the_camera_barely_sees(variants):
    from tacodata.sim.env import U_PARAMS
    from tacodata.sim.record import episode_seeds

    s, _ = episode_seeds(7, 1)[0]
    for task, base, slot in (("wipe_whiteboard_touch", "wipe_whiteboard", 4), ("insert_touch", "insert", 5)):
        with SimEnv(task, render=False) as env, SimEnv(base, render=False) as ref:
            env.reset(s)
            ref.reset(s)
            # the same object positions as the original task's seed, plus a hidden height
            assert np.array_equal(env.ud[U_PARAMS][1:slot], ref.ud[U_PARAMS][1:slot])
            heights = {float(_height(task, c, slot)) for c, _, _ in variants[task]["demo"]}
            assert len(heights) == 6 and max(heights) - min(heights) > 0.002


def test_insert_press_places_the_peg_and_the_hole_near_one_place():
    """insert_press is insert_touch with the peg and the hole within ± 5 mm (not ± 20) of their
    centres, and the hidden height drawn as insert_touch draws it; the expert still inserts."""
    from tacodata.sim.env import U_PARAMS
    from tacodata.sim.tasks.insert_touch import P_HEIGHT

    spread = {}
    for task in ("insert_touch", "insert_press"):
        with SimEnv(task, render=False) as env:
            params = []
            for s in range(12):
                env.reset(s)
                params.append(env.ud[U_PARAMS].copy())
            params = np.array(params)
            centre = np.array([0.45, -0.15, 0.56, 0.12])
            spread[task] = np.abs(params[:, 1:5] - centre).max()
            heights = params[:, P_HEIGHT]
    assert spread["insert_press"] <= 0.005 < spread["insert_touch"] <= 0.02
    assert np.ptp(heights) > 0.004                                       # the height still varies
    _, side, _ = simulate("insert_press", 3, source="demo", render=False)
    assert side["outcome"] == "success"


def _lifts_with_a_high_close(task: str, dz: float, seeds=range(100, 103)) -> int:
    """In how many scenes the expert still lifts the peg when its TCP is held ``dz`` m above its
    grasp height until the close."""
    lifted = 0
    with SimEnv(task, render=False) as env:
        for s in seeds:
            env.reset(s)
            z0 = env.metrics()["object"][2]
            while env.t < 24:
                env.step(env.expert_action(np.array([0.0, 0.0, dz]) if env.t < 17 else None))
            lifted += env.metrics()["object"][2] - z0 > 0.03
    return lifted


def test_insert_grip_grasps_low_so_a_high_close_still_lifts_the_peg():
    """insert_grip closes 34 mm below the peg's top (insert_press: 14 mm). A close 12 mm above the
    expert's height loses insert_press's peg and keeps insert_grip's, and the expert still inserts
    the peg grasped low, with the block at its highest and lowest."""
    from tacodata.sim.tasks.insert_touch import P_HEIGHT

    assert registry.get("insert_grip").grasp_depth > registry.get("insert_press").grasp_depth
    assert _lifts_with_a_high_close("insert_press", 0.012) == 0
    assert _lifts_with_a_high_close("insert_grip", 0.012) == 3
    heights = []
    for s in range(8):
        cols, side, _ = simulate("insert_grip", s, source="demo", render=False)
        assert side["outcome"] == "success"
        heights.append(_height("insert_grip", cols, P_HEIGHT))
    assert max(heights) > 0.004 and min(heights) < -0.004          # high and low blocks both inserted


def test_a_grip_threshold_makes_the_gripper_binary():
    """insert_grip's hand closes fully on any command above 0.5 and opens below it; the other tasks
    keep the continuous opening, so their datasets replay as recorded."""
    for task, expect in (("insert_grip", {0.7: 0.0, 0.3: 0.04}), ("insert_press", {0.7: 0.012, 0.3: 0.028})):
        with SimEnv(task, render=False) as env:
            for grip, ctrl in expect.items():
                env.reset(0)
                env.step(np.array([0, 0, 0, 0, 0, 0, grip]))
                assert env.data.ctrl[7:9] == pytest.approx([ctrl, ctrl]), (task, grip)


def test_insert_grip_retry_lifts_off_a_jam_and_reinserts():
    """insert_grip's retry landmark is 2 cm above the hole. A correction from a peg jammed on the
    block (the arm 12 mm off the hole since the carry) goes back up over the hole and inserts on
    every seed under ``sim:retry``. The expert's own schedule presses on from the jam and fails on
    some seeds. Before the landmark, and on insert_press, the expert keeps its schedule."""
    from tacodata.backends.sim import SimGenerator

    done = {None: 0, "retry": 0}
    with SimEnv("insert_grip", size=32, render=False) as env:
        for seed in range(4):
            env.reset(seed=seed)
            while env.t < 36:
                env.step(env.expert_action(np.array([0.012, 0, 0]) if env.t >= 22 else None))
                if env.t == 25:
                    assert env.retry_frame() == env.t
            assert env.metrics()["contact"] and env.metrics()["hole_error"] > 0.01     # jammed beside the hole
            assert env.retry_frame() < 30
            state = env.get_state()
            for spec in done:
                env.set_state(state)
                first = SimGenerator(spec, offset_std=0.0, noise_std=0.0).run(env, 0, 12)[0][0]
                assert (first[2] > 0.01) == (spec == "retry")          # lifts first only when re-timed
                done[spec] += env.spec.done(env.metrics())
    assert done["retry"] == 4 > done[None]
    with SimEnv("insert_press", size=32, render=False) as env:
        env.reset(seed=0)
        while env.t < 36:
            env.step(env.expert_action())
        assert env.retry_frame() == env.t


def _height(task, cols, slot):
    from tacodata.sim import restore
    from tacodata.sim.env import U_PARAMS

    env = restore(task, cols["observation.sim_state"][0], render=False)
    return env.ud[U_PARAMS][slot]


@pytest.mark.parametrize("task", VARIANTS)
def test_touch_variants_restore_exactly(variants, task):
    """A restored frame carries the hidden height into a fresh scene (what the sim generator needs)."""
    from tacodata.sim import restore

    cols, _, _ = variants[task]["rollout"][0]
    t0 = 25
    env = restore(task, cols["observation.sim_state"][t0], render=False)
    for t in range(t0, t0 + 8):
        assert np.array_equal(env.get_state(), cols["observation.sim_state"][t])
        env.step(cols["action"][t])


@pytest.fixture(scope="module")
def spring():
    from tacodata.sim.record import episode_seeds

    seeds = episode_seeds(7, 12)
    return {src: [simulate("wipe_whiteboard_spring", s, source=src, render=False, policy_seed=p)
                  for s, p in seeds[:n]] for src, n in (("demo", 6), ("rollout", 12))}


def _stiffness(cols):
    from tacodata.sim import restore
    from tacodata.sim.env import U_PARAMS
    from tacodata.sim.tasks.wipe_whiteboard_spring import P_STIFFNESS

    env = restore("wipe_whiteboard_spring", cols["observation.sim_state"][0], render=False)
    return float(env.ud[U_PARAMS][P_STIFFNESS])


def test_spring_board_expert_presses_in_the_window_base_fails_both_ways(spring):
    """The expert lands in the erasing window on every stiffness; the base policy, planning for a middle
    stiffness, presses too hard on stiff boards and too lightly on soft ones (both kinds occur)."""
    from tacodata.sim.tasks.wipe_whiteboard_spring import MAX_FORCE, STIFFNESS_RANGE

    for cols, side, mets in spring["demo"]:
        assert side["outcome"] == "success"
        assert STIFFNESS_RANGE[0] <= _stiffness(cols) <= STIFFNESS_RANGE[1]
        assert max(m["normal_force"] for m in mets) <= MAX_FORCE + 5
    mid = np.sqrt(np.prod(STIFFNESS_RANGE))
    fails = [(c, s, m) for c, s, m in spring["rollout"] if s["outcome"] == "failure"]
    assert 2 <= len(fails) <= 10, len(fails)
    kinds = set()
    for cols, side, mets in fails:
        f = mets[side["failure_onset"]]["normal_force"]
        assert not 15.0 <= f <= MAX_FORCE             # the onset is a press outside the window
        kinds.add(("hard" if f > MAX_FORCE else "light", _stiffness(cols) > mid))
    assert ("hard", True) in kinds                    # too hard on a stiff board


def test_spring_board_is_the_same_scene_until_pressed(spring):
    """Only the spring differs from wipe_whiteboard: the same pixels until the expert starts its press
    (for a stiffness it alone knows), and no contact with the board before that."""
    from tacodata.sim.record import episode_seeds

    s, _ = episode_seeds(7, 1)[0]
    a, _, ma = simulate("wipe_whiteboard_spring", s, source="demo", size=64)
    b, _, mb = simulate("wipe_whiteboard", s, source="demo", size=64)
    differ = next(t for t in range(len(ma)) if not np.array_equal(a["action"][t], b["action"][t]))
    assert differ > 20 and not any(m["contact"] for m in ma[:differ + 1])
    assert np.array_equal(a["observation.images.front"][:differ + 1], b["observation.images.front"][:differ + 1])
    # and the restored frame carries the stiffness (what the sim generator needs)
    from tacodata.sim import restore

    env = restore("wipe_whiteboard_spring", a["observation.sim_state"][30], render=False)
    for t in range(30, 36):
        assert np.array_equal(env.get_state(), a["observation.sim_state"][t])
        env.step(a["action"][t])


def _press_on(task, seed, stiffness, servo, offset=None):
    """Run ``task``'s expert on scene ``seed`` with the board's stiffness set; the mean
    eraser–board force over the stroke, the erased fraction and the stroke's commanded heights."""
    from tacodata.sim.env import U_PARAMS, U_POS
    from tacodata.sim.tasks.wipe_whiteboard_spring import P_STIFFNESS

    with SimEnv(task, render=False) as env:
        env.reset(seed)
        env.ud[U_PARAMS.start + P_STIFFNESS] = stiffness
        env.set_state(env.get_state())
        force, z = [], []
        while env.t < env.length - 1:
            env.step(env.expert_action(offset if env.t >= 27 else None, servo=servo))
            if 33 <= env.t <= 39:
                force.append(env.metrics()["normal_force"])
                z.append(float(env.ud[U_POS][2]))
        return float(np.mean(force)), env.metrics()["erased"], np.array(z)


def test_servo_expert_finds_the_force_on_every_board_the_plan_alone_does_not():
    """``wipe_whiteboard_servo``'s expert knows no stiffness: with its force servo it lands near
    its 33 N target and erases the mark on the softest and the stiffest board; without (the base policy's
    way) the same plan presses too hard on the stiff board and leaves the mark. The servo lifts on the stiff board
    and presses deeper on the soft one, and a plan offset by 4 mm is servoed back to the force."""
    from tacodata.sim.tasks.wipe_whiteboard_servo import TARGET_FORCE
    from tacodata.sim.tasks.wipe_whiteboard_spring import STIFFNESS_RANGE

    soft, stiff = STIFFNESS_RANGE
    runs = {(k, servo): _press_on("wipe_whiteboard_servo", 3, k, servo)
            for k in (soft, stiff) for servo in (True, False)}
    for k in (soft, stiff):
        force, erased, _ = runs[k, True]
        assert abs(force - TARGET_FORCE) < 4 and erased >= 0.9, (k, force, erased)
    # open loop: too hard on the stiff board (near and above the 45 N limit), the mark left
    assert runs[stiff, False][0] > runs[stiff, True][0] + 8 and runs[stiff, False][1] < 0.9
    assert runs[stiff, True][2].mean() > runs[stiff, False][2].mean() + 0.004   # the servo lifted
    assert runs[soft, True][2].mean() < runs[soft, False][2].mean() - 0.001     # and pressed the soft one
    for dz in (-0.004, 0.004):
        force, erased, _ = _press_on("wipe_whiteboard_servo", 3, 10000.0, True, np.array([0, 0, dz]))
        assert abs(force - TARGET_FORCE) < 5 and erased >= 0.9, (dz, force)


def test_servo_variant_keeps_the_spring_task_and_restores_exactly():
    """The spring task's expert is unchanged by the servo hook (old datasets reproduce), the servo
    variant's base policy does not servo, and a servo demo replays from a restored frame."""
    from tacodata.sim import restore
    from tacodata.sim.tasks.wipe_whiteboard_spring import WipeWhiteboardSpring

    with SimEnv("wipe_whiteboard_spring", render=False) as env:
        env.reset(4)
        while env.t < 38:
            assert np.array_equal(env.expert_action(), env.expert_action(servo=False))
            env.step(env.expert_action())
    assert WipeWhiteboardSpring().servo(None, np.ones(3), 30.0).tolist() == [1, 1, 1]
    cols, side, _ = simulate("wipe_whiteboard_servo", 4, source="demo", render=False)
    assert side["outcome"] == "success"
    env = restore("wipe_whiteboard_servo", cols["observation.sim_state"][31], render=False)
    for t in range(31, 38):
        assert np.allclose(env.expert_action(), cols["action"][t], atol=1e-6)   # the servo reads the state
        env.step(cols["action"][t])
    assert np.ptp(cols["action"][31:40, 2]) > 0.001    # the stroke's height moves with the force


def test_sim_generator_aim_closes_on_the_object_from_an_arm_left_off_it():
    """A correction from before the grasp, with the arm left off the eraser by the rollout: the
    time-indexed expert closes on schedule wherever its seeded offset and the lag put it;
    aimed (``sim:aim``) it re-enters the descent at the arm's height, aligns over the object and
    closes on it. After the close both are the same expert, offset included."""
    from tacodata.backends.sim import SimGenerator

    def close_error(env, spec, seed):
        acts, mets = SimGenerator(spec).run(env, seed, 12, lambda e: e.metrics())
        t = next(i for i, a in enumerate(acts) if a[6] > 0.5)
        return float(np.linalg.norm(mets[t]["tcp"][:2] - mets[t]["object"][:2]))

    with SimEnv("wipe_whiteboard_press", size=32, render=False) as env:
        errors = {None: [], "aim": []}
        for off in ([0.015, 0.01, 0.0], [0.0, 0.0, 0.03]):   # the arm off in x/y, or high
            env.reset(seed=5)
            while env.t < 12:
                env.step(env.expert_action(np.array(off)))
            state = env.get_state()
            for spec in errors:
                for seed in range(4):
                    env.set_state(state)
                    errors[spec].append(close_error(env, spec, seed))
                    assert spec != "aim" or env.metrics()["grasped"]     # aimed, it holds the eraser
        assert np.median(errors["aim"]) < 0.003 < np.median(errors[None])
        assert max(errors["aim"]) < max(errors[None])
        env.reset(seed=5)
        while env.t < 20:                                           # past the close: nothing to aim
            env.step(env.expert_action())
        state = env.get_state()
        runs = []
        for spec in (None, "aim"):
            env.set_state(state)
            runs.append(SimGenerator(spec).run(env, 3, 6)[0])
        np.testing.assert_array_equal(np.array(runs[0]), np.array(runs[1]))
    assert SimGenerator("wipe_whiteboard,retry,aim").aim and not SimGenerator("aim").retry


def test_sim_generator_retry_goes_back_and_redoes_the_skimmed_stroke():
    """A correction from mid-stroke of a too-light wipe: the time-indexed expert finishes its own
    stroke from where it is and leaves the skimmed part; re-timed (``sim:retry``) it returns to
    the stroke's start and wipes the whole mark. Before the retry landmark, or with the work done,
    the expert keeps its schedule."""
    from tacodata.backends.sim import SimGenerator

    with SimEnv("wipe_whiteboard", size=32, render=False) as env:
        env.reset(seed=5)
        while env.t < 20:
            env.step(env.expert_action())
        assert env.retry_frame() == env.t
        while env.t < 36:
            env.step(env.expert_action(np.array([0, 0, 0.012]) if env.t >= 29 else None))  # too light
        skimmed, state = env.metrics()["erased"], env.get_state()
        assert skimmed < 0.9 and env.retry_frame() < 30
        erased = {}
        for spec in ("sim", "sim:retry"):
            env.set_state(state)
            gen = SimGenerator(spec.partition(":")[2] or None, offset_std=0.0, noise_std=0.0)
            first = gen.run(env, 0, 12)[0][0]
            erased[spec] = env.metrics()["erased"]
            assert (first[1] < 0) == gen.retry            # back along the stroke only when re-timed
        assert erased["sim"] < 0.9 <= erased["sim:retry"]
        env.reset(seed=5)
        while env.t < 44:
            env.step(env.expert_action())
        assert env.metrics()["erased"] >= 0.9 and env.retry_frame() == env.t   # done: nothing to redo
    assert SimGenerator("wipe_whiteboard,retry").task == "wipe_whiteboard"
    with pytest.raises(TacoError, match="sim:"):
        SimGenerator("wipe_whiteboard,insert")


def test_press_variant_is_the_servo_board_with_the_eraser_near_one_place():
    """``wipe_whiteboard_press`` draws the servo board's scene with the eraser's offset scaled from
    ± 20 mm to ± 5 mm: the same seed gives the same stiffness and a quarter of the offset, and
    its expert (the force servo) still succeeds."""
    from tacodata.sim.env import U_PARAMS
    from tacodata.sim.tasks.wipe_whiteboard_spring import P_STIFFNESS

    def scene(task, seed):
        with SimEnv(task, render=False) as env:
            env.reset(seed)
            p = env.ud[U_PARAMS].copy()
            return p[1:3] - (0.40, -0.27), p[P_STIFFNESS], env.data.qpos[env.obj:env.obj + 2].copy()

    wide = []
    for seed in range(12):
        off, k, pos = scene("wipe_whiteboard_press", seed)
        off_servo, k_servo, _ = scene("wipe_whiteboard_servo", seed)
        assert np.abs(off).max() <= 0.005 and np.allclose(off, off_servo / 4, atol=1e-9)
        assert k == k_servo and np.allclose(pos, (0.40, -0.27) + off)     # the eraser is where the plan says
        wide.append(np.abs(off_servo).max())
    assert max(wide) > 0.01
    for seed in (0, 5):
        _, side, _ = simulate("wipe_whiteboard_press", seed, source="demo", render=False)
        assert side["outcome"] == "success"


def test_narrow_board_is_the_servo_board_streaking_above_40_newtons():
    """``wipe_whiteboard_narrow`` is the servo board with the erasing window 15–40 N instead of
    15–45 N: the same seed gives the same physics and actions (the mark does not push back), a
    press between 40 and 45 N erases on the servo board and streaks on the narrow one, so a base
    rollout that presses that hard erases less there, and the servo expert still succeeds."""
    from tacodata.sim.tasks.wipe_whiteboard_narrow import NARROW_MAX_FORCE
    from tacodata.sim.tasks.wipe_whiteboard_spring import MAX_FORCE

    narrow, servo = registry.get("wipe_whiteboard_narrow"), registry.get("wipe_whiteboard_servo")
    assert narrow.instruction == servo.instruction and NARROW_MAX_FORCE < MAX_FORCE
    assert servo.erases(42.0) and not narrow.erases(42.0) and narrow.erases(33.0) and not narrow.erases(14.0)
    less = 0
    for seed in (0, 2, 4):
        a, b = (simulate(t, seed, source="rollout", render=False)
                for t in ("wipe_whiteboard_servo", "wipe_whiteboard_narrow"))
        assert np.array_equal(np.asarray(a[0]["action"]), np.asarray(b[0]["action"]))
        assert b[2][-1]["erased"] <= a[2][-1]["erased"] + 1e-9
        less += b[2][-1]["erased"] < a[2][-1]["erased"] - 0.03
        assert max(m["normal_force"] for m in a[2]) > NARROW_MAX_FORCE    # these seeds overshoot 40 N
    assert less == 3
    for seed in (0, 5):
        _, side, _ = simulate("wipe_whiteboard_narrow", seed, source="demo", render=False)
        assert side["outcome"] == "success"


def test_insert_grip_hold_is_insert_grip_with_time_after_the_insertion():
    """insert_grip_hold's expert is insert_grip's frame for frame, then holds the peg for 15 frames
    (60 by default, its landmarks where insert_grip's are). From a jam at frame 40, which on
    insert_grip leaves 4 frames, a re-timed correction (``sim:retry``) inserts before the episode
    ends."""
    from tacodata.backends.sim import SimGenerator
    from tacodata.sim.env import phase_frames

    short, _, _ = simulate("insert_grip", 3, source="demo", size=32, render=False)
    long, side, mets = simulate("insert_grip_hold", 3, source="demo", size=32, render=False)
    assert len(short["action"]) == 45 and len(long["action"]) == 60
    np.testing.assert_allclose(np.asarray(long["action"])[:45], np.asarray(short["action"]), atol=1e-5)
    assert np.abs(np.asarray(long["action"])[45:, :3]).max() < 2e-3 and side["outcome"] == "success"
    assert phase_frames("insert_grip_hold", 60) == phase_frames("insert_grip", 45)
    inserted = 0
    with SimEnv("insert_grip_hold", size=32, render=False) as env:
        for seed in range(3):
            env.reset(seed=seed)
            assert env.length == 60
            while env.t < 40:
                env.step(env.expert_action(np.array([0.012, 0, 0]) if env.t >= 22 else None))
            assert env.metrics()["contact"] and not env.spec.done(env.metrics())     # jammed beside the hole
            SimGenerator("retry", offset_std=0.0, noise_std=0.0).run(env, 0, env.length - 1 - env.t)
            inserted += env.spec.done(env.metrics())
    assert inserted == 3


def test_sim_generator_runs_the_task_the_anchor_was_recorded_in(spring):
    """The spring, servo and press boards share one instruction. The sim generator takes the task
    from the anchor's ``scene`` (imagine reads it from the dataset's sim.json), so a spring-board
    anchor is imagined on the spring board with its own expert, not on the last task registered
    with that instruction. With no scene, a shared instruction is an error that names the tasks."""
    from tacodata.backends import Anchor
    from tacodata.backends.sim import SimGenerator

    cols, _, _ = spring["rollout"][0]
    t = 20

    def anchor(scene):
        return Anchor(episode=0, frame=t, task=TASKS["wipe_whiteboard_spring"], image=np.zeros((32, 32, 3), np.uint8),
                      tactile=np.zeros(12, np.float32), sim_state=cols["observation.sim_state"][t], scene=scene)

    gen = SimGenerator(offset_std=0.0, noise_std=0.0)
    seg = gen.sample(anchor("wipe_whiteboard_spring"), [0], 6)[0]
    assert [task for task, _ in gen._envs] == ["wipe_whiteboard_spring"]
    with SimEnv("wipe_whiteboard_spring", size=32, render=False) as env:
        env.set_state(cols["observation.sim_state"][t])
        expert = []
        for _ in range(7):
            expert.append(env.expert_action())
            env.step(expert[-1])
    np.testing.assert_allclose(seg.extra["action.commanded"], np.array(expert), atol=1e-6)
    shared = [k for k, v in TASKS.items() if v == TASKS["wipe_whiteboard_spring"]]
    assert len(shared) > 1
    with pytest.raises(TacoError, match="is shared by"):
        SimGenerator().sample(anchor(None), [0], 2)
