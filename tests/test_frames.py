"""Per-robot state history for policies trained on stacked states."""

from __future__ import annotations

import numpy as np
import pytest

from services.inference.frames import FrameHistory


def _img(value: int) -> np.ndarray:
    return np.full((2, 3, 4), value, np.uint8)


def _values(stacked: np.ndarray) -> list[int]:
    return [int(stacked[c, 0, 0]) for c in range(0, stacked.shape[0], 2)]


def test_the_first_tick_repeats_the_state_then_the_previous_one_comes_first():
    h = FrameHistory(2, 0.2)
    assert _values(h.stack("r1", 10.0, _img(1))) == [1, 1]
    assert _values(h.stack("r1", 10.2, _img(2))) == [1, 2]
    assert _values(h.stack("r1", 10.4, _img(3))) == [2, 3]


def test_states_are_picked_by_age_not_by_count():
    h = FrameHistory(3, 0.2)
    for k in range(6):  # 10 Hz: every other state is 0.2 s older
        out = h.stack("r1", 5.0 + 0.1 * k, _img(k))
    assert _values(out) == [1, 3, 5]


def test_a_fast_stream_still_finds_states_a_long_period_back():
    h = FrameHistory(2, 0.6)  # a policy trained on states 0.6 s apart
    for k in range(60):  # 40 Hz: the state 0.6 s back is 24 states back
        out = h.stack("r1", 1.0 + 0.025 * k, _img(k))
    assert _values(out) == [35, 59]


def test_a_gap_in_the_stream_is_not_bridged_with_an_old_state():
    h = FrameHistory(2, 0.2)
    h.stack("r1", 10.0, _img(1))
    assert _values(h.stack("r1", 11.0, _img(2))) == [2, 2]  # 1 s later: repeat, as at a reset
    assert _values(h.stack("r1", 11.2, _img(3))) == [2, 3]


def test_robots_keep_their_own_histories_and_a_forgotten_one_starts_again():
    h = FrameHistory(2, 0.2)
    h.stack("r1", 10.0, _img(1))
    h.stack("r2", 10.0, _img(7))
    assert _values(h.stack("r1", 10.2, _img(2))) == [1, 2]
    assert _values(h.stack("r2", 10.2, _img(8))) == [7, 8]
    h.forget("r1")
    assert _values(h.stack("r1", 10.4, _img(3))) == [3, 3]
    assert _values(h.stack("r2", 10.4, _img(9))) == [8, 9]


def test_a_clock_that_goes_back_clears_the_history_and_a_replanned_scan_is_kept_once():
    h = FrameHistory(2, 0.2)
    h.stack("r1", 10.0, _img(1))
    h.stack("r1", 10.2, _img(2))
    assert _values(h.stack("r1", 10.2, _img(4))) == [1, 4]  # the same scan again
    assert _values(h.stack("r1", 3.0, _img(5))) == [5, 5]  # the robot restarted


def test_without_a_stamp_or_with_one_frame_nothing_is_remembered():
    h = FrameHistory(2, 0.2)
    assert _values(h.stack("r1", None, _img(1))) == [1, 1]
    assert _values(h.stack("r1", None, _img(2))) == [2, 2]
    single = FrameHistory(1, 0.2)
    assert single.stack("r1", 1.0, _img(3)) is not None
    assert single.stack("r1", 1.2, _img(4)).shape == (2, 3, 4)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="frames >= 1"):
        FrameHistory(0, 0.2)
    with pytest.raises(ValueError, match="period > 0"):
        FrameHistory(2, 0.0)


def test_before_the_first_state_the_oldest_newer_one_stands_in():
    # The training env's rule too (stamps = step counts): states 2 steps apart, 3 stacked.
    h = FrameHistory(3, 2)
    assert _values(h.stack("r1", 0, _img(0))) == [0, 0, 0]
    assert _values(h.stack("r1", 1, _img(1))) == [0, 0, 1]
    assert _values(h.stack("r1", 2, _img(2))) == [0, 0, 2]
    assert _values(h.stack("r1", 3, _img(3))) == [0, 1, 3]
    assert _values(h.stack("r1", 4, _img(4))) == [0, 2, 4]
    assert _values(h.stack("r1", 5, _img(5))) == [1, 3, 5]


def test_the_training_env_stacks_with_the_serving_rule():
    from training.env import PolarNavEnv

    env = PolarNavEnv(split="eval", frame_stack=3, frame_gap=2)
    history = FrameHistory(3, 2)
    obs, _ = env.reset(seed=4)
    singles = [env.last_state.image]
    assert np.array_equal(obs, history.stack("x", 0, singles[0]))
    for step in range(1, 6):
        obs, *_ = env.step([0.2, 0.3])
        singles.append(env.last_state.image)
        expected = [singles[max(step - k, 0)] for k in (4, 2, 0)]
        assert np.array_equal(obs, np.concatenate(expected, axis=0))


def test_a_second_tick_half_a_period_in_stacks_the_first_state_not_itself_twice():
    h = FrameHistory(2, 0.4)  # 0.2-s ticks, states 2 ticks apart: 9.8 s is not at hand
    h.stack("r1", 10.0, _img(1))
    assert _values(h.stack("r1", 10.2, _img(2))) == [1, 2]
