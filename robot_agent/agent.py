"""The on-board robot agent: scans out, velocity commands in, safety decided on board.

Three activities, each on its own thread:

- sensors: each scan from the driver goes out as Odometry then LaserScan under
  one new seq, both stamped with the scan's time on the robot clock; the
  shield gets the scan too.
- commands (a Zenoh callback): a VelocityCommand on this robot's cmd_vel key is
  decoded, matched to a scan this agent sent (seq and stamp) and judged by the
  watchdog; an accepted one wakes the control loop at once.
- control: at `control_hz`, on each accepted command and at the watchdog's
  deadline it applies shield(watchdog.output(...)) to the driver. It also
  checks that the edge is there (a Zenoh link and a live inference service),
  and publishes Status and, re-sent every `goal_period_s`, the goal and the
  planner choice (the edge replans only on a new goal_id).

Every publisher uses congestion control DROP: a congested link must never block
the watchdog or hold back the next scan. A dropped scan is replaced 0.2 s later;
Status, goal and planner choice are re-sent anyway.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, OrderedDict, deque
from contextlib import ExitStack
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import msgpack
import zenoh
from pydantic import BaseModel, Field, model_validator

from common import keys
from common.codec import MessageError, decode, encode
from common.config import AgentZenohSettings, SacpSettings
from common.messages import (
    RECOVERY_PLANNER_PREFIX,
    Goal,
    GoalCancel,
    GoalResult,
    Odometry,
    Refusal,
    ShieldVerdict,
    Status,
    StatusState,
    VelocityCommand,
)
from common.metrics import ROUND_TRIP, MetricsSettings, add_source, observe_trace
from common.robot import CONTROL_PERIOD_S, GOAL_TOLERANCE_M, RobotModel
from common.stats import percentiles_ms
from common.transport import is_connected, open_session_retrying
from robot_agent.drivers.base import Driver, GoalPose, SensorFrame
from robot_agent.latency_guard import LatencyGuard, LatencyGuardSettings
from robot_agent.recovery import RecoveryMotion, RecoveryMotionParams
from robot_agent.refusal import RefusalBackoff
from robot_agent.shield import RECOVERY_STOP_MARGIN, SafetyShield, planner_verdict, scan_points
from robot_agent.telemetry import GoalTally, RecentRoundTrips, agent_readings
from robot_agent.watchdog import DEFAULT_COMMAND_TIMEOUT, DEFAULT_MAX_COMMAND_AGE, LatencyWatchdog

log = logging.getLogger(__name__)

Planner = Literal["sac", "dwa", "sp"]  # the inference service's planner names
PLANNERS: tuple[str, ...] = get_args(Planner)
UNKNOWN_SCAN = "unknown_scan"  # drop reason: the (seq, stamp) echoed is not a scan we sent
SENT_SCANS_KEPT = 32  # 6 s at 5 Hz, far past max_command_age
LATENCY_SAMPLES = 100_000
SENSOR_WAIT_S = 0.1  # how often the sensor thread looks at the stop flag
WARNING_INTERVAL_S = 1.0  # a flood of bad commands logs once a second, with the count
STOPPED_STATES = ("stopped_timeout", "stopped_stale", "stopped_session")
SHIELD_SEVERITY = ("clear", "shield_slow", "shield_stop")  # the verdicts, mildest first


class ShieldSettings(BaseModel):
    """The on-board safety shield (see robot_agent.shield for the reasons behind the defaults)."""

    enabled: bool = Field(True, description="Check every command against the latest scan.")
    horizon_s: float = Field(1.0, gt=0, description="Minimum time to collision kept, s.")
    slow_margin: float = Field(0.05, ge=0, description="Footprint margin for slowing down, m.")
    stop_margin: float = Field(0.02, ge=0, description="Footprint margin for stopping, m.")
    recovery_stop_margin: float = Field(
        RECOVERY_STOP_MARGIN,
        ge=0,
        description="Footprint margin for stopping while a recovery motion runs (slow, "
        "bounded, planned on the newest scan), m: at stop_margin a robot whose turn sweeps "
        "a little nearer a wall cannot turn out of a tight spot.",
    )
    creep_ratio: float = Field(
        0.25,
        ge=0,
        le=1,
        description="Least fraction of a command kept while it nears the slow zone; of "
        "full speed, the most a refused command creeps at instead.",
    )


class AgentSettings(SacpSettings):
    """Robot agent settings; every field is also read from `SACP_<FIELD>` (nested with `__`)."""

    robot_id: str = Field(
        "r1",
        pattern=keys.ROBOT_ID_PATTERN,
        description="Robot id used when the command line gives none.",
    )
    rate_hz: float = Field(
        1.0 / CONTROL_PERIOD_S,
        gt=0,
        description="Sensor rate of the simulated LiDAR, Hz (paper: 5 Hz); commands answer "
        "scans, so it is the command rate too.",
    )
    control_hz: float = Field(
        20.0,
        gt=0,
        description="Rate at which watchdog and shield decisions are applied between scans, Hz.",
    )
    command_timeout: float = Field(
        DEFAULT_COMMAND_TIMEOUT,
        gt=0,
        description="Stop when no fresh command arrived for this long, s: one 0.2 s scan period "
        "+ 40 ms jitter, below the Jackal base controller's 0.25 s.",
    )
    max_command_age: float = Field(
        DEFAULT_MAX_COMMAND_AGE,
        gt=0,
        description="Drop a command whose echoed scan stamp is older than this on arrival, s: "
        "under one scan period, so a command always answers the newest scan.",
    )
    status_hz: float = Field(4.0, gt=0, le=50, description="Status messages per second.")
    goal_period_s: float = Field(
        1.0, gt=0, description="Goal and planner choice are re-sent this often, s."
    )
    goal_tolerance: float = Field(
        GOAL_TOLERANCE_M,
        gt=0,
        description="Status says goal_reached within this distance, m.",
    )
    planner: Planner | None = Field(
        None, description="Local planner to ask the edge for (None: the edge's default)."
    )
    key_prefix: str = Field(
        keys.DEFAULT_PREFIX,
        description="First chunk(s) of every key; must match the edge's SACP_KEY_PREFIX.",
    )
    required_services: list[str] = Field(
        default_factory=lambda: ["inference", "worker"],
        description="Services that answer commands (split deployments run `inference`, "
        "`serve --workers` runs `worker`s): the robot moves only while an instance of one of "
        "them is alive (empty: a Zenoh link is enough).",
    )
    connect_timeout_s: float = Field(30.0, gt=0, description="Wait this long for the edge, s.")
    robot: RobotModel = Field(
        default_factory=RobotModel,
        description="Footprint, drive limits and LiDAR (SACP_ROBOT__LIMITS__V_MAX=...).",
    )
    shield: ShieldSettings = Field(default_factory=ShieldSettings)
    latency_guard: LatencyGuardSettings = Field(default_factory=LatencyGuardSettings)
    recovery: RecoveryMotionParams = Field(
        default_factory=RecoveryMotionParams,
        description="The recovery motions the edge may ask for (robot_agent.recovery).",
    )
    zenoh: AgentZenohSettings = Field(default_factory=AgentZenohSettings)
    metrics: MetricsSettings = Field(
        default_factory=MetricsSettings,
        description="Prometheus endpoint of the agent process (SACP_METRICS__PORT; off).",
    )

    @model_validator(mode="after")
    def _timeout_covers_a_period(self) -> AgentSettings:
        if self.command_timeout <= 1.0 / self.rate_hz:
            raise ValueError(
                f"command_timeout {self.command_timeout} s must exceed the sensor period "
                f"{1.0 / self.rate_hz:.3f} s, or the robot stops between any two commands"
            )
        return self


@dataclass
class AgentMetrics:
    """Counters and timings of one agent (read by tests and latency benchmarks)."""

    scans_sent: int = 0
    accepted: int = 0
    rejected: int = 0  # malformed payloads and commands naming another robot
    refusals: int = 0  # scans the edge refused to plan for (past its capacity)
    scans_held: int = 0  # scans not sent while a refusal's retry_after_s ran
    dropped: Counter[str] = field(default_factory=Counter)  # watchdog reasons + unknown_scan
    latencies: deque[float] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    watchdog_durations: Counter[str] = field(default_factory=Counter)  # s in each state
    state_durations: Counter[str] = field(default_factory=Counter)  # s in each Status state
    shield_interventions: Counter[str] = field(default_factory=Counter)  # shield_slow/_stop begun
    watchdog_stops: Counter[str] = field(default_factory=Counter)  # stopped_* states entered

    @property
    def dropped_stale(self) -> int:
        return self.dropped["stale"]

    def summary(self) -> dict[str, Any]:
        """A JSON-ready digest: counts, latency percentiles (ms), time per state (s)."""
        return {
            "scans_sent": self.scans_sent,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "refusals": self.refusals,
            "scans_held": self.scans_held,
            "dropped": dict(self.dropped),
            "latency_ms": percentiles_ms(self.latencies, (50, 95, 99), with_max=True),
            "watchdog_s": {k: round(v, 3) for k, v in self.watchdog_durations.items()},
            "state_s": {k: round(v, 3) for k, v in self.state_durations.items()},
        }


class RobotAgent:
    """Runs one robot against the edge. Use as a context manager, or `start()` / `stop()`."""

    def __init__(self, robot_id: str, driver: Driver, settings: AgentSettings | None = None):
        self.robot_id = keys.validate_robot_id(robot_id)
        self.driver = driver
        self.settings = s = settings or AgentSettings()
        self.metrics = AgentMetrics()
        self.latency_guard = LatencyGuard(
            s.latency_guard, s.command_timeout, s.max_command_age, s.robot.limits
        )
        self.watchdog = LatencyWatchdog(
            s.command_timeout, self.latency_guard.max_command_age, s.robot.limits
        )
        self.shield = (
            SafetyShield(
                s.robot.footprint,
                s.robot.limits,
                s.shield.horizon_s,
                s.shield.slow_margin,
                s.shield.stop_margin,
                s.shield.creep_ratio,
                s.shield.recovery_stop_margin,
            )
            if s.shield.enabled
            else None
        )
        self.state: StatusState = "idle"
        self.watchdog_state = "idle"
        self._shield_state = "clear"
        self._recent = RecentRoundTrips()
        self._goals_tally = GoalTally()
        self._remove_metrics = lambda: None
        self._control_period = 1.0 / s.control_hz
        self._lock = threading.Lock()  # watchdog, shield, metrics, sent scans
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._sent: OrderedDict[int, float] = OrderedDict()  # seq -> stamp of recent scans
        self._seq = 0
        self._services_alive: set[str] = set()
        self._refusals = RefusalBackoff()  # refused by a full edge: held scans (monotonic s)
        # Unique across restarts of this agent: the edge replans on a goal_id it has not seen.
        self._goal_id = time.time_ns() // 1_000_000
        self._goal: GoalPose | None = None
        self._operator_goal: GoalPose | None = None  # a goal an operator sent (sacplanner goal)
        self._driver_goal_then: GoalPose | None = None  # the driver's goal when it came
        self.recovery = RecoveryMotion(
            s.recovery, s.robot.limits, s.robot.footprint, s.shield.recovery_stop_margin
        )
        self._shield_verdict: ShieldVerdict = "clear"  # the worst since the last scan sent
        self._last_verdict: ShieldVerdict = "clear"  # of the last control tick
        self._result: GoalResult | None = None  # the edge's latest verdict on the goal
        self._cancelled: int | None = None  # goal cancelled: the robot stands until a new one
        self._last_warning: dict[str, float] = {}
        self._exit = ExitStack()
        self._threads: list[threading.Thread] = []
        self._session: zenoh.Session | None = None

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> RobotAgent:
        """Connect to the edge (waiting up to connect_timeout_s) and start the loops."""
        if self._session is not None:
            return self
        s = self.settings
        try:
            self._session = self._exit.enter_context(
                open_session_retrying(s.zenoh, timeout_s=s.connect_timeout_s)
            )
            self._declare(self._session)
            self._remove_metrics = add_source(self._readings)
        except BaseException:
            self._exit.close()
            self._session = None
            raise
        for name, target in (("sensors", self._sensor_loop), ("control", self._control_loop)):
            thread = threading.Thread(target=target, name=f"{self.robot_id}-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        log.info("robot %s: agent started", self.robot_id)
        return self

    def stop(self) -> None:
        """Stop the loops, command zero velocity, close the session."""
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join()
        self._threads.clear()
        if self._session is not None:
            self.driver.apply(0.0, 0.0, "idle")
        self._exit.close()
        self._session = None
        self._remove_metrics()

    def run(self, duration: float | None = None) -> None:
        """Run until `duration` s have passed (forever if None) or KeyboardInterrupt."""
        with self:
            self._stop.wait(duration)

    def __enter__(self) -> RobotAgent:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _declare(self, session: zenoh.Session) -> None:
        prefix = self.settings.key_prefix

        def publisher(topic: keys.Topic, priority: zenoh.Priority, express: bool = False):
            return session.declare_publisher(
                keys.robot_key(self.robot_id, topic, prefix=prefix),
                priority=priority,
                express=express,
                congestion_control=zenoh.CongestionControl.DROP,  # late sensor data is no use
            )

        self._odom_pub = publisher(keys.Topic.ODOM, zenoh.Priority.REAL_TIME, express=True)
        self._scan_pub = publisher(keys.Topic.SCAN, zenoh.Priority.REAL_TIME, express=True)
        self._status_pub = publisher(keys.Topic.STATUS, zenoh.Priority.DATA)
        self._goal_pub = publisher(keys.Topic.GOAL, zenoh.Priority.DATA)
        self._planner_pub = publisher(keys.Topic.PLANNER, zenoh.Priority.DATA)
        self._cancel_pub = publisher(keys.Topic.CANCEL, zenoh.Priority.DATA)
        self._token = session.liveliness().declare_token(
            keys.robot_alive_key(self.robot_id, prefix=prefix)
        )
        self._cmd_sub = session.declare_subscriber(
            keys.robot_key(self.robot_id, keys.Topic.CMD_VEL, prefix=prefix), self._on_command
        )
        self._refusal_sub = session.declare_subscriber(
            keys.robot_key(self.robot_id, keys.Topic.REFUSAL, prefix=prefix), self._on_refusal
        )
        self._result_sub = session.declare_subscriber(
            keys.robot_key(self.robot_id, keys.Topic.GOAL_RESULT, prefix=prefix),
            self._on_goal_result,
        )
        self._cancel_sub = session.declare_subscriber(  # an operator's cancel stops us at once
            keys.robot_key(self.robot_id, keys.Topic.CANCEL, prefix=prefix), self._on_cancel
        )
        self._operator_goal_sub = session.declare_subscriber(  # an operator's goal replaces ours
            keys.robot_key(self.robot_id, keys.Topic.GOAL, prefix=prefix), self._on_operator_goal
        )
        self._service_subs = [
            session.liveliness().declare_subscriber(
                keys.service_alive_wildcard(name, prefix=prefix),
                self._on_service_liveliness,
                history=True,
            )
            for name in self.settings.required_services
        ]

    # -- sensors ---------------------------------------------------------------------------
    def _sensor_loop(self) -> None:
        while not self._stop.is_set():
            frame = self.driver.read_scan(SENSOR_WAIT_S)
            if frame is None:
                continue
            try:
                self._send_frame(frame)
            except ValueError as err:  # a driver's scan that is no valid LaserScan: skip it
                self._warn("bad_scan", f"robot {self.robot_id}: scan not sent: {err}")

    def _send_frame(self, frame: SensorFrame) -> None:
        odom = frame.odom
        with self._lock:
            seq = self._seq
            self._seq += 1
            header = {"robot_id": self.robot_id, "seq": seq, "stamp": frame.stamp}
            odom_msg = Odometry(
                **header,
                frame_id=odom.frame_id,
                x=odom.x,
                y=odom.y,
                yaw=odom.yaw,
                v=odom.v,
                w=odom.w,
                shield=self._shield_verdict,
                round_trip_s=self.latency_guard.round_trip(),
            )
            self._shield_verdict = "clear"
            scan_msg = frame.geometry.to_laserscan(self.robot_id, seq, frame.stamp, frame.ranges)
            # The scan as points once, for the shield and the recovery motions (both read it).
            points, pose = scan_points(scan_msg), (odom.x, odom.y, odom.yaw)
            points.flags.writeable = False
            if self.shield is not None:
                self.shield.set_points(points, pose)
            self.recovery.set_points(points, pose)
            if self._refusals.holds(time.monotonic()):
                self.metrics.scans_held += 1
                return
            # Registered before sending: the answer may come back before put() returns.
            self._sent[seq] = frame.stamp
            if len(self._sent) > SENT_SCANS_KEPT:
                self._sent.popitem(last=False)
            self.metrics.scans_sent += 1
        self._odom_pub.put(encode(odom_msg))
        self._scan_pub.put(encode(scan_msg))

    # -- commands --------------------------------------------------------------------------
    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            cmd = decode(sample.payload, VelocityCommand)
        except MessageError as err:
            self._reject("malformed", f"malformed cmd_vel rejected: {err}")
            return
        if cmd.robot_id != self.robot_id:
            self._reject("wrong_robot", f"cmd_vel on {self.robot_id}'s key is for {cmd.robot_id}")
            return
        with self._lock:
            reason = self._judge(cmd, now)
            if reason is None:
                self.metrics.accepted += 1
                self._refusals.command()
            else:
                self.metrics.dropped[reason] += 1
            count = self.metrics.dropped[reason] if reason is not None else 0
        if reason is None:
            self._wake.set()
            return
        self._warn(
            reason,
            f"robot {self.robot_id}: cmd_vel seq {cmd.seq} dropped ({reason}, "
            f"age {now - cmd.stamp:.3f} s; {count} so far)",
        )

    def _on_refusal(self, sample: zenoh.Sample) -> None:
        """The edge will not plan for us now: say so in the status; the watchdog stops the
        robot as no command comes, and the scans are held back as robot_agent.refusal says."""
        now = time.monotonic()
        try:
            refusal = decode(sample.payload, Refusal)
        except MessageError as err:
            self._reject("malformed", f"malformed refusal rejected: {err}")
            return
        with self._lock:
            if refusal.robot_id != self.robot_id or self._sent.get(refusal.seq) != refusal.stamp:
                return  # not an answer to a scan of ours
            self.metrics.refusals += 1
            self._refusals.refusal(now, refusal.retry_after_s)
            count = self.metrics.refusals
        self._wake.set()
        self._warn(
            "edge_full",
            f"robot {self.robot_id}: the edge is full ({refusal.reason}); stopped, asking again "
            f"({count} refusals so far)",
        )

    def _judge(self, cmd: VelocityCommand, now: float) -> str | None:
        """Why `cmd` is dropped, or None once the watchdog accepted it (lock held)."""
        if self._sent.get(cmd.seq) != cmd.stamp:
            return UNKNOWN_SCAN  # not the answer to any scan this agent sent
        self.metrics.latencies.append(now - cmd.stamp)
        self._recent.add(now - cmd.stamp)
        self.latency_guard.observe(now - cmd.stamp)
        ROUND_TRIP.labels(self.robot_id).observe(now - cmd.stamp)
        if self.watchdog.on_command(self.latency_guard.limit(cmd, now), now):
            observe_trace(cmd.trace)
            return None
        return str(self.watchdog.last_drop)

    def _reject(self, kind: str, message: str) -> None:
        with self._lock:
            self.metrics.rejected += 1
            count = self.metrics.rejected
        self._warn(kind, f"robot {self.robot_id}: {message} ({count} rejected so far)")

    def _warn(self, kind: str, message: str) -> None:
        now = time.monotonic()
        if now - self._last_warning.get(kind, -math.inf) >= WARNING_INTERVAL_S:
            self._last_warning[kind] = now
            log.warning(message, extra={"robot_id": self.robot_id, "event": kind})

    def _on_service_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._services_alive.add(key)
            else:
                self._services_alive.discard(key)
        # The control step judges the session: at once, not at the next tick. A service
        # seen only after the first step would otherwise leave every command until that
        # tick dropped as session_lost; one gone would leave the held command driving.
        self._wake.set()

    # -- control ---------------------------------------------------------------------------
    def _control_loop(self) -> None:
        now = time.monotonic()
        next_tick = next_status = next_goal = now
        last = now
        while not self._stop.is_set():
            with self._lock:
                deadline = self.watchdog.deadline()
            wake_at = min(
                next_tick, next_status, next_goal, math.inf if deadline is None else deadline
            )
            self._wake.wait(max(0.0, wake_at - time.monotonic()))
            self._wake.clear()
            if self._stop.is_set():
                break
            now = time.monotonic()
            status_due, goal_due = now >= next_status, now >= next_goal
            if status_due:
                next_status = now + 1.0 / self.settings.status_hz
            if goal_due:
                next_goal = now + self.settings.goal_period_s
            if now >= next_tick:
                next_tick += self._control_period
                if next_tick <= now:  # behind schedule: skip ticks rather than rush them
                    next_tick = now + self._control_period
            try:
                self._control_step(now, now - last)
                if status_due:
                    self._publish_status(now)
                if goal_due:
                    self._publish_goal(now)
            except Exception:
                # Whatever broke, the robot must not go on with its last command.
                log.exception("robot %s: control loop failed; commanding a stop", self.robot_id)
                self.driver.apply(0.0, 0.0, self.state)
                self._stop.wait(self._control_period)  # no busy loop while it stays broken
            last = now

    def _control_step(self, now: float, elapsed: float) -> None:
        edge_ok = self._session is not None and is_connected(self._session)
        odom = self.driver.read_odom()
        with self._lock:
            if self.settings.required_services:
                edge_ok = edge_ok and bool(self._services_alive)
            self.watchdog.set_session(edge_ok)
            v, w, watchdog_state = self.watchdog.output(now, odom.v, odom.w, self._control_period)
            v, w = self._recovery_or_cancel(v, w, watchdog_state, odom)
            shield_state = verdict = "clear"
            if self.shield is not None:
                asked = (v, w)
                pose = (odom.x, odom.y, odom.yaw)
                recovering = self.recovery.running is not None
                v, w, shield_state = self.shield.filter(v, w, pose, recovering)
                verdict = planner_verdict(asked, (v, w), shield_state, self.shield.limits)
            self._last_verdict = verdict
            verdicts = (self._shield_verdict, verdict)
            self._shield_verdict = max(verdicts, key=SHIELD_SEVERITY.index)
            state = self._status_state(watchdog_state, shield_state, odom.x, odom.y)
            self.metrics.watchdog_durations[watchdog_state] += elapsed
            self.metrics.state_durations[state] += elapsed
            self._count_interventions(watchdog_state, shield_state)
        self.driver.apply(v, w, state)
        if state != self.state:
            log.info(
                "robot %s: %s -> %s",
                self.robot_id,
                self.state,
                state,
                extra={
                    "robot_id": self.robot_id,
                    "event": "state",
                    "fields": {"from": self.state, "to": state},
                },
            )
            self.state = state

    def _count_interventions(self, watchdog_state: str, shield_state: str) -> None:
        """Count each stop the watchdog begins and each slowing or stop the shield begins."""
        m = self.metrics
        if watchdog_state in STOPPED_STATES and watchdog_state != self.watchdog_state:
            m.watchdog_stops[watchdog_state] += 1
        if shield_state != "clear" and shield_state != self._shield_state:
            m.shield_interventions[shield_state] += 1
        self.watchdog_state, self._shield_state = watchdog_state, shield_state

    def _readings(self):
        """This agent's Prometheus readings (common.metrics source), taken under its lock."""
        with self._lock:
            return list(
                agent_readings(
                    self.robot_id, self.metrics, self.state, self.watchdog_state, self._goals_tally
                )
            )

    def _recovery_or_cancel(self, v: float, w: float, watchdog_state: str, odom) -> tuple:
        """The command before the shield (lock held): a stop once the goal is cancelled, the
        recovery motion while the edge's fresh commands ask for one, else the edge's."""
        pose = (odom.x, odom.y, odom.yaw)
        cmd = self.watchdog.command
        if self._cancelled is not None:
            self.recovery.stop()
            return self.settings.robot.limits.ramp(odom.v, odom.w, 0.0, 0.0, self._control_period)
        if watchdog_state == "driving" and cmd.planner.startswith(RECOVERY_PLANNER_PREFIX):
            name = cmd.planner.removeprefix(RECOVERY_PLANNER_PREFIX)
            refused = self._last_verdict == "shield_stop"
            return self.recovery.command(name, pose, refused, cmd.plan_bearing)
        self.recovery.stop()
        self.recovery.record(pose)
        return v, w

    def _status_state(
        self, watchdog_state: str, shield_state: str, x: float, y: float
    ) -> StatusState:
        """One state for operators: a stop's cause first, then the shield, then the goal."""
        if self._refusals.refused and watchdog_state != "stopped_session":
            return "edge_full"
        if watchdog_state in STOPPED_STATES:
            return watchdog_state
        if shield_state != "clear":
            return shield_state
        distance = self._distance_to_goal(x, y)
        if distance is not None and distance <= self.settings.goal_tolerance:
            return "goal_reached"
        if self._goal_fields().get("goal_outcome") in ("aborted", "cancelled"):
            return "idle"  # its goal is over: it stands, with nothing to do
        return watchdog_state

    def _distance_to_goal(self, x: float, y: float) -> float | None:
        goal = self._goal
        return None if goal is None else math.hypot(goal.x - x, goal.y - y)

    def _publish_status(self, now: float) -> None:
        odom = self.driver.read_odom()
        with self._lock:
            cmd = self.watchdog.command
            m = self.metrics
            status = Status(
                robot_id=self.robot_id,
                stamp=now,
                state=self.state,
                command_age=None if cmd is None else max(0.0, now - cmd.stamp),
                distance_to_goal=self._distance_to_goal(odom.x, odom.y),
                detail=f"accepted {m.accepted}, dropped {m.dropped.total()}, rejected {m.rejected}",
                **self._goal_fields(),
                round_trip=self._recent.latest(),
                round_trip_p99=self._recent.p99(),
                shield_interventions=m.shield_interventions.total(),
                watchdog_stops=m.watchdog_stops.total(),
            )
            self._goals_tally.note(status)
        self._status_pub.put(encode(status))

    def _goal_fields(self) -> dict[str, Any]:
        """The status's goal fields (lock held): the edge's latest verdict on the goal, or a
        cancel of ours it has not confirmed yet, or just our goal's id."""
        result, cancelled = self._result, self._cancelled
        if cancelled is not None and (
            result is None or result.goal_id != cancelled or result.outcome == "active"
        ):
            return {"goal_id": cancelled, "goal_outcome": "cancelled", "goal_reason": "cancelled"}
        if result is None:
            return {"goal_id": self._goal_id if self._goal is not None else None}
        return {
            "goal_id": result.goal_id,
            "goal_outcome": result.outcome,
            "goal_reason": result.reason,
            "recoveries": result.recoveries,
            "recovery": result.recovery,
        }

    # -- goals -----------------------------------------------------------------------------
    def goal_status(self) -> tuple[GoalPose | None, int, dict[str, Any]]:
        """The goal followed, its id, and the Status goal fields (the edge's verdict on
        `goal_id`, which may still be an older goal's): for a driver that reports outcomes."""
        with self._lock:
            return self._goal, self._goal_id, self._goal_fields()

    def health(self) -> dict[str, Any]:
        """A snapshot for on-robot diagnostics: states, command age, edge link, shield."""
        now = time.monotonic()
        linked = self._session is not None and is_connected(self._session)
        with self._lock:
            cmd, m = self.watchdog.command, self.metrics
            return {
                "state": self.state,
                "watchdog": self.watchdog_state,
                "shield": self._shield_state,
                "command_age": None if cmd is None else max(0.0, now - cmd.stamp),
                "edge_link": linked,
                "edge_services": len(self._services_alive),
                "round_trip": self._recent.latest(),
                "shield_interventions": m.shield_interventions.total(),
                "watchdog_stops": m.watchdog_stops.total(),
            }

    def cancel_goal(self) -> int | None:
        """Cancel the current goal: the robot stops at once (within its deceleration limits),
        the edge ends the goal as cancelled, and it is no longer re-sent. Its id, or None
        without a goal."""
        with self._lock:
            goal_id = self._current_goal_id()
            if goal_id is None:
                return None
            self._cancelled = goal_id
        self._wake.set()
        log.info("robot %s: goal %d cancelled", self.robot_id, goal_id)
        self._send_cancel(goal_id, time.monotonic())
        return goal_id

    def _current_goal_id(self) -> int | None:
        """The goal the edge follows for us (lock held): the one its verdicts are about,
        else our own."""
        if self._result is not None:
            return self._result.goal_id
        return self._goal_id if self._goal is not None else None

    def _send_cancel(self, goal_id: int, now: float) -> None:
        cancel = GoalCancel(robot_id=self.robot_id, stamp=now, goal_id=goal_id)
        self._cancel_pub.put(encode(cancel))

    def _on_cancel(self, sample: zenoh.Sample) -> None:
        """A cancel on our key (an operator's, or our own): stop if it is our goal's."""
        try:
            cancel = decode(sample.payload, GoalCancel)
        except MessageError as err:
            self._reject("malformed", f"malformed cancel rejected: {err}")
            return
        with self._lock:
            if cancel.robot_id != self.robot_id or cancel.goal_id != self._current_goal_id():
                return
            new = self._cancelled != cancel.goal_id
            self._cancelled = cancel.goal_id
        if new:
            log.info("robot %s: goal %d cancelled on request", self.robot_id, cancel.goal_id)
        self._wake.set()

    def _on_operator_goal(self, sample: zenoh.Sample) -> None:
        """A goal on our key with a newer goal_id than ours (an operator's: `sacplanner goal`,
        the dashboard) becomes the goal we follow and re-send; our own re-sends echo here
        with our id and change nothing."""
        try:
            goal = decode(sample.payload, Goal)
        except MessageError as err:
            self._reject("malformed", f"malformed goal rejected: {err}")
            return
        driver_goal = self.driver.goal()  # outside our lock: the driver may take its own
        with self._lock:
            if goal.robot_id != self.robot_id or goal.goal_id <= self._goal_id:
                return
            pose = GoalPose(goal.x, goal.y, goal.yaw, goal.frame_id)
            self._operator_goal = self._goal = pose
            self._driver_goal_then = driver_goal
            self._goal_id = goal.goal_id
            self._result, self._cancelled = None, None
        log.info(
            "robot %s: goal %d from an operator: (%.2f, %.2f)",
            self.robot_id,
            goal.goal_id,
            goal.x,
            goal.y,
            extra={"robot_id": self.robot_id, "event": "operator_goal"},
        )

    def _on_goal_result(self, sample: zenoh.Sample) -> None:
        try:
            result = decode(sample.payload, GoalResult)
        except MessageError as err:
            self._reject("malformed", f"malformed goal_result rejected: {err}")
            return
        if result.robot_id != self.robot_id:
            self._reject("wrong_robot", f"goal_result on {self.robot_id}'s key is for another")
            return
        with self._lock:
            previous, self._result = self._result, result
            if self._cancelled not in (None, result.goal_id) and result.outcome == "active":
                self._cancelled = None  # the edge follows a newer goal (an operator's)
        seen = None if previous is None else (previous.goal_id, previous.outcome, previous.recovery)
        if seen != (result.goal_id, result.outcome, result.recovery):
            log.info(
                "robot %s: goal %d %s%s%s",
                self.robot_id,
                result.goal_id,
                result.outcome,
                f", recovery {result.recovery}" if result.recovery else "",
                f" ({result.reason})" if result.reason else "",
            )

    def _publish_goal(self, now: float) -> None:
        goal = self.driver.goal()
        with self._lock:
            if self._operator_goal is not None and goal != self._driver_goal_then:
                self._operator_goal = None  # the robot's own side set a goal since: it wins
            goal = self._operator_goal or goal
        if goal is not None:
            if self._goal is not None and goal != self._goal:
                with self._lock:
                    self._goal_id += 1
                    self._result, self._cancelled = None, None
            self._goal = goal
            with self._lock:
                cancelled = self._cancelled == self._goal_id
                result = self._result
            ended = result is not None and result.goal_id == self._goal_id
            ended = ended and result.outcome != "active"
            if cancelled and not (ended and result.outcome == "cancelled"):
                self._send_cancel(self._goal_id, now)  # until the edge has heard it
            if cancelled or ended:
                goal = None  # an ended goal is not re-sent: the edge would not restart it
        if goal is not None:
            message = Goal(
                robot_id=self.robot_id,
                stamp=now,
                frame_id=goal.frame_id,
                x=goal.x,
                y=goal.y,
                yaw=goal.yaw,
                goal_id=self._goal_id,
            )
            self._goal_pub.put(encode(message))
        if self.settings.planner is not None:
            self._planner_pub.put(msgpack.packb({"planner": self.settings.planner}))
