"""`sacplanner dashboard` in a real headless Chromium (Debian's, driven by Playwright): the
page of a running edge (one pipeline worker, two simulated robots) shows the robots move,
fills its tables, and sends a robot a goal where the map is clicked. A page error or a
console error fails the test; a screenshot is left in the test's tmp directory."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from edgeutil import served_sim_fleet
from netutil import loopback_endpoint
from waiting import wait_for

from common.grid import save_map
from common.messages import STATUS_STATES

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# What works as root on a machine with no network beyond loopback (no sandbox, no GPU, no
# background connections that would be refused).
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
WAIT_S = 20.0
ROBOTS = ("r1", "r2")
GOAL = (6.0, 7.0)  # in the open room (12 x 8 m), over 2 m from the robots' lane (y 4.0-4.6)

pytestmark = [
    pytest.mark.xdist_group("dashboard"),
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Debian's chromium (make test)"),
]


def _start_dashboard(args: list[str]) -> tuple[subprocess.Popen, str]:
    """`sacplanner dashboard ARGS` on a free port; the process and its URL."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sacplanner.cli", "dashboard", "--listen", "127.0.0.1:0", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()  # "dashboard on http://127.0.0.1:PORT/" once it listens
    if not line.startswith("dashboard on "):
        proc.kill()
        raise AssertionError(f"the dashboard did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc, line.split()[-1]


@pytest.fixture(scope="module")
def edge(tmp_path_factory) -> Iterator[tuple[str, Path]]:
    """A worker serving two simulated robots in the open room; the endpoint and the map."""
    endpoint = loopback_endpoint()
    with served_sim_fleet(endpoint, "dash-w0", ROBOTS, WAIT_S) as (sim, _):
        map_yaml = save_map(sim.known_map, tmp_path_factory.mktemp("map") / "open.yaml")
        yield endpoint, map_yaml


@pytest.fixture
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def _open(browser, url: str, errors: list[str]):
    page = browser.new_page(viewport={"width": 1500, "height": 1000})
    page.on("pageerror", lambda err: errors.append(f"page error: {err}"))
    page.on(
        "console",
        lambda msg: errors.append(f"console: {msg.text}") if msg.type == "error" else None,
    )
    page.goto(url)
    return page


def _cell(page, robot: str, name: str) -> str:
    return page.inner_text(f'#robots tr[data-robot="{robot}"] td.{name}')


@pytest.mark.timeout(120)
def test_the_dashboard_shows_the_robots_move_and_sends_a_goal_where_clicked(
    edge, browser, tmp_path
):
    endpoint, map_yaml = edge
    proc, url = _start_dashboard(["--connect", endpoint, "--map", str(map_yaml), "--allow-goals"])
    errors: list[str] = []
    try:
        page = _open(browser, url, errors)
        for robot in ROBOTS:
            page.wait_for_selector(f'#robots tr[data-robot="{robot}"] td.pose', timeout=15_000)
        every_pose = "[...document.querySelectorAll('#robots td.pose')]"
        page.wait_for_function(
            f"() => {every_pose}.every(td => td.textContent !== '-')", timeout=15_000
        )
        # The state table fills: every robot has a state and a round trip, the worker a row.
        rows = page.eval_on_selector_all(
            "#robots tbody tr", "rows => rows.map(r => [...r.cells].map(c => c.textContent))"
        )
        assert sorted(row[0] for row in rows) == list(ROBOTS)
        assert all(row[1] in STATUS_STATES for row in rows), rows
        assert all(row[7] != "-" for row in rows), rows  # round-trip p99
        page.wait_for_selector("#services tbody tr", timeout=10_000)
        assert "worker/dash-w0" in page.inner_text("#services tbody")
        # A click on the map sends the selected robot (r2) a goal there.
        page.click('#robots tr[data-robot="r2"]')
        page.wait_for_selector('#robots tr.selected[data-robot="r2"]')
        box = page.locator("#map").bounding_box()
        px, py = page.evaluate(
            """([x, y]) => { const l = document.getElementById('map')._fullLayout;
                 return [l.xaxis._offset + l.xaxis.l2p(x), l.yaxis._offset + l.yaxis.l2p(y)]; }""",
            list(GOAL),
        )
        page.mouse.click(box["x"] + px, box["y"] + py)
        page.wait_for_function(
            "() => document.getElementById('message').textContent.includes('sent to r2')",
            timeout=10_000,
        )

        def goal_of_r2() -> tuple[float, float]:
            return tuple(float(v) for v in _cell(page, "r2", "goal-at").split(","))

        def at_the_click() -> bool:
            x, y = goal_of_r2()
            return abs(x - GOAL[0]) < 0.2 and abs(y - GOAL[1]) < 0.2

        assert wait_for(at_the_click, 10.0, 0.2), goal_of_r2()
        # The robot moves: bound for a goal over 2 m away, its pose changes between reads.
        before = _cell(page, "r2", "pose")
        assert wait_for(lambda: _cell(page, "r2", "pose") != before, 10.0, 0.2), before
        time.sleep(1.5)  # past the agent's goal period: the goal stays the clicked one
        assert at_the_click(), goal_of_r2()
        page.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
    finally:
        proc.terminate()
        proc.wait(10)
    assert not errors, errors


def test_goals_are_refused_without_the_flag_and_bad_ones_always(edge):
    endpoint, _ = edge
    proc, url = _start_dashboard(["--connect", endpoint])
    try:

        def post(body: object) -> int:
            request = urllib.request.Request(
                url + "api/goal",
                data=json.dumps(body).encode(),
                headers={"Content-Type": "application/json"},
            )
            try:
                with urllib.request.urlopen(request, timeout=10) as reply:
                    return reply.status
            except urllib.error.HTTPError as err:
                return err.code

        assert post({"robot_id": "r1", "x": 1.0, "y": 1.0}) == 403
        with urllib.request.urlopen(url + "api/config", timeout=10) as reply:
            assert json.loads(reply.read())["allow_goals"] is False
        with urllib.request.urlopen(url + "api/map", timeout=10) as reply:
            assert json.loads(reply.read()) is None  # no --map
    finally:
        proc.terminate()
        proc.wait(10)
    allowed, url = _start_dashboard(["--connect", endpoint, "--allow-goals"])
    try:
        for bad in ({"robot_id": "r/1", "x": 1, "y": 1}, {"robot_id": "r1", "x": "a", "y": 1},
                    {"x": 1, "y": 1}, [1, 2]):  # fmt: skip
            request = urllib.request.Request(
                url + "api/goal", data=json.dumps(bad).encode(), method="POST"
            )
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(request, timeout=10)
            assert refused.value.code == 400, bad
    finally:
        allowed.terminate()
        allowed.wait(10)
