"""Recorded ticks: the scans and odometry of closed-loop runs, kept to be played again.

A recording is one robot's run through a scenario (the paper's C1-C4, or an episode of the
training generator's families), driven by a local planner in the in-process closed loop
(`sim.runner.ClosedLoop`), tick by tick: the LiDAR ranges and the odometry the robot would
have sent, and the goal it was sent to. A load generator replays them as virtual robots, so
the edge sees what real robots in those places would send, without a simulator running.

Recording is deterministic (seeded scenarios, seeded noise, a deterministic planner), so a
cache of recordings is keyed by what was recorded and can always be made again.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.messages import Goal, LaserScan, Odometry
from common.robot import CONTROL_PERIOD_S, GOAL_TOLERANCE_M, ScanGeometry
from robot_agent.drivers.base import Driver, GoalPose, OdomReading, SensorFrame
from services.inference.registry import make_planner
from sim.runner import ClosedLoop
from sim.scenarios.training import FAMILIES, TrainingScenarioGenerator
from sim.scenarios.unix_maze import CASES, Scenario, make_scenario

FORMAT_VERSION = 1
TRAINING_SPLIT = "test"  # episodes no policy was trained on
EPISODES_PER_FAMILY = 2
DEFAULT_SOURCES = (
    *CASES,
    *(f"train:{family}:{i}" for family in FAMILIES for i in range(EPISODES_PER_FAMILY)),
)
DEFAULT_PLANNER = "sac"  # the shipped policy drives the recorded runs, as it drives the fleet
# Ticks this close to the goal are left out: the edge would answer them with a stop instead
# of planning, and a replayed fleet should cost the edge what driving robots cost it.
GOAL_MARGIN_M = 2 * GOAL_TOLERANCE_M
ODOM_FIELDS = ("x", "y", "yaw", "v", "w")


@dataclass(frozen=True)
class Recording:
    """One run: per tick the ranges and the odometry (x, y, yaw, v, w), and the goal."""

    name: str
    geometry: ScanGeometry
    goal: tuple[float, float, float]
    ranges: np.ndarray  # (ticks, beams) float32
    odom: np.ndarray  # (ticks, 5) float64

    def __len__(self) -> int:
        return len(self.ranges)

    def scan(self, tick: int, robot_id: str, seq: int, stamp: float) -> LaserScan:
        """Tick `tick`'s scan as robot `robot_id` sends it."""
        return self.geometry.to_laserscan(robot_id, seq, stamp, self.ranges[tick])

    def odometry(self, tick: int, robot_id: str, seq: int, stamp: float) -> Odometry:
        """Tick `tick`'s odometry as robot `robot_id` sends it."""
        values = dict(zip(ODOM_FIELDS, (float(v) for v in self.odom[tick]), strict=True))
        return Odometry(robot_id=robot_id, seq=seq, stamp=stamp, **values)

    def goal_message(self, robot_id: str, stamp: float, goal_id: int) -> Goal:
        x, y, yaw = self.goal
        return Goal(robot_id=robot_id, stamp=stamp, x=x, y=y, yaw=yaw, goal_id=goal_id)


def source_scenario(source: str, seed: int = 0) -> Scenario:
    """The scenario a source names: "c1".."c4", or "train:<family>[:<index>]" (an episode of
    the training generator's test split, drawn with `seed`)."""
    if not source.startswith("train:"):
        return make_scenario(source)
    _, family, *rest = source.split(":")
    if family not in FAMILIES or len(rest) > 1:
        raise ValueError(f"unknown source {source!r}: train:<{'|'.join(FAMILIES)}>[:<index>]")
    index = int(rest[0]) if rest else 0
    episode = TrainingScenarioGenerator().sample(TRAINING_SPLIT, seed, index, family)
    return Scenario(
        name=source,
        map=episode.known_map,
        world_factory=lambda: episode.world,  # the closed loop builds its world once
        start=episode.start,
        goal=(*episode.waypoint, 0.0),
        description=f"training generator, {family} episode {index} (seed {seed})",
    )


class _RecordingLoop(ClosedLoop):
    """The closed loop, keeping every tick's scan and odometry as they are made."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.sent: list[tuple[LaserScan, Odometry]] = []

    def _messages(self, seq: int, t: float, occ: np.ndarray) -> tuple[LaserScan, Odometry]:
        scan, odom = super()._messages(seq, t, occ)
        self.sent.append((scan, odom))
        return scan, odom


def record(
    source: str, planner: str = DEFAULT_PLANNER, max_time: float = 60.0, seed: int = 0
) -> Recording:
    """Run `source` in the closed loop with `planner` for up to `max_time` s and keep its ticks."""
    scenario = source_scenario(source, seed)
    loop = _RecordingLoop(scenario, make_planner(planner), seed=seed, max_time=max_time)
    loop.run()
    gx, gy, _ = scenario.goal
    ticks = [
        (scan, odom)
        for scan, odom in loop.sent
        if math.hypot(gx - odom.x, gy - odom.y) > GOAL_MARGIN_M
    ]
    if not ticks:
        raise RuntimeError(f"{source}: the run recorded no tick away from its goal")
    first = ticks[0][0]
    return Recording(
        name=source,
        geometry=ScanGeometry.of(first),
        goal=tuple(float(v) for v in scenario.goal),
        ranges=np.stack([np.asarray(scan.ranges, np.float32) for scan, _ in ticks]),
        odom=np.array([[getattr(odom, f) for f in ODOM_FIELDS] for _, odom in ticks], np.float64),
    )


def cache_path(
    directory: Path, sources: tuple[str, ...], planner: str, max_time: float, seed: int
) -> Path:
    """Where the recordings of these settings are cached: one file per distinct request."""
    spec = json.dumps([FORMAT_VERSION, list(sources), planner, max_time, seed])
    return Path(directory) / f"ticks-{hashlib.sha256(spec.encode()).hexdigest()[:12]}.npz"


def load_or_record(
    directory: Path | None,
    sources: tuple[str, ...] = DEFAULT_SOURCES,
    planner: str = DEFAULT_PLANNER,
    max_time: float = 60.0,
    seed: int = 0,
) -> list[Recording]:
    """The recordings of `sources`, from the cache in `directory` when there, else recorded
    (and cached, when `directory` is given)."""
    path = None if directory is None else cache_path(directory, sources, planner, max_time, seed)
    if path is not None and path.is_file():
        return load(path)
    recordings = [record(source, planner, max_time, seed) for source in sources]
    if path is not None:
        save(path, recordings)
    return recordings


def save(path: Path, recordings: list[Recording]) -> None:
    """Write recordings to one .npz file (a `.gitignore` of `*` keeps its folder untracked)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ignore = path.parent / ".gitignore"
    if not ignore.exists():
        ignore.write_text("*\n")
    meta = [
        {"name": r.name, "geometry": asdict(r.geometry), "goal": list(r.goal)} for r in recordings
    ]
    arrays = {f"ranges_{i}": r.ranges for i, r in enumerate(recordings)}
    arrays |= {f"odom_{i}": r.odom for i, r in enumerate(recordings)}
    partial = path.with_suffix(".partial.npz")
    np.savez_compressed(partial, meta=np.array(json.dumps(meta)), **arrays)
    partial.replace(path)  # readers never see half a file


def load(path: Path) -> list[Recording]:
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        return [
            Recording(
                name=m["name"],
                geometry=ScanGeometry(**m["geometry"]),
                goal=tuple(m["goal"]),
                ranges=data[f"ranges_{i}"],
                odom=data[f"odom_{i}"],
            )
            for i, m in enumerate(meta)
        ]


class ReplayDriver(Driver):
    """A robot for the robot agent that plays a recording's ticks at `rate_hz` from tick
    `offset`, the first `phase_s` from now, starting over at its end; each is stamped when it
    is handed over. Commands are taken and not acted on. An agent on it sends what a
    replaying load generator sends."""

    def __init__(
        self,
        recording: Recording,
        rate_hz: float = 1.0 / CONTROL_PERIOD_S,
        offset: int = 0,
        phase_s: float = 0.0,
    ):
        self.recording = recording
        self._period = 1.0 / rate_hz
        self._due = time.monotonic() + phase_s
        self._tick = offset
        self._odom = self._reading(offset % len(recording), self._due)

    def _reading(self, tick: int, stamp: float) -> OdomReading:
        return OdomReading(stamp, *(float(v) for v in self.recording.odom[tick]))

    def read_scan(self, timeout: float) -> SensorFrame | None:
        delay = self._due - time.monotonic()
        if delay > timeout:
            time.sleep(timeout)
            return None
        if delay > 0:
            time.sleep(delay)
        # On schedule; after a stall the next tick is a period away, none is owed.
        now = time.monotonic()
        self._due = (
            self._due + self._period if self._due + self._period > now else now + self._period
        )
        tick = self._tick % len(self.recording)
        self._tick += 1
        stamp = time.monotonic()
        self._odom = self._reading(tick, stamp)
        ranges = self.recording.ranges[tick]
        return SensorFrame(stamp, ranges, self.recording.geometry, self._odom)

    def read_odom(self) -> OdomReading:
        return self._odom

    def apply(self, v: float, w: float, state: str) -> None:
        pass  # the recorded robot drives itself

    def goal(self) -> GoalPose | None:
        return GoalPose(*self.recording.goal)
