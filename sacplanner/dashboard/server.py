"""The dashboard's web server (aiohttp): the page, its script and Plotly from the installed
package, the map, a WebSocket that pushes the fleet's state, and goals from map clicks.

Routes:
    GET  /                 the page
    GET  /static/{file}    its script and style; plotly.min.js from the plotly package
    GET  /api/config       {allow_goals, footprint: {length, width}, update_s}
    GET  /api/map          the map (sacplanner.dashboard.snapshot.map_payload) or null
    GET  /ws               a WebSocket: the fleet's state every `update_s` (JSON)
    POST /api/goal         {robot_id, x, y[, yaw]}: 403 unless goals are allowed, 400 on bad
                           input, 503 when no edge takes the robot's goals; else the goal_id
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import plotly
import zenoh
from aiohttp import WSMsgType, web

from common import keys
from common.grid import OccupancyGrid
from common.messages import Goal
from common.robot import Footprint
from sacplanner.commands.goal import make_goal, send_goal
from sacplanner.dashboard.snapshot import fleet_payload, map_payload
from sacplanner.fleet_view import FleetView

log = logging.getLogger(__name__)

UPDATE_S = 0.25
GOAL_TIMEOUT_S = 3.0
STATIC = resources.files("sacplanner.dashboard") / "static"
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
STATIC_FILES = {"app.js": "text/javascript", "style.css": "text/css"}


class Dashboard:
    """The web app around one fleet view; goals go out on `session` (as `sacplanner goal`)."""

    def __init__(
        self,
        view: FleetView,
        session: zenoh.Session,
        grid: OccupancyGrid | None = None,
        footprint: Footprint | None = None,
        allow_goals: bool = False,
        prefix: str = keys.DEFAULT_PREFIX,
        update_s: float = UPDATE_S,
    ) -> None:
        self.view = view
        self.session = session
        self.prefix = prefix
        self.allow_goals = allow_goals
        self.update_s = update_s
        self.footprint = footprint or Footprint()
        self._map = json.dumps(map_payload(grid))
        self.app = web.Application()
        self.app.add_routes(
            [
                web.get("/", self._index),
                web.get("/static/plotly.min.js", self._plotly),
                web.get("/static/{name}", self._static),
                web.get("/api/config", self._config),
                web.get("/api/map", self._map_json),
                web.get("/ws", self._websocket),
                web.post("/api/goal", self._goal),
            ]
        )

    # --- pages -----------------------------------------------------------------------------

    async def _index(self, _request: web.Request) -> web.Response:
        return web.Response(text=(STATIC / "index.html").read_text(), content_type="text/html")

    async def _plotly(self, _request: web.Request) -> web.FileResponse:
        return web.FileResponse(PLOTLY_JS, headers={"Content-Type": "text/javascript"})

    async def _static(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        return web.Response(text=(STATIC / name).read_text(), content_type=STATIC_FILES[name])

    async def _config(self, _request: web.Request) -> web.Response:
        return web.json_response(
            {
                "allow_goals": self.allow_goals,
                "footprint": {"length": self.footprint.length, "width": self.footprint.width},
                "update_s": self.update_s,
            }
        )

    async def _map_json(self, _request: web.Request) -> web.Response:
        return web.Response(text=self._map, content_type="application/json")

    # --- live state ------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        return fleet_payload(self.view.robots(), self.view.services(), self.view.rejected)

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        reader = asyncio.ensure_future(self._drain(ws))
        try:
            while not ws.closed and not reader.done():
                await ws.send_str(json.dumps(self.snapshot()))
                await asyncio.sleep(self.update_s)
        except ConnectionResetError:
            pass  # the page went away
        finally:
            reader.cancel()
        return ws

    @staticmethod
    async def _drain(ws: web.WebSocketResponse) -> None:
        """Read (and ignore) what the page sends, so a close is noticed."""
        async for message in ws:
            if message.type == WSMsgType.ERROR:
                break

    # --- goals -----------------------------------------------------------------------------

    async def _goal(self, request: web.Request) -> web.Response:
        if not self.allow_goals:
            raise web.HTTPForbidden(text="goals from the dashboard are off (--allow-goals)")
        try:
            body = await request.json()
            goal = _goal_from(body)
        except (ValueError, TypeError, KeyError) as err:
            raise web.HTTPBadRequest(text=f"bad goal: {err}") from None
        sent = await asyncio.get_running_loop().run_in_executor(
            None, send_goal, self.session, goal, GOAL_TIMEOUT_S
        )
        if not sent:
            raise web.HTTPServiceUnavailable(text=f"nobody takes goals of {goal.robot_id}")
        log.info("goal %d for %s from the dashboard: (%.2f, %.2f)", goal.goal_id,
                 goal.robot_id, goal.x, goal.y)  # fmt: skip
        return web.json_response({"robot_id": goal.robot_id, "goal_id": goal.goal_id})


def _goal_from(body: Any) -> Goal:
    """A Goal from the page's JSON, with a new goal_id (as `sacplanner goal` makes it)."""
    if not isinstance(body, dict):
        raise ValueError("expected a JSON object")
    robot_id = keys.validate_robot_id(body["robot_id"])
    return make_goal(robot_id, float(body["x"]), float(body["y"]), float(body.get("yaw", 0.0)))


def serve(
    dashboard: Dashboard,
    host: str,
    port: int,
    stop: threading.Event,
    on_listening: Callable[[str], None] | None = None,
) -> None:
    """Run the web server until `stop` is set; `on_listening(url)` once it listens (port 0:
    the one the system chose)."""
    asyncio.run(_serve(dashboard, host, port, stop, on_listening))


async def _serve(dashboard, host, port, stop, on_listening) -> None:
    runner = web.AppRunner(dashboard.app, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, host, port, shutdown_timeout=1.0)
    await site.start()
    bound = runner.addresses[0][1]
    url = f"http://{host}:{bound}/" if ":" not in host else f"http://[{host}]:{bound}/"
    log.info("dashboard on %s", url)
    if on_listening is not None:
        on_listening(url)
    try:
        while not stop.is_set():
            await asyncio.sleep(0.1)
    finally:
        await runner.cleanup()
