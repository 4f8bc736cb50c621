"""The training environment: reward terms, terminations, gymnasium API, seeds, observations."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sacplanner
from common.costmap import CostmapGrid
from common.geometry import distance_and_bearing
from sim.scenarios.training import FAMILIES, TrainingScenarioGenerator
from training.env import OUTCOMES, EnvParams, PolarNavEnv
from training.evaluate import env_params_for
from training.reward import (
    RewardParams,
    obstacle_proximity,
    progress,
    reward,
    timeout_steps,
)

# Explicit parameters: the hand computations must not follow changes of the defaults.
P = RewardParams(r_max=10.0, negative_progress_factor=2.0, kernel_weight=1.0)

# -- reward terms ----------------------------------------------------------------------


def test_progress_is_doubled_when_negative():
    assert progress(2.0, 1.5, 2.0) == pytest.approx(0.5)
    assert progress(1.5, 2.0, 2.0) == pytest.approx(-1.0)
    assert progress(1.5, 2.0, 3.0) == pytest.approx(-1.5)
    assert progress(1.0, 1.0, 2.0) == 0.0


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        ((2.0, 0.5, 1.8, 0.3, False, False, 0.0), 0.2 + 0.2),  # closer and better aligned
        ((2.0, 0.3, 2.1, 0.5, False, False, 0.0), 2 * -0.1 + 2 * -0.2),  # both worse: doubled
        ((2.0, 0.2, 1.9, 0.4, False, False, 0.0), 0.1 + 2 * -0.2),  # mixed
        ((2.0, -0.5, 2.0, 0.4, False, False, 0.0), 0.1),  # |bearing| counts, not its sign
        ((2.0, 0.0, 1.9, 0.0, True, False, 0.0), 0.1 - 10.0),  # collision: -R_max
        ((0.3, 0.0, 0.15, 0.0, False, True, 0.0), 0.15 + 10.0),  # goal: +R_max
        ((2.0, 0.0, 1.9, 0.0, False, False, 0.25), 0.1 - 0.25),  # minus G(s')
    ],
)
def test_reward_terms(args, expected):
    assert reward(*args, P) == pytest.approx(expected)


def test_reward_uses_its_parameters():
    params = RewardParams(r_max=20.0, negative_progress_factor=3.0)
    assert reward(2.0, 0.0, 2.1, 0.0, True, False, 0.0, params) == pytest.approx(-0.3 - 20.0)


def _sum_1d(sigma=0.25, res=0.05, n=10, lo=-10):
    return sum(math.exp(-((res * i) ** 2) / (2 * sigma * sigma)) for i in range(lo, n + 1))


def _grid(value=0) -> CostmapGrid:
    return CostmapGrid(np.full((41, 41), value, np.uint8), 0.05, 0.0, 0.0)


ROBOT = (20.5 * 0.05, 20.5 * 0.05)  # centre of cell (20, 20)


def test_obstacle_proximity_of_one_lethal_cell_is_the_normalised_kernel_weight():
    # Kernel: 21 x 21 cells (half width 0.5 m), sigma 0.25 m; it is separable, so its sum
    # is the square of the 1-D sum.
    s1 = _sum_1d()
    grid = _grid()
    grid.data[23, 24] = 254  # (3, 4) cells away: d^2 = 0.0625 m^2
    expected = math.exp(-0.0625 / (2 * 0.25**2)) / s1**2
    assert obstacle_proximity(grid, *ROBOT, P) == pytest.approx(expected, rel=1e-9)
    grid.data[23, 24] = 127  # half the occupancy
    assert obstacle_proximity(grid, *ROBOT, P) == pytest.approx(expected / 2, rel=1e-9)
    grid.data[23, 24] = 0
    grid.data[20, 31] = 254  # 11 cells away: outside the truncated kernel
    assert obstacle_proximity(grid, *ROBOT, P) == 0.0


def test_obstacle_proximity_of_uniform_patches():
    assert obstacle_proximity(_grid(127), *ROBOT, P) == pytest.approx(0.5)
    assert obstacle_proximity(_grid(254), *ROBOT, P) == pytest.approx(1.0)
    assert obstacle_proximity(_grid(255), *ROBOT, P) == pytest.approx(1.0)  # unknown = 1
    half = RewardParams(kernel_weight=0.5)
    assert obstacle_proximity(_grid(254), *ROBOT, half) == pytest.approx(0.5)


def test_obstacle_proximity_truncates_the_kernel_at_the_window_edge():
    # Robot in corner cell (0, 0): only the kernel quadrant i, j >= 0 lies on the grid.
    quadrant = _sum_1d(lo=0) ** 2 / _sum_1d() ** 2
    assert obstacle_proximity(_grid(254), 0.025, 0.025, P) == pytest.approx(quadrant)
    assert obstacle_proximity(_grid(254), -5.0, -5.0, P) == 0.0  # robot off its window


def test_timeout_steps():
    assert timeout_steps(2.0, 0.5, 0.2) == 90  # 3 * 2 m / 0.1 m per step + 30
    assert timeout_steps(1.55, 0.5, 0.2, 3.0, 30) == 77  # ceil(46.5) + 30
    assert timeout_steps(2.0, 0.5, 0.2, 2.0, 0) == 40


def test_env_reward_is_the_reward_of_what_happened():
    env = PolarNavEnv(family="open")
    _, info = env.reset(seed=3)
    for action in ([0.3, 0.4], [0.5, -0.2], [-0.2, 0.0]):
        _, r, *_, new = env.step(np.array(action, np.float32))
        prox = obstacle_proximity(env.last_costmap, env.robot.x, env.robot.y, env.params.reward)
        expected = reward(
            info["distance"],
            info["bearing"],
            new["distance"],
            new["bearing"],
            False,
            False,
            prox,
            env.params.reward,
        )
        assert r == pytest.approx(expected)
        info = new


# -- terminations ----------------------------------------------------------------------


def run(env, controller, limit=400):
    for _ in range(limit):
        obs, r, terminated, truncated, info = env.step(controller(env))
        assert obs in env.observation_space
        assert info["outcome"] in (*OUTCOMES, "running")
        if terminated or truncated:
            return r, terminated, truncated, info
        assert info["outcome"] == "running"
    raise AssertionError("the episode did not end")


def pursue_path(env, look=0.4):
    """Pure pursuit along the episode's global path, then straight at the waypoint."""
    r, path = env.robot, env.episode.path.astype(np.float64)
    i = int(np.argmin(np.hypot(path[:, 0] - r.x, path[:, 1] - r.y)))
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    tx, ty = path[min(int(np.searchsorted(s, s[i] + look)), len(path) - 1)]
    wx, wy = env.episode.waypoint
    if math.hypot(wx - r.x, wy - r.y) < look:
        tx, ty = wx, wy
    _, bearing = distance_and_bearing(r.x, r.y, r.yaw, tx, ty)
    return np.array([0.4 if abs(bearing) < 0.6 else 0.05, np.clip(2.5 * bearing, -1.2, 1.2)])


def charge_nearest_return(env):
    """Turn to the nearest LiDAR return and drive at it."""
    angle = env.lidar.angles[int(np.argmin(env.last_ranges))]
    return np.array([0.5 if abs(angle) < 0.2 else 0.0, np.clip(2.5 * angle, -1.2, 1.2)])


def flee_waypoint(env):
    r = env.robot
    _, bearing = distance_and_bearing(r.x, r.y, r.yaw, *env.episode.waypoint)
    away = math.atan2(-math.sin(bearing), -math.cos(bearing))
    return np.array([0.5 if abs(away) < 0.3 else 0.0, np.clip(2.5 * away, -1.2, 1.2)])


@pytest.mark.parametrize("index", [0, 1, 2])
def test_goal_is_reached_by_following_the_path(index):
    env = PolarNavEnv(family="open")
    env.reset(seed=0, options={"index": index})
    r, terminated, truncated, info = run(env, pursue_path)
    assert info["outcome"] == "goal"
    assert (terminated, truncated) == (True, False)
    assert info["distance"] <= env.params.reward.goal_tolerance
    assert r > env.params.reward.r_max - 1.0  # + R_max, plus a last bit of progress


@pytest.mark.parametrize("index", [0, 1])
def test_collision_when_driving_into_a_wall(index):
    env = PolarNavEnv(family="tight_turn")  # corridors: a wall within a metre
    env.reset(seed=0, options={"index": index})
    r, terminated, truncated, info = run(env, charge_nearest_return)
    assert info["outcome"] == "collision"
    assert (terminated, truncated) == (True, False)
    assert r < -env.params.reward.r_max + 1.0
    # The robot stays at its last collision-free pose.
    assert not env.episode.world.collides(env.robot.x, env.robot.y, env.robot.yaw)


def test_a_collision_margin_ends_the_charge_earlier_and_evaluation_ignores_it():
    def charge(margin: float) -> int:
        env = PolarNavEnv(EnvParams(family="tight_turn", collision_margin=margin))
        env.reset(seed=0, options={"index": 0})
        _, _, _, info = run(env, charge_nearest_return)
        assert info["outcome"] == "collision"
        return info["steps"]

    assert charge(0.15) < charge(0.0)
    from services.inference.policy import NetworkConfig

    trained = EnvParams(collision_margin=0.02)
    net = NetworkConfig(obs_shape=PolarNavEnv(trained).observation_space.shape)
    meta = net.policy_meta(trained.state, trained.frame_stack, trained.frame_gap, trained.dt)
    assert env_params_for(meta).collision_margin == 0.0  # evaluation counts contact only


def test_timeout_when_standing_still():
    env = PolarNavEnv(family="open")
    env.reset(seed=0)
    r, terminated, truncated, info = run(env, lambda _: np.zeros(2))
    assert info["outcome"] == "timeout"
    assert (terminated, truncated) == (False, True)
    assert info["steps"] == info["max_steps"] == env.max_steps
    assert info["max_steps"] == timeout_steps(
        env.episode.path_length, env.params.limits.v_max, env.params.dt
    )


def test_lost_sight_when_driving_away():
    env = PolarNavEnv(family="open")
    env.reset(seed=0, options={"index": 0})
    r, terminated, truncated, info = run(env, flee_waypoint)
    assert info["outcome"] == "lost_sight"
    assert (terminated, truncated) == (True, False)
    assert info["distance"] >= env.params.state.max_range
    assert env.last_state.lost_sight
    assert not env.last_state.image[1].any()  # no waypoint in the image any more


# -- gymnasium API ---------------------------------------------------------------------


# Actions are (v, w) in SI units by design, not normalised to [-1, 1].
@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
def test_env_checker_passes():
    env = PolarNavEnv()
    check_env(env, skip_render_check=True)


def test_make_and_make_vec_after_import():
    assert sacplanner.ENV_ID == "sacplanner/PolarNav-v0"
    env = gym.make("sacplanner/PolarNav-v0")
    assert isinstance(env.unwrapped, PolarNavEnv)
    shape = env.observation_space.shape
    obs, info = env.reset(seed=1)
    assert obs.shape == shape and obs in env.observation_space
    assert info["outcome"] == "running"
    env.close()
    vec = gym.make_vec("sacplanner/PolarNav-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = vec.reset(seed=1)
    assert obs.shape == (2, *shape)
    assert not np.array_equal(obs[0], obs[1])  # seeds 1 and 2: two episodes
    for _ in range(3):
        obs, r, terminated, truncated, info = vec.step(vec.action_space.sample())
    assert obs.shape == (2, *shape) and obs.dtype == np.uint8
    assert r.shape == terminated.shape == truncated.shape == (2,)
    assert len(info["outcome"]) == 2
    vec.close()


# -- seeds -----------------------------------------------------------------------------


def _fingerprint(env):
    ep = env.episode
    return (ep.family, ep.start, ep.waypoint, ep.known_map.data.tobytes(), ep.seed)


def test_train_and_eval_splits_give_different_episodes():
    train, evaluation = PolarNavEnv(split="train"), PolarNavEnv(split="eval")
    for seed in (0, 1):
        train.reset(seed=seed)
        evaluation.reset(seed=seed)
        assert _fingerprint(train)[:4] != _fingerprint(evaluation)[:4]
        assert train.episode.seed == (0, seed, 0) and evaluation.episode.seed == (1, seed, 0)


def test_same_split_seed_and_index_give_the_identical_episode():
    a, b = PolarNavEnv(), PolarNavEnv()
    obs_a, _ = a.reset(seed=4, options={"index": 2})
    b.reset(seed=4)  # index 0, then 1, then 2 by counting
    b.reset()
    obs_b, _ = b.reset()
    assert b.episode.seed == (0, 4, 2)
    assert _fingerprint(a) == _fingerprint(b)
    np.testing.assert_array_equal(a.episode.world.grid.data, b.episode.world.grid.data)
    np.testing.assert_array_equal(obs_a, obs_b)
    action = np.array([0.3, 0.2], np.float32)
    for _ in range(5):
        step_a, step_b = a.step(action), b.step(action)
        np.testing.assert_array_equal(step_a[0], step_b[0])
        assert step_a[1] == step_b[1]
    other = PolarNavEnv()
    other.reset(seed=4, options={"index": 3})
    assert _fingerprint(other) != _fingerprint(a)


def test_every_family_can_be_drawn_and_is_labelled():
    env = PolarNavEnv()
    for family in FAMILIES:
        _, info = env.reset(seed=0, options={"family": family})
        ep = env.episode
        assert info["family"] == ep.family == family
        unexpected = int(ep.world.grid.occupied().sum() - ep.known_map.occupied().sum())
        assert (unexpected > 0) == (family == "obstacle_in_way")  # absent from the map
        assert (len(ep.world.obstacles) > 0) == (family == "moving_obstacle")
    gen = TrainingScenarioGenerator()
    drawn = {gen.sample("train", 0, i).family for i in range(40)}
    assert drawn == set(FAMILIES)


# -- observations ----------------------------------------------------------------------

# The sizes the declared shapes assume, pinned against changes of the defaults.
SIZES = {"state": {"n_angle": 32, "n_range": 32, "cart_size": 32}, "lidar": {"beams": 360}}


@pytest.mark.parametrize(
    ("options", "shape", "dtype"),
    [
        ({}, (2, 32, 32), np.uint8),
        ({"obs": "cart_rotated"}, (2, 32, 32), np.uint8),
        ({"obs": "cart_arrow"}, (2, 32, 32), np.uint8),
        ({"obs": "cart_channel"}, (3, 32, 32), np.uint8),
        ({"obs": "lidar"}, (363,), np.float32),  # 360 beams + distance, sin, cos
        ({"frame_stack": 3}, (6, 32, 32), np.uint8),
        ({"obs": "lidar", "frame_stack": 3}, (1089,), np.float32),
        ({"obs": "cart_channel", "frame_stack": 3}, (9, 32, 32), np.uint8),
    ],
)
def test_observation_options_have_the_declared_shapes(options, shape, dtype):
    env = PolarNavEnv(**SIZES, **options)
    assert env.observation_space.shape == shape
    obs, _ = env.reset(seed=2)
    assert obs.shape == shape and obs.dtype == dtype
    assert obs in env.observation_space
    obs, *_ = env.step(env.action_space.sample())
    assert obs.shape == shape and obs in env.observation_space


def test_frame_stack_holds_the_latest_frames_newest_last():
    env = PolarNavEnv(frame_stack=3)
    first, _ = env.reset(seed=2)
    np.testing.assert_array_equal(first[0:2], first[4:6])  # reset repeats its frame
    obs, *_ = env.step(np.array([0.5, 0.5], np.float32))
    np.testing.assert_array_equal(obs[4:6], env.last_state.image)
    np.testing.assert_array_equal(obs[0:4], first[2:6])


def test_frame_gap_stacks_states_that_many_periods_apart():
    env = PolarNavEnv(frame_stack=2, frame_gap=3)
    first, _ = env.reset(seed=2)
    assert first.shape == (4, 32, 32)
    seen = [env.last_state.image]
    for _ in range(4):
        obs, *_ = env.step(np.array([0.5, 0.8], np.float32))
        seen.append(env.last_state.image)
    # After step 4 the stack is (state of step 1, state of step 4); earlier, the reset
    # state stands in for a past not yet seen.
    np.testing.assert_array_equal(obs[0:2], seen[1])
    np.testing.assert_array_equal(obs[2:4], seen[4])
    assert not np.array_equal(seen[1], seen[4])


def test_a_policy_trained_on_gapped_states_is_evaluated_and_served_on_them():
    from services.inference.policy import NetworkConfig

    trained = EnvParams(frame_stack=2, frame_gap=3)
    net = NetworkConfig(obs_shape=PolarNavEnv(trained).observation_space.shape)
    meta = net.policy_meta(trained.state, trained.frame_stack, trained.frame_gap, trained.dt)
    evaluated = env_params_for(meta)
    assert (evaluated.frame_stack, evaluated.frame_gap) == (2, 3)
    assert meta.stack_period == pytest.approx(3 * trained.dt)  # what deployment stacks


def test_lidar_observation_is_the_normalised_scan_and_the_waypoint():
    env = PolarNavEnv(obs="lidar", **SIZES)
    obs, info = env.reset(seed=2)
    rmax = env.params.lidar.range_max
    expected_scan = np.minimum(np.where(np.isinf(env.last_ranges), rmax, env.last_ranges), rmax)
    np.testing.assert_allclose(obs[:360], expected_scan / rmax, rtol=1e-6)
    d, b = info["distance"], info["bearing"]
    near = min(d / env.params.state.max_range, 1.0)
    assert obs[360:] == pytest.approx([near, math.sin(b), math.cos(b)], abs=1e-6)


def test_localisation_noise_moves_the_pose_the_state_is_built_at():
    from training.env import EnvParams, PolarNavEnv

    clean = PolarNavEnv(EnvParams(family="open"))
    noisy = PolarNavEnv(EnvParams(family="open", localisation_noise=0.05))
    clean.reset(seed=3)
    noisy.reset(seed=3)
    r = noisy.robot
    errors = [np.hypot(*(np.array(noisy.believed_pose()[:2]) - (r.x, r.y))) for _ in range(50)]
    assert 0.02 < np.mean(errors) < 0.12  # ~ sigma * sqrt(pi/2) for a 2-D Gaussian
    assert clean.believed_pose() == (clean.robot.x, clean.robot.y, clean.robot.yaw)
