"""``sacplanner demo``: the edge services and a simulated fleet as separate processes
talking Zenoh over loopback (peer mode, no router), with a live status table, the fleet
dashboard in a browser (its address printed; up while the demo runs), a final table of
outcomes and trajectory pictures. Ctrl-C stops everything cleanly.

The default scene, "crossing", is a fleet that shares one room: robots crossing one
another's paths while a pedestrian walks across (sim.scenarios.crossing)."""

from __future__ import annotations

import json
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.live import Live

POLL_S = 0.5
DASHBOARD_PORT = 8080
DASHBOARD_START_S = 60.0  # it loads the edge's modules before it listens


def register(sub) -> None:
    p = sub.add_parser("demo", help="edge services + simulated robots over Zenoh, live")
    p.add_argument("--robots", type=int, default=3, help="simulated robots in one world")
    p.add_argument("--planner", choices=["sac", "dwa", "sp"], default="sac")
    p.add_argument(
        "--scenario", default="crossing", help="crossing (1-4 robots) | open | c1 | c2 | c3 | c4"
    )
    p.add_argument("--duration", type=float, default=60.0, help="longest run, s")
    p.add_argument("--out", type=Path, default=Path("demo"), help="pictures and JSON")
    p.add_argument("--json", type=Path, default=None, help="write the outcome here")
    p.add_argument("--port", type=int, default=None, help="edge port (default 7447 if free)")
    p.add_argument(
        "--dashboard-port",
        type=int,
        default=DASHBOARD_PORT,
        help=f"port of the fleet dashboard on 127.0.0.1 (default {DASHBOARD_PORT}, or a free "
        "one if taken; -1: no dashboard)",
    )
    p.set_defaults(func=run)


def _port(preferred: int | None, default: int = 7447) -> int:
    for port in [preferred] if preferred else [default, 0]:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
                return s.getsockname()[1]
            except OSError:
                continue
    raise RuntimeError(f"port {preferred} is taken")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "sacplanner.cli", *args]


def _stop(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run(args) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "edge.log", "w") as edge_log, open(args.out / "agent.log", "w") as log:
        return _run(args, edge_log, log)


def _scene_map(scenario: str, robots: int, out: Path) -> Path:
    """The scene's static map as map_server YAML, for the dashboard to draw."""
    from common.grid import save_map
    from sim.driver import SimWorld

    world = SimWorld.from_scenario(scenario, robots=robots)
    return save_map(world.world.grid, out / f"scene_{scenario}.map.yaml")


def _start_dashboard(
    args, endpoint: str, scene: Path, log_file
) -> tuple[subprocess.Popen | None, str | None]:
    """`sacplanner dashboard` for the demo's edge; the process and its address once it
    listens (None, None when off, or when it did not start: the demo runs without it)."""
    if args.dashboard_port < 0:
        return None, None
    port = _port(None, args.dashboard_port)
    proc = subprocess.Popen(
        _cli("dashboard", "--connect", endpoint, "--map", str(scene),
             "--listen", f"127.0.0.1:{port}", "--allow-goals"),
        stdout=subprocess.PIPE,
        stderr=log_file,
        text=True,
    )  # fmt: skip
    ready, _, _ = select.select([proc.stdout], [], [], DASHBOARD_START_S)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("dashboard on "):
        _stop(proc)
        return None, None
    return proc, line.split()[-1]


def _run(args, edge_log, agent_log) -> int:
    from common.config import AgentZenohSettings
    from common.transport import open_session_retrying
    from sacplanner.commands.top import robots_table
    from sacplanner.demo_view import outcome_table, plot_fleet
    from sacplanner.fleet_view import FleetView

    console = Console()
    try:
        scene = _scene_map(args.scenario, args.robots, args.out)  # before anything starts
    except ValueError as err:
        console.print(f"[red]sacplanner demo: {err}[/red]")
        return 2
    port = _port(args.port)
    endpoint = f"tcp/127.0.0.1:{port}"
    trajectories = args.out / "trajectories.json"
    robots = [f"r{i + 1}" for i in range(args.robots)]
    edge = subprocess.Popen(
        _cli("serve", "--planner", args.planner, "--listen", endpoint),
        stdout=subprocess.DEVNULL,
        stderr=edge_log,
    )
    with open(args.out / "dashboard.log", "w") as dashboard_log:
        dashboard, url = _start_dashboard(args, endpoint, scene, dashboard_log)
    if url is not None:
        console.print(
            f"[bold]dashboard: {url}[/bold] (open it in a browser; up while the demo runs)"
        )
    elif args.dashboard_port >= 0:
        console.print(f"[yellow]the dashboard did not start; see {args.out / 'dashboard.log'}[/]")
    agent_cmd = [
        "agent",
        "--scenario",
        args.scenario,
        "--connect",
        endpoint,
        "--planner",
        args.planner,
        "--duration",
        str(args.duration),
        "--trajectories",
        str(trajectories),
    ]
    for rid in robots:
        agent_cmd += ["--robot-id", rid]
    fleet = subprocess.Popen(
        _cli(*agent_cmd),
        stdout=subprocess.PIPE,
        text=True,
        stderr=agent_log,
    )
    console.print(
        f"edge on {endpoint} (planner {args.planner}), {len(robots)} robots in "
        f"'{args.scenario}'; Ctrl-C stops"
    )
    interrupted = False
    try:
        viewer = AgentZenohSettings(mode="client", connect=[endpoint])  # the edge routes for it
        with (
            open_session_retrying(viewer, timeout_s=30) as session,
            FleetView(session) as view,
            Live(robots_table({}, "robot", False), console=console, refresh_per_second=2) as live,
        ):
            while fleet.poll() is None:
                time.sleep(POLL_S)
                seen = view.robots()
                live.update(robots_table(seen, "robot", False))
                if len(seen) == len(robots) and all(
                    r.status is not None and r.status.state == "goal_reached" for r in seen.values()
                ):
                    _stop(fleet)  # every robot is there: end the run early
                if edge.poll() is not None:
                    console.print("[red]the edge exited; see edge.log[/red]")
                    _stop(fleet)
    except KeyboardInterrupt:
        interrupted = True
        _stop(fleet)
    finally:
        _stop(fleet)
        if dashboard is not None:
            _stop(dashboard)
        _stop(edge)
    summaries = {}
    for line in (fleet.stdout.read() if fleet.stdout else "").splitlines():
        if line.startswith("{"):
            s = json.loads(line)
            summaries[s["robot_id"]] = s
    console.print(outcome_table(summaries))
    if trajectories.exists():
        data = json.loads(trajectories.read_text())
        png = args.out / f"fleet_{args.scenario}_{args.planner}.png"
        plot_fleet(
            args.out / data["map"],
            data["robots"],
            png,
            f"{len(robots)} robots, {args.scenario}, planner {args.planner}",
        )
        console.print(f"trajectories: {png}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"planner": args.planner, "scenario": args.scenario, "robots": summaries}, indent=2
            )
        )
    if interrupted:
        return 130
    # The demo ran when every robot reported; where each got to is in the table and JSON.
    return 0 if len(summaries) == len(robots) and edge.returncode in (0, -2, 130) else 1
