"""``sacplanner top``: a live terminal view of the fleet, read from Zenoh.

One table of robots (state, goal outcome, distance to goal, command age, round-trip p99,
shield interventions and watchdog stops, recoveries) and one of the edge's services and
workers (serving, robots, admission, tick cost, what they processed, rejected, refused).
Sorted by `--sort`; in a terminal, keys change it live: ``s`` next column, ``r`` reverse,
``q`` quit. ``--once`` prints one view and exits.
"""

from __future__ import annotations

import math
import select
import sys
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

from rich import box
from rich.console import Console, Group
from rich.table import Table

from common.transport import open_session_retrying
from sacplanner.edge_options import add_connect_option, client_settings
from sacplanner.fleet_view import FleetView, RobotView

REFRESH_S = 0.5


def _status(view: RobotView, name: str, default: Any = None) -> Any:
    return default if view.status is None else getattr(view.status, name)


# Sort keys: column name -> value of a robot (missing values last).
SORT_KEYS: dict[str, Callable[[RobotView], Any]] = {
    "robot": lambda v: v.robot_id,
    "state": lambda v: _status(v, "state", "~"),
    "goal": lambda v: _status(v, "goal_outcome") or "~",
    "distance": lambda v: _or_inf(_status(v, "distance_to_goal")),
    "age": lambda v: _or_inf(_status(v, "command_age")),
    "latency": lambda v: _or_inf(_status(v, "round_trip_p99")),
    "shield": lambda v: -_status(v, "shield_interventions", 0),
    "watchdog": lambda v: -_status(v, "watchdog_stops", 0),
}


def register(sub) -> None:
    p = sub.add_parser("top", help="live terminal view of the fleet and the edge (from Zenoh)")
    add_connect_option(p)
    p.add_argument("--sort", choices=list(SORT_KEYS), default="robot", help="robots sorted by")
    p.add_argument("--reverse", action="store_true", help="sort the other way")
    p.add_argument("--once", action="store_true", help="print one view after --wait s and exit")
    p.add_argument("--wait", type=float, default=2.0, help="with --once: seconds to listen")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to reach the edge")
    p.set_defaults(func=run)


def _or_inf(value: float | None) -> float:
    return math.inf if value is None else value


def _ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{1000 * seconds:.0f}"


def _table(title: str, caption: str, texts: tuple[str, ...], figures: tuple[str, ...]) -> Table:
    """A compact table: text columns on the left (never wrapped), figures right-aligned."""
    t = Table(title=title, caption=caption, box=box.SIMPLE_HEAD, pad_edge=False)
    for name in texts:
        t.add_column(name, no_wrap=True)
    for name in figures:
        t.add_column(name, justify="right")
    return t


def robots_table(robots: dict[str, RobotView], sort: str, reverse: bool) -> Table:
    now = time.monotonic()
    order = sorted(robots.values(), key=SORT_KEYS[sort], reverse=reverse)
    arrow = "v" if reverse else "^"
    t = _table(
        f"robots ({len(robots)}), sorted by {sort} {arrow}",
        "to goal m | cmd age ms | rtt p99 ms (round trip) | shield interventions | "
        "watchdog stops | recoveries",
        ("robot", "state", "goal"),
        ("to goal", "age", "rtt p99", "shield", "wdog", "recov", "seen"),
    )
    for view in order:
        s = view.status
        if s is None:
            t.add_row(view.robot_id, "-", "-", "-", "-", "-", "-", "-", "-", _seen(now, view))
            continue
        distance = "-" if s.distance_to_goal is None else f"{s.distance_to_goal:.2f}"
        t.add_row(
            view.robot_id,
            s.state,
            s.goal_outcome or "-",
            distance,
            _ms(s.command_age),
            _ms(s.round_trip_p99),
            str(s.shield_interventions),
            str(s.watchdog_stops),
            str(s.recoveries) + (f" {s.recovery}" if s.recovery else ""),
            _seen(now, view),
        )
    return t


def _seen(now: float, view: RobotView) -> str:
    return f"{now - view.seen:.1f}s"


def services_table(services: dict[str, dict[str, Any]]) -> Table:
    t = _table(
        f"services ({len(services)})",
        "adm: admitted/capacity | tick: cost of a robot tick, ms | sent: published | "
        "rej: rejected inputs | ref: refused ticks | drop: stale or late ticks",
        ("service/instance",),
        ("up", "robots", "owned", "adm", "tick", "sent", "rej", "ref", "drop"),
    )
    for key, h in sorted(services.items()):
        admission = h.get("admission") or {}
        capacity = admission.get("capacity")
        admitted = (
            "-" if "admitted" not in admission
            else f"{admission['admitted']}/{'-' if capacity is None else capacity}"
        )  # fmt: skip
        cost = admission.get("cost_ms")
        t.add_row(
            key,
            "yes" if h.get("serving") is True else "NO",
            str(len(h.get("robots", []))),
            str(len(h["owned"])) if "owned" in h else "-",
            admitted,
            "-" if cost is None else f"{cost:.1f}",
            str(h.get("processed", 0)),
            str(sum((h.get("rejected") or {}).values())),
            str(h.get("refused", 0)),
            str(h.get("dropped_stale", 0) + h.get("dropped_late", 0)),
        )
    return t


def render(view: FleetView, sort: str = "robot", reverse: bool = False) -> Group:
    """The whole screen: robots, then services."""
    return Group(robots_table(view.robots(), sort, reverse), services_table(view.services()))


def run(args) -> int:
    settings = client_settings(args)
    console = Console()
    try:
        with (
            open_session_retrying(settings, timeout_s=args.timeout) as session,
            FleetView(session) as view,
        ):
            if args.once:
                time.sleep(args.wait)
                console.print(render(view, args.sort, args.reverse))
                return 0
            return _live(console, view, args.sort, args.reverse)
    except TimeoutError as err:
        print(f"sacplanner top: {err}", file=sys.stderr)
        return 1


def _live(console: Console, view: FleetView, sort: str, reverse: bool) -> int:
    from rich.live import Live

    columns = list(SORT_KEYS)
    state = {"sort": sort, "reverse": reverse}
    quit_ = threading.Event()
    with _keys(quit_, state, columns), Live(console=console, screen=False) as live:
        while not quit_.wait(REFRESH_S):
            live.update(render(view, state["sort"], state["reverse"]))
    return 0


@contextmanager
def _keys(quit_: threading.Event, state: dict, columns: list[str]):
    """In a terminal: read single keys (s: next sort column, r: reverse, q: quit)."""
    if not sys.stdin.isatty():
        yield
        return
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)

    def read() -> None:
        while not quit_.is_set():
            if not select.select([sys.stdin], [], [], 0.2)[0]:
                continue
            key = sys.stdin.read(1)
            if key == "q":
                quit_.set()
            elif key == "s":
                state["sort"] = columns[(columns.index(state["sort"]) + 1) % len(columns)]
            elif key == "r":
                state["reverse"] = not state["reverse"]

    reader = threading.Thread(target=read, name="top-keys", daemon=True)
    reader.start()
    try:
        yield
    finally:
        quit_.set()
        reader.join(1.0)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
