"""The emulated rig: the real-time loop (controller.episode.run_episode on RealTimeClock) driving
an emulated Dobot over a pty with the simulated user in wall time, and what a fault does to it."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tahsc.controller.episode import EpisodeConfig, run_episode
from tahsc.rig.demos import default_demos
from tahsc.rig.dobot import WorkspaceBox
from tahsc.rig.dobot.alarms import Alarm
from tahsc.rig.dobot.kinematics import MagicianGeometry
from tahsc.rig.emulated import EmulatedRig
from tahsc.rig.interface import FaultLog, Rig
from tahsc.rig.real import RigGeometry, first_unreachable, task_workspace
from tahsc.rig.simulated_subject import Population, SimulatedSubject
from tahsc.rig.touch import TouchConfig
from tahsc.rig.touch.stub import find_c_compiler
from tahsc.vocabulary import Samples

TIMING_KEYS = {"loop_jitter_p50_ms", "loop_jitter_p99_ms", "loop_jitter_max_ms", "loop_overruns", "loop_ticks"}


@pytest.fixture(scope="module")
def rig():
    r = EmulatedRig("simulated", seed=0)
    yield r
    r.close()


def arm_is_still(rig, seconds: float = 0.15) -> bool:
    a = rig.emulator.pose_mm()
    time.sleep(seconds)
    return rig.emulator.speed_mm_s() == 0.0 and float(np.linalg.norm(rig.emulator.pose_mm() - a)) < 0.01


def at_step(n: int, action):
    def on_step(step, row):
        if step == n:
            action()

    return on_step


def assist(force):
    return lambda obs: np.asarray(force, dtype=float)


# ---- geometry ----------------------------------------------------------------------------------


def test_the_task_fits_the_emulated_workspace():
    demos = default_demos()
    geo = RigGeometry.from_demos(demos)
    box = task_workspace(demos, geo)
    arm = np.concatenate([geo.arm_mm(d.haptic_mm) for d in demos.demos])
    default = WorkspaceBox()
    assert not all(default.contains(p) for p in arm)  # the reason the box is widened (x to 316)
    assert np.all(arm.min(axis=0) - box.lower_mm >= 10.0 - 1e-6)
    assert np.all(box.upper_mm - arm.max(axis=0) >= 10.0 - 1e-6)
    assert np.all(box.lower_mm <= default.lower_mm) and np.all(box.upper_mm >= default.upper_mm)
    assert first_unreachable(demos, geo, workspace=box) is None


def test_the_papers_map_does_not_fit_a_real_magician_and_the_check_names_where():
    demos = default_demos()
    paper = RigGeometry.from_demos(demos, arm_xi=1.5, arm_offset_mm=(230.0, 0.0, 10.0))
    problem = first_unreachable(demos, paper)
    assert problem is not None and problem.startswith("direction +1, demo 0 (of 10), sample ")
    assert "PLAN_INV_LIMIT" in problem and "rear arm (j2) at -0." in problem and "range 0..85" in problem


@pytest.mark.parametrize("spread", [1.0, 2.0])
def test_simulated_subjects_paths_fit_with_a_margin(spread):
    """Every sample of 20 simulated subjects' demonstrations (both directions) is reachable with
    5 deg to spare on every joint under the rig's arm map."""

    narrowed = MagicianGeometry(j1_range_deg=(-85.0, 85.0), j2_range_deg=(5.0, 80.0), j3_range_deg=(-5.0, 90.0))
    pop = Population(seed=0, spread=spread)
    for i in range(1, 21):
        demos = SimulatedSubject(pop.traits(i), seed=i).demonstrations(4)
        geo = RigGeometry.from_demos(demos)
        assert first_unreachable(demos, geo, narrowed) is None, (i, spread)


def test_start_and_goal_are_the_demos_arm_side():
    demos = default_demos()
    geo = RigGeometry.from_demos(demos)
    for d in (1, -1):
        hs, hg, ms, mg = geo.start_goal(d)
        want = demos.start_goal(d)
        assert np.allclose(hs, want[0]) and np.allclose(hg, want[1])
        assert np.linalg.norm(ms - want[2]) < 1.0 and np.linalg.norm(mg - want[3]) < 1.0
    with pytest.raises(ValueError, match="another teleoperation map"):
        RigGeometry.from_demos(demos, offset_mm=(240.0, 0.0, 0.0))


# ---- episodes ----------------------------------------------------------------------------------


def test_an_unassisted_epoch_reaches_both_goals(rig):
    assert isinstance(rig, Rig) and isinstance(rig, FaultLog)  # the engine reads its fault log
    for direction in (1, -1):
        t0 = time.perf_counter()
        res = run_episode(rig, direction, None, EpisodeConfig())
        assert res.outcome == "successful", res.info
        geo = rig.geometry
        goal = geo.start_goal(direction)[3]
        assert np.allclose(geo.to_arm(goal), geo.arm_mm(geo.start_goal(direction)[1]))
        # the episode ended on the reading that reached the goal (task frame) ...
        last = res.samples[-1, Samples.MANIP_POS]
        assert np.linalg.norm(last - goal) < geo.goal_tolerance_mm, (last, goal)
        # ... and the arm was force-stopped then: from the force stop it only braked
        emu = rig.emulator
        stops = [r for r in emu.received() if r.cmd_id == 242 and r.time_s > t0]
        if stops:  # motion was queued at the end (the usual case at speed)
            braking = stops[-1].speed_mm_s ** 2 / (2 * emu.config.force_stop_decel_mm_s2)
            assert np.linalg.norm(emu.pose_mm() - np.array(stops[-1].pose_mm)) <= braking + 1e-6
        else:  # nothing queued: nothing was sent, the arm rests where it was read
            assert np.linalg.norm(geo.to_task(emu.pose_mm()) - last) < geo.goal_tolerance_mm
        assert TIMING_KEYS <= set(res.info)
        assert res.info["loop_ticks"] == res.steps
        assert res.info["loop_jitter_p50_ms"] < 2.0  # robust to a loaded machine
        assert 1.0 < res.duration_s < 6.0


def test_an_alarm_mid_episode_fails_it_and_the_next_one_works(rig):
    res = run_episode(
        rig,
        1,
        assist([0.3, 0.0, 0.0]),
        EpisodeConfig(),
        on_step=at_step(60, lambda: rig.emulator.inject_alarm(Alarm.LIMIT_AXIS2_POS)),
    )
    assert res.outcome == "failed"
    assert "LIMIT_AXIS2_POS" in res.info["fault"]
    assert np.all(rig.user.force_n == 0)
    assert arm_is_still(rig)
    assert rig.emulator.queue_length() == 0
    res = run_episode(rig, 1, None, EpisodeConfig())  # begin_episode clears the fault
    assert res.outcome == "successful", res.info


def test_a_silent_arm_fails_the_episode_and_the_session_survives(rig):
    try:
        res = run_episode(
            rig,
            -1,
            assist([0.3, 0.0, 0.0]),
            EpisodeConfig(),
            on_step=at_step(40, lambda: rig.emulator.set_answering(False)),
        )
    finally:
        rig.emulator.set_answering(True)
    assert res.outcome == "failed"
    assert "Dobot" in res.info["fault"]  # a reply timeout, or the stale pose it leaves, whichever is first
    assert np.all(rig.user.force_n == 0)
    res = run_episode(rig, -1, None, EpisodeConfig())
    assert res.outcome == "successful", res.info


def test_the_apps_estop_is_latched_until_cleared(rig):
    try:
        res = run_episode(
            rig,
            1,
            assist([0.3, 0.0, 0.0]),
            EpisodeConfig(),
            on_step=at_step(30, lambda: threading.Thread(target=rig.estop).start()),
        )
        assert res.outcome == "failed" and "e-stop" in res.info["fault"]
        assert np.all(rig.user.force_n == 0) and arm_is_still(rig)
        res = run_episode(rig, 1, None, EpisodeConfig())
        assert res.outcome == "failed" and "clear_estop" in res.info["fault"]
    finally:
        rig.clear_estop()
    res = run_episode(rig, 1, None, EpisodeConfig())
    assert res.outcome == "successful", res.info


def stall_at(rig, step_n: int, seen: dict, seconds: float = 0.2):
    def stall(step, row):
        if step == step_n:
            seen["force_before"] = rig.user.force_n.copy()
            time.sleep(seconds)  # the loop stalls: no tick for that long
            seen["force_after"] = rig.user.force_n.copy()

    return stall


def test_a_stalled_loop_has_its_force_zeroed_by_the_loop_watchdog(rig):
    seen: dict = {}
    trips = rig.touch.watchdog.trips
    # 90 ms: past the 50 ms force watchdog, short of the arm's 100 ms command hold (a stall past
    # the hold stops the arm, which then catches up at full speed near the emulated arm's joint
    # limit; that case is test_rig_real's stall test)
    res = run_episode(rig, -1, assist([0.5, 0.0, 0.0]), EpisodeConfig(), on_step=stall_at(rig, 30, seen, 0.09))
    assert np.linalg.norm(seen["force_before"]) > 0.4
    assert np.all(seen["force_after"] == 0)  # zeroed during the stall, not after it
    assert rig.touch.watchdog.trips > trips and res.info["loop_watchdog_trips"] > trips
    assert rig.touch.watchdog.trip_latencies_s[trips] <= 0.05 + 0.01  # timeout + one period
    assert res.info["loop_overruns"] >= 1 and res.info["loop_resyncs"] >= 1  # the clock saw it too
    assert res.outcome == "successful", res.info  # not latched here: the loop resumes


def test_a_latched_loop_watchdog_fails_the_stalled_episode():
    rig = EmulatedRig("simulated", seed=1, watchdog_latch=True)
    try:
        seen: dict = {}
        res = run_episode(rig, 1, assist([0.5, 0.0, 0.0]), EpisodeConfig(), on_step=stall_at(rig, 20, seen))
        assert np.all(seen["force_after"] == 0)
        assert res.outcome == "failed" and "loop watchdog" in res.info["fault"]
        assert arm_is_still(rig)
        # rearmed at the start of the next one; on a loaded machine a spontaneous >50 ms stall may
        # trip this latched watchdog again: such an episode is repeated, as the engine would
        for _ in range(3):
            res = run_episode(rig, 1, None, EpisodeConfig())
            if res.outcome != "failed":
                break
            assert "loop watchdog" in res.info["fault"], res.info
        assert res.outcome == "successful", res.info
    finally:
        rig.close()


def test_the_touch_stub_as_master():
    if find_c_compiler() is None:
        pytest.skip("no C compiler to build the libHD stub (install gcc)")

    # a longer servo watchdog than the Touch's 50 ms, so a loaded machine's stall does not trip it
    rig = EmulatedRig("touch-stub", move_speed_mm_s=150.0, touch_config=TouchConfig(watchdog_timeout_s=0.25))
    try:
        res = run_episode(rig, 1, assist([0.0, 0.0, 1.0]), EpisodeConfig(time_limit_s=0.5))
        assert res.outcome == "unsuccessful" and res.timeout  # the stub's stylus ignores the task
        assert res.info["master"] == "touch-stub" and res.info["loop_ticks"] == 50
        assert 0.5 < rig.stub.max_force_seen() <= 0.88 + 1e-9  # 1 N asked, the servo's limit held
        res = run_episode(
            rig,
            -1,
            assist([0.0, 0.0, 1.0]),
            EpisodeConfig(time_limit_s=2.0),
            on_step=at_step(20, lambda: rig.stub.set_buttons(1)),
        )
        rig.stub.set_buttons(0)
        assert res.outcome == "failed" and "e-stop" in res.info["fault"]
        assert float(np.linalg.norm(rig.stub.last_force())) == 0.0 and arm_is_still(rig)
    finally:
        rig.close()
