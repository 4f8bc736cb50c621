"""The gymnasium training environment ``sacplanner/PolarNav-v0`` (the paper's dummy env).

The observation is built by the deployment code itself: the simulated LiDAR scan
goes through ``common.costmap.LayeredCostmap`` (static layer = the known map) and
``common.polar.StateBuilder``. Actions are (v, w) in SI units; v may be negative.
"""

from __future__ import annotations

import math
from typing import Literal

import gymnasium as gym
import numpy as np
from pydantic import BaseModel, Field

from common.costmap import CostmapGrid, CostmapParams, LayeredCostmap
from common.geometry import distance_and_bearing
from common.polar import StateBuilder, StateParams
from common.robot import CONTROL_PERIOD_S, DriveLimits, LidarParams
from services.inference.frames import FrameHistory
from sim import core as sim_core
from sim.core import Body
from sim.kinematics import RobotState
from sim.lidar import Lidar
from sim.scenarios.training import Episode, GeneratorParams, TrainingScenarioGenerator
from training.reward import RewardParams, obstacle_proximity, reward, timeout_steps

ObsName = Literal["polar", "cart_rotated", "cart_arrow", "cart_channel", "lidar"]
OUTCOMES = ("goal", "collision", "timeout", "lost_sight")
AGENT_ID = "agent"  # the robot's name in the world: pedestrians react to it, its LiDAR skips it


class EnvParams(BaseModel):
    obs: ObsName = Field("polar", description="State representation.")
    frame_stack: int = Field(1, ge=1, description="States stacked on channels.")
    frame_gap: int = Field(
        1, ge=1, description="Control periods between stacked states (1: consecutive)."
    )
    dt: float = Field(CONTROL_PERIOD_S, gt=0, description="Control period, s.")
    split: Literal["train", "eval", "test"] = Field("train", description="Seed split.")
    family: str | None = Field(None, description="Draw only this family (None: the mix).")
    timeout_factor: float = Field(3.0, description="Cap = factor x path time at top speed.")
    timeout_slack: int = Field(30, description="Steps added to the cap.")
    localisation_noise: float = Field(
        0.0,
        ge=0,
        description="Std of the pose error the costmap and state are built at, m "
        "(and the same number in rad for the yaw); 0: perfect localisation.",
    )
    collision_margin: float = Field(
        0.0,
        ge=0,
        description="Training only: the footprint grown by this much on every side counts "
        "as a collision, m (evaluation counts contact: env_params_for leaves it 0).",
    )
    state: StateParams = Field(default_factory=StateParams)
    costmap: CostmapParams = Field(default_factory=CostmapParams)
    lidar: LidarParams = Field(default_factory=LidarParams)
    limits: DriveLimits = Field(default_factory=DriveLimits)
    reward: RewardParams = Field(default_factory=RewardParams)
    generator: GeneratorParams = Field(default_factory=GeneratorParams)


def _state_params(p: EnvParams) -> StateParams:
    """The state image's parameters (a LiDAR observation still builds the polar state)."""
    return p.state.model_copy(update={"kind": "polar" if p.obs == "lidar" else p.obs})


def observation_shape(p: EnvParams) -> tuple[int, ...]:
    """The shape of the env's (stacked) observation: the network's input."""
    if p.obs == "lidar":
        return ((p.lidar.beams + 3) * p.frame_stack,)
    c, h, w = StateBuilder(_state_params(p)).shape
    return (c * p.frame_stack, h, w)


class PolarNavEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self, params: EnvParams | dict | None = None, render_mode: str | None = None, **overrides
    ):
        if isinstance(params, dict):
            params = EnvParams(**params)
        params = params or EnvParams()
        if overrides:
            params = EnvParams(**{**params.model_dump(), **overrides})
        self.params = p = params
        self.render_mode = render_mode
        self.state_builder = StateBuilder(_state_params(p))
        self.lidar = Lidar(p.lidar)
        self.generator = TrainingScenarioGenerator(p.generator, p.costmap)
        lim = p.limits
        self.action_space = gym.spaces.Box(
            np.array([lim.v_min, -lim.w_max], np.float32),
            np.array([lim.v_max, lim.w_max], np.float32),
        )
        if p.obs == "lidar":
            self.observation_space = gym.spaces.Box(-1.0, 1.0, observation_shape(p), np.float32)
        else:
            self.observation_space = gym.spaces.Box(0, 255, observation_shape(p), np.uint8)
        self._seed = 0
        self._index = 0
        self.episode: Episode | None = None
        # States stacked by step count: frame_gap steps apart, the first repeated at a reset.
        self._frames = FrameHistory(p.frame_stack, p.frame_gap)

    # -- gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._seed, self._index = int(seed), 0
        index = int(options.get("index", self._index))
        self._index = index + 1
        family = options.get("family") or self.params.family  # None: the env's own
        self.episode = ep = self.generator.sample(self.params.split, self._seed, index, family)
        self.robot = RobotState(*ep.start)
        self.costmap = LayeredCostmap(self.params.costmap, ep.known_map)
        self.steps = 0
        self.max_steps = timeout_steps(
            ep.path_length,
            self.params.limits.v_max,
            self.params.dt,
            self.params.timeout_factor,
            self.params.timeout_slack,
        )
        self.trajectory = [(self.robot.x, self.robot.y, self.robot.yaw, 0.0, 0.0)]
        self._place_robot()
        obs_frame, _ = self._observe()
        self._frames.forget(AGENT_ID)
        return self._frames.stack(AGENT_ID, 0, obs_frame), self._info("running")

    def step(self, action):
        p = self.params
        ep = self.episode
        v_cmd, w_cmd = (float(a) for a in np.asarray(action, dtype=np.float64).reshape(2))
        d_old, b_old = self._goal_polar()
        body = Body(self.robot, p.limits, (v_cmd, w_cmd), p.collision_margin)
        collided = bool(sim_core.step(ep.world, {AGENT_ID: body}, p.dt))
        self.robot = body.state
        self.steps += 1
        self.trajectory.append(
            (self.robot.x, self.robot.y, self.robot.yaw, self.robot.v, self.robot.w)
        )
        obs_frame, state = self._observe()  # sim_core.step left the robot placed where it is
        stacked = self._frames.stack(AGENT_ID, self.steps, obs_frame)
        d_new, b_new = self._goal_polar()
        reached = (not collided) and d_new <= p.reward.goal_tolerance
        prox = obstacle_proximity(self.last_costmap, self.robot.x, self.robot.y, p.reward)
        r = reward(d_old, b_old, d_new, b_new, collided, reached, prox, p.reward)
        outcome = "running"
        if collided:
            outcome = "collision"
        elif reached:
            outcome = "goal"
        elif state.lost_sight:
            outcome = "lost_sight"
        truncated = outcome == "running" and self.steps >= self.max_steps
        if truncated:
            outcome = "timeout"
        terminated = outcome in ("collision", "goal", "lost_sight")
        return stacked, float(r), terminated, truncated, self._info(outcome)

    def render(self):
        from sim.render import render_env_frame

        return render_env_frame(self)

    # -- internals -----------------------------------------------------------------------
    def _place_robot(self) -> None:
        self.episode.world.robots[AGENT_ID] = (self.robot.x, self.robot.y, self.robot.yaw)

    def _goal_polar(self) -> tuple[float, float]:
        wx, wy = self.episode.waypoint
        return distance_and_bearing(self.robot.x, self.robot.y, self.robot.yaw, wx, wy)

    def scan(self) -> np.ndarray:
        pose = (self.robot.x, self.robot.y, self.robot.yaw)
        return sim_core.scan(self.episode.world, self.lidar, AGENT_ID, pose, self.np_random)

    def believed_pose(self) -> tuple[float, float, float]:
        """Where the robot thinks it is: the true pose plus localisation noise, if any."""
        r, s = self.robot, self.params.localisation_noise
        if s <= 0:
            return r.x, r.y, r.yaw
        e = self.np_random.normal(0.0, s, 3)
        return r.x + e[0], r.y + e[1], r.yaw + e[2]

    def _observe(self):
        ranges = self.scan()
        lp = self.lidar.params
        x, y, yaw = self.believed_pose()
        self.last_ranges = ranges
        self.last_costmap: CostmapGrid = self.costmap.update(
            ranges, lp.angle_min, lp.angle_increment, lp.range_min, lp.range_max, x, y, yaw
        )
        wx, wy = self.episode.waypoint
        state = self.state_builder.build(self.last_costmap, x, y, yaw, wx, wy)
        self.last_state = state
        if self.params.obs == "lidar":
            d, b = self._goal_polar()
            rmax = lp.range_max
            scan = np.minimum(np.nan_to_num(ranges, posinf=rmax), rmax) / rmax
            vec = np.concatenate(
                [scan, [min(d / self.params.state.max_range, 1.0), math.sin(b), math.cos(b)]]
            ).astype(np.float32)
            return vec, state
        return state.image, state

    def _info(self, outcome: str) -> dict:
        d, b = self._goal_polar()
        return {
            "outcome": outcome,
            "family": self.episode.family,
            "distance": d,
            "bearing": b,
            "steps": self.steps,
            "max_steps": self.max_steps,
            "episode_seed": self.episode.seed,
        }
