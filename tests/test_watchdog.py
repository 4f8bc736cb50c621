"""The latency watchdog: fresh commands drive, stale or late ones never do, stops brake."""

from __future__ import annotations

import pytest

from common.messages import VelocityCommand
from common.robot import DriveLimits
from robot_agent.watchdog import DropReason, LatencyWatchdog

LIMITS = DriveLimits()
TICK = 0.05


def command(seq: int, stamp: float, v: float = 0.4, w: float = 0.2) -> VelocityCommand:
    return VelocityCommand(robot_id="r1", seq=seq, stamp=stamp, v=v, w=w, planner="sac")


def watchdog() -> LatencyWatchdog:
    return LatencyWatchdog(command_timeout=0.24, max_command_age=0.15, limits=LIMITS)


def test_fresh_command_is_followed_until_the_timeout():
    dog = watchdog()
    assert dog.output(10.0, 0.0, 0.0, TICK) == (0.0, 0.0, "idle")
    assert dog.on_command(command(0, stamp=10.0), now=10.05)
    assert dog.output(10.05, 0.0, 0.0, TICK) == (0.4, 0.2, "driving")
    assert dog.deadline() == pytest.approx(10.29)
    assert dog.output(10.28, 0.4, 0.2, TICK)[2] == "driving"
    assert dog.output(dog.deadline(), 0.4, 0.2, TICK)[2] == "stopped_timeout"


def test_command_older_than_max_age_is_dropped_and_never_moves_the_robot():
    dog = watchdog()
    assert not dog.on_command(command(0, stamp=10.0), now=10.16)
    assert dog.last_drop is DropReason.STALE
    assert dog.output(10.16, 0.0, 0.0, TICK) == (0.0, 0.0, "stopped_stale")
    assert dog.on_command(command(1, stamp=10.2), now=10.349)
    assert dog.output(10.35, 0.0, 0.0, TICK)[2] == "driving"


def test_stamp_from_the_future_is_dropped():
    dog = watchdog()
    assert not dog.on_command(command(0, stamp=10.5), now=10.0)
    assert dog.last_drop is DropReason.FUTURE_STAMP


def test_out_of_order_and_duplicate_commands_are_dropped():
    dog = watchdog()
    assert dog.on_command(command(5, stamp=11.0, v=0.3), now=11.05)
    assert not dog.on_command(command(4, stamp=10.99, v=-0.3), now=11.06)
    assert dog.last_drop is DropReason.OUT_OF_ORDER
    assert not dog.on_command(command(5, stamp=11.0, v=-0.3), now=11.07)
    assert dog.last_drop is DropReason.DUPLICATE
    assert dog.output(11.08, 0.3, 0.0, TICK)[:2] == (0.3, 0.2)


def test_a_late_second_answer_to_a_used_scan_is_a_duplicate_not_a_stale_stop():
    dog = watchdog()  # two replicas answered seq 5; the second one comes too late
    assert dog.on_command(command(5, stamp=11.0), now=11.05)
    assert not dog.on_command(command(5, stamp=11.0), now=11.2)
    assert dog.last_drop is DropReason.DUPLICATE
    assert dog.output(11.3, 0.0, 0.0, TICK)[2] == "stopped_timeout"  # not stopped_stale


def test_timeout_brakes_within_the_deceleration_limits_to_zero():
    dog = watchdog()
    assert dog.on_command(command(0, stamp=0.0, v=0.5, w=1.0), now=0.05)
    v, w, now = 0.5, 1.0, 0.3
    speeds = []
    while v or w:
        new_v, new_w, state = dog.output(now, v, w, TICK)
        assert state == "stopped_timeout"
        assert v - new_v <= LIMITS.dec_v * TICK + 1e-12
        assert w - new_w <= LIMITS.acc_w * TICK + 1e-12
        assert 0.0 <= new_v < v or new_v == v == 0.0
        v, w, now = new_v, new_w, now + TICK
        speeds.append(v)
        assert len(speeds) < 20
    # 0.5 m/s at 1.5 m/s^2 takes 1/3 s: seven 50 ms ticks, the last one exactly to zero.
    assert len(speeds) == 7 and speeds[-1] == 0.0


def test_late_ticks_do_not_stretch_the_stop():
    dog = watchdog()
    assert dog.on_command(command(0, stamp=0.0, v=0.5, w=0.0), now=0.0)
    assert dog.output(0.24, 0.5, 0.0, TICK)[0] == pytest.approx(0.5 - LIMITS.dec_v * TICK)
    # The next tick comes 0.15 s late; the measured speed lags; the profile does not.
    v, _, _ = dog.output(0.24 + 0.2, 0.45, 0.0, TICK)
    assert v == pytest.approx(0.5 - LIMITS.dec_v * (0.2 + TICK))
    assert dog.output(1.0, v, 0.0, TICK)[:2] == (0.0, 0.0)


def test_held_command_is_not_reused_after_a_timeout():
    dog = watchdog()
    assert dog.on_command(command(0, stamp=0.0), now=0.05)
    assert dog.output(0.5, 0.0, 0.0, TICK)[2] == "stopped_timeout"
    assert dog.command is None
    assert dog.output(0.55, 0.0, 0.0, TICK) == (0.0, 0.0, "stopped_timeout")
    assert dog.on_command(command(3, stamp=0.6, v=0.25), now=0.65)
    assert dog.output(0.66, 0.0, 0.0, TICK) == (0.25, 0.2, "driving")


def test_lost_session_stops_and_only_a_fresh_command_after_it_resumes():
    dog = watchdog()
    assert dog.on_command(command(0, stamp=0.0), now=0.02)
    dog.set_session(False)
    v, w, state = dog.output(0.05, 0.4, 0.2, TICK)
    assert state == "stopped_session"
    assert v == pytest.approx(0.4 - LIMITS.dec_v * TICK)
    assert not dog.on_command(command(1, stamp=0.06), now=0.07)
    assert dog.last_drop is DropReason.SESSION_LOST
    dog.set_session(True)
    still_braking, _, state = dog.output(0.08, v, w, TICK)  # the old command stays forgotten
    assert still_braking < v and state == "stopped_timeout"
    assert dog.on_command(command(2, stamp=0.1), now=0.12)
    assert dog.output(0.13, 0.0, 0.0, TICK)[2] == "driving"


def test_commands_beyond_the_drive_limits_are_clipped():
    dog = watchdog()
    assert dog.on_command(command(0, stamp=0.0, v=3.0, w=-9.0), now=0.01)
    assert dog.output(0.02, 0.0, 0.0, TICK)[:2] == (LIMITS.v_max, -LIMITS.w_max)


def test_non_positive_timing_is_refused():
    with pytest.raises(ValueError, match="must be positive"):
        LatencyWatchdog(command_timeout=0.0)
