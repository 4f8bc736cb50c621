"""``sacplanner demo``: the edge services and a simulated fleet as separate processes
talking Zenoh over loopback (peer mode, no router), with a live status table, a
final table of outcomes and trajectory pictures. Ctrl-C stops everything cleanly."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.live import Live

POLL_S = 0.5


def register(sub) -> None:
    p = sub.add_parser("demo", help="edge services + simulated robots over Zenoh, live")
    p.add_argument("--robots", type=int, default=3, help="simulated robots in one world")
    p.add_argument("--planner", choices=["sac", "dwa", "sp"], default="sac")
    p.add_argument("--scenario", default="open", help="open | c1 | c2 | c3 | c4")
    p.add_argument("--duration", type=float, default=60.0, help="longest run, s")
    p.add_argument("--out", type=Path, default=Path("demo"), help="pictures and JSON")
    p.add_argument("--json", type=Path, default=None, help="write the outcome here")
    p.add_argument("--port", type=int, default=None, help="edge port (default 7447 if free)")
    p.set_defaults(func=run)


def _port(preferred: int | None) -> int:
    for port in [preferred] if preferred else [7447, 0]:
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


def _run(args, edge_log, agent_log) -> int:
    from common.config import AgentZenohSettings
    from common.transport import open_session_retrying
    from sacplanner.demo_view import FleetStatus, outcome_table, plot_fleet

    console = Console()
    port = _port(args.port)
    endpoint = f"tcp/127.0.0.1:{port}"
    trajectories = args.out / "trajectories.json"
    robots = [f"r{i + 1}" for i in range(args.robots)]
    edge = subprocess.Popen(
        _cli("serve", "--planner", args.planner, "--listen", endpoint),
        stdout=subprocess.DEVNULL,
        stderr=edge_log,
    )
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
        with open_session_retrying(viewer, timeout_s=30) as session:
            status = FleetStatus(session)
            with Live(status.table("fleet"), console=console, refresh_per_second=2) as live:
                while fleet.poll() is None:
                    time.sleep(POLL_S)
                    live.update(status.table(f"fleet ({args.planner})"))
                    snap = status.snapshot()
                    if len(snap) == len(robots) and all(
                        s.state == "goal_reached" for s, _ in snap.values()
                    ):
                        _stop(fleet)  # every robot is there: end the run early
                    if edge.poll() is not None:
                        console.print("[red]the edge exited; see edge.log[/red]")
                        _stop(fleet)
            status.close()
    except KeyboardInterrupt:
        interrupted = True
        _stop(fleet)
    finally:
        _stop(fleet)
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
