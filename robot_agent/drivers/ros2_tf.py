"""The part of tf2 the agent needs: the newest planar transforms from /tf and /tf_static.

The agent asks three things of TF: where the LiDAR sits on the base (`base_link -> laser`,
static), where the odometry frame sits in the map (`map -> odom`, from a localiser such as
AMCL or slam_toolbox), and where a goal given in another frame lies in the frame the edge
plans in. Each is a lookup along the TF tree, here of the newest transform of each frame,
reduced to the plane (x, y, yaw; a ground robot's z, roll and pitch do not matter to a 2D
planner). There is no interpolation by stamp: a dynamic transform counts while it is
younger than `max_age_s` on the agent's clock, then as missing, so that a localiser that
stopped leaves the robot without a pose rather than with an old one.

`TransformBuffer` holds no ROS objects; `TfListener` fills one from a node's subscriptions.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

from geometry_msgs.msg import Transform
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from tf2_msgs.msg import TFMessage

from common.geometry import wrap_angle
from robot_agent.drivers.ros2_convert import yaw_of

MAX_CHAIN = 64  # frames followed up the tree before a lookup gives up (a loop in TF)


@dataclass(frozen=True)
class Pose2D:
    """A planar rigid transform: where a child frame's origin and x axis lie in its parent."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    def compose(self, other: Pose2D) -> Pose2D:
        """`other` (given in this pose's frame) expressed in this pose's parent frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            wrap_angle(self.yaw + other.yaw),
        )

    def inverse(self) -> Pose2D:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return Pose2D(-(c * self.x + s * self.y), s * self.x - c * self.y, wrap_angle(-self.yaw))

    @classmethod
    def of(cls, transform: Transform) -> Pose2D:
        t = transform.translation
        return cls(t.x, t.y, yaw_of(transform.rotation))


@dataclass(frozen=True)
class _Edge:
    parent: str
    pose: Pose2D  # the child in the parent
    received: float  # agent clock
    static: bool


class TransformBuffer:
    """The newest transform of each child frame; lookups between any two connected frames."""

    def __init__(self, clock: Callable[[], float], max_age_s: float = 1.0) -> None:
        self._clock = clock
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._edges: dict[str, _Edge] = {}

    def set(self, parent: str, child: str, pose: Pose2D, static: bool) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        with self._lock:
            self._edges[child] = _Edge(parent, pose, self._clock(), static)

    def frames(self) -> set[str]:
        with self._lock:
            return set(self._edges) | {e.parent for e in self._edges.values()}

    def lookup(self, target: str, source: str) -> Pose2D | None:
        """The pose of frame `source` in frame `target`, or None when TF does not connect
        them (or a dynamic link between them is older than max_age_s)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return Pose2D()
        now = self._clock()
        with self._lock:
            up_source = self._ancestors(source, now)
            up_target = self._ancestors(target, now)
        common = next((frame for frame in up_source if frame in up_target), None)
        if common is None:
            return None
        return up_target[common].inverse().compose(up_source[common])

    def _ancestors(self, frame: str, now: float) -> dict[str, Pose2D]:
        """Each frame up the tree from `frame` (itself included), with `frame`'s pose in it."""
        chain = {frame: Pose2D()}
        pose = Pose2D()
        for _ in range(MAX_CHAIN):
            edge = self._edges.get(frame)
            if edge is None or (not edge.static and now - edge.received > self.max_age_s):
                break
            pose = edge.pose.compose(pose)
            frame = edge.parent
            if frame in chain:
                break  # a loop: stop where it closes
            chain[frame] = pose
        return chain


class TfListener:
    """Subscribes `tf_topic` and `tf_static_topic` on `node` into `buffer`."""

    def __init__(
        self,
        node,
        buffer: TransformBuffer,
        tf_topic: str = "/tf",
        static_topic: str = "/tf_static",
        callback_group=None,
    ) -> None:
        self.buffer = buffer
        # Best effort takes reliable and best-effort broadcasters alike; static transforms
        # are latched (transient local), as tf2's static broadcaster sends them.
        dynamic = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        static = QoSProfile(
            depth=100,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.subscriptions = [
            node.create_subscription(
                TFMessage, tf_topic, self._on_tf, dynamic, callback_group=callback_group
            ),
            node.create_subscription(
                TFMessage, static_topic, self._on_static, static, callback_group=callback_group
            ),
        ]

    def _on_tf(self, msg: TFMessage) -> None:
        self._take(msg, static=False)

    def _on_static(self, msg: TFMessage) -> None:
        self._take(msg, static=True)

    def _take(self, msg: TFMessage, static: bool) -> None:
        for t in msg.transforms:
            self.buffer.set(t.header.frame_id, t.child_frame_id, Pose2D.of(t.transform), static)
