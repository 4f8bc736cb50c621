"""deploy/zenoh/router-secure.json5 enforced by a real Zenoh router on loopback.

The router is the shipped config (robots r1..r3) with two settings replaced: a free listen
port and a test credentials file. Clients are the shipped templates (client-robot.json5,
client-service.json5) with the endpoint and a user's credentials filled in.

What a denial looks like in Zenoh 1.10, determined here: a client without (valid)
credentials cannot open a session at all (zenoh.open raises ZError: the router refuses the
transport); a peer-mode session without credentials opens but never links to the router.
An authenticated client whose message the access control denies gets no error: the message
is dropped at the router, so a denial is asserted as "not received within NOT_RECEIVED_S"
next to an allowed control that is received in the same test. The control goes first, put
until it arrives: then the route it proves (the subscriber known at the router) is in place
before the denied attempt, with no fixed wait for declarations to travel. Denied and
control messages carry different payloads, so one key can serve both.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import json5
import pytest
import zenoh
from netutil import loopback_endpoint

from common import keys
from common.keys import Topic
from common.transport import is_connected, wait_until

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
ROUTER_SECURE = ZENOH_DIR / "router-secure.json5"
MAKE_CREDENTIALS = ZENOH_DIR / "make-credentials.sh"
MAKE_CERTS = ZENOH_DIR / "make-certs.sh"
SHIPPED_ROBOTS = ("r1", "r2", "r3")
# The users make-credentials.sh issues besides the robots: services, operators, mesh, sim.
OTHER_USERS = ("costmap", "waypoint", "inference", "worker", "ops", "router", "sim")
PASSWORDS = {user: f"test-{user}-pw" for user in (*SHIPPED_ROBOTS, *OTHER_USERS)}
WAIT_S = 5.0  # an allowed message arrives well within this
NOT_RECEIVED_S = 1.5  # a denied one has not arrived after this
PUT_PERIOD_S = 0.1
DENIED = b"denied"  # the payload of every attempt the access control must drop
CONTROL = b"control"  # the payload of the allowed controls


# --- router and clients ---------------------------------------------------------------------


def router_config(path: Path, endpoint: str, dictionary: Path) -> zenoh.Config:
    config = zenoh.Config.from_file(str(path))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary)))
    return config


def client_config(
    endpoint: str,
    user: str | None,
    password: str | None = None,
    template: str = "client-service.json5",
    mode: str = "client",
) -> zenoh.Config:
    config = zenoh.Config.from_file(str(ZENOH_DIR / template))
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/timeout_ms", "3000")
    if mode == "peer":
        config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return config


@pytest.fixture(scope="module")
def router(tmp_path_factory) -> Iterator[str]:
    """Endpoint of a router running the shipped router-secure.json5."""
    dictionary = tmp_path_factory.mktemp("secure") / "credentials.txt"
    dictionary.write_text("".join(f"{user}:{pw}\n" for user, pw in PASSWORDS.items()))
    endpoint = loopback_endpoint()
    session = zenoh.open(router_config(ROUTER_SECURE, endpoint, dictionary))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def login(router) -> Iterator[Callable[[str], zenoh.Session]]:
    """`login(user)`: a new client session with that user's credentials, closed after."""
    with ExitStack() as stack:

        def open_as(user: str) -> zenoh.Session:
            template = "client-robot.json5" if user in SHIPPED_ROBOTS else "client-service.json5"
            session = zenoh.open(client_config(router, user, PASSWORDS[user], template))
            stack.callback(session.close)
            return session

        yield open_as


class Inbox:
    """Every (key, payload) one subscriber has received, kept."""

    def __init__(self, session: zenoh.Session, key_expr: str):
        self._seen: set[tuple[str, bytes]] = set()
        self._changed = threading.Condition()
        self.subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._changed:
            self._seen.add((str(sample.key_expr), sample.payload.to_bytes()))
            self._changed.notify_all()

    def has(self, key: str, payload: bytes | None = None) -> bool:
        with self._changed:
            return any(k == key and payload in (None, p) for k, p in self._seen)

    def wait_for(self, key: str, timeout_s: float = WAIT_S) -> bool:
        """Whether `key` has arrived, waiting up to `timeout_s` for it."""
        with self._changed:
            return self._changed.wait_for(lambda: self.has(key), timeout_s)

    def received(self, payload: bytes | None = None) -> set[str]:
        """Every key received so far (with that payload, if given)."""
        with self._changed:
            return {k for k, p in self._seen if payload in (None, p)}


def put_for(
    session: zenoh.Session, key: str, duration_s: float = NOT_RECEIVED_S, payload: bytes = DENIED
) -> None:
    """Put on `key` every PUT_PERIOD_S for `duration_s`, through a declared publisher."""
    publisher = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            publisher.put(payload)
            time.sleep(PUT_PERIOD_S)
    finally:
        publisher.undeclare()


def put_until(session: zenoh.Session, key: str, *inboxes: Inbox, timeout_s: float = WAIT_S) -> bool:
    """Put CONTROL on `key` every PUT_PERIOD_S until every inbox has it (False: not in time)."""
    publisher = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout_s

        def arrived() -> bool:
            if all(inbox.has(key, CONTROL) for inbox in inboxes):
                return True
            publisher.put(CONTROL)
            return False

        while not arrived():
            if time.monotonic() >= deadline:
                return False
            time.sleep(PUT_PERIOD_S)
        return True
    finally:
        publisher.undeclare()


def scan(robot: str) -> str:
    return keys.robot_key(robot, Topic.SCAN)


def cmd_vel(robot: str) -> str:
    return keys.robot_key(robot, Topic.CMD_VEL)


# --- authentication -------------------------------------------------------------------------


def test_a_client_without_credentials_cannot_open_a_session(router):
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, None))
    # control: the same config with a robot's credentials opens and links to the router
    with zenoh.open(client_config(router, "r1", PASSWORDS["r1"])) as session:
        assert is_connected(session)


def test_a_wrong_password_cannot_open_a_session(router):
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, "r1", PASSWORDS["r2"]))
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, "intruder", "whatever"))


def test_a_peer_without_credentials_never_links_nor_delivers(router, login):
    inbox = Inbox(login("costmap"), keys.robot_wildcard(Topic.SCAN))
    # control: the same subscriber gets r1's own scan
    assert put_until(login("r1"), scan("r1"), inbox)
    with zenoh.open(client_config(router, None, mode="peer")) as anonymous:
        deadline = time.monotonic() + NOT_RECEIVED_S
        assert not wait_until(lambda: is_connected(anonymous), deadline)
        put_for(anonymous, scan("r1"))
    assert not inbox.has(scan("r1"), DENIED)


# --- what a robot may publish ---------------------------------------------------------------


def test_a_robot_cannot_publish_another_robots_scan(login):
    inbox = Inbox(login("costmap"), keys.robot_wildcard(Topic.SCAN))
    r1 = login("r1")
    assert put_until(r1, scan("r1"), inbox)  # control
    put_for(r1, scan("r2"))
    assert inbox.received() == {scan("r1")}


@pytest.mark.parametrize("victim", ["r1", "r2"], ids=["own", "other"])
def test_a_robot_cannot_publish_any_cmd_vel(login, victim):
    robot_inbox = Inbox(login(victim), cmd_vel(victim))
    observer = Inbox(login("ops"), keys.robot_wildcard(Topic.CMD_VEL))
    # control: the inference service's command on the same key reaches both
    assert put_until(login("inference"), cmd_vel(victim), robot_inbox, observer)
    put_for(login("r1"), cmd_vel(victim))
    assert robot_inbox.received(DENIED) == set()
    assert observer.received(DENIED) == set()


def test_a_robot_cannot_hold_another_robots_liveliness_token(login):
    tokens: queue.Queue[str] = queue.Queue()
    # With history: the tokens the router holds arrive whichever declaration reaches it first.
    login("costmap").liveliness().declare_subscriber(
        keys.robot_alive_wildcard(), lambda sample: tokens.put(str(sample.key_expr)), history=True
    )
    r1 = login("r1")
    r1.liveliness().declare_token(keys.robot_alive_key("r2"))
    r1.liveliness().declare_token(keys.robot_alive_key("r1"))  # control
    seen = {tokens.get(timeout=WAIT_S)}
    deadline = time.monotonic() + NOT_RECEIVED_S
    while (remaining := deadline - time.monotonic()) > 0:
        try:
            seen.add(tokens.get(timeout=remaining))
        except queue.Empty:
            break
    assert seen == {keys.robot_alive_key("r1")}


# --- what a robot may receive ---------------------------------------------------------------


def test_a_robot_cannot_subscribe_to_another_robots_cmd_vel(login):
    own = Inbox(login("r1"), cmd_vel("r1"))
    snooping = Inbox(login("r1"), cmd_vel("r2"))
    wildcard = Inbox(login("r1"), keys.robot_wildcard(Topic.CMD_VEL))
    r2 = Inbox(login("r2"), cmd_vel("r2"))
    inference = login("inference")
    assert put_until(inference, cmd_vel("r2"), r2), "control: r2 gets its own command"
    assert put_until(inference, cmd_vel("r1"), own), "control: r1 gets its own command"
    put_for(inference, cmd_vel("r2"))
    assert snooping.received() == set()
    assert wildcard.received() == set()


def test_a_robot_cannot_read_another_robots_scans(login):
    snooping = Inbox(login("r1"), scan("r2"))
    costmap = Inbox(login("costmap"), keys.robot_wildcard(Topic.SCAN))
    r2 = login("r2")
    assert put_until(r2, scan("r2"), costmap), "control: the costmap service gets r2's scan"
    put_for(r2, scan("r2"))
    assert snooping.received() == set()


def test_a_robot_cannot_query_service_health(login):
    health_key = keys.service_health_key("costmap", "test")
    costmap = login("costmap")
    costmap.declare_queryable(health_key, lambda query: query.reply(health_key, b"{}"))

    def answers(session: zenoh.Session) -> int:
        replies = session.get(keys.service_health_wildcard(), timeout=NOT_RECEIVED_S)
        return sum(reply.ok is not None for reply in replies)

    ops = login("ops")
    assert wait_until(lambda: answers(ops) == 1, time.monotonic() + WAIT_S)  # control
    assert answers(login("r1")) == 0


# --- what the services may do ---------------------------------------------------------------


def test_only_the_inference_service_may_publish_commands(login):
    robot = Inbox(login("r1"), cmd_vel("r1"))
    assert put_until(login("inference"), cmd_vel("r1"), robot)  # control
    for service in ("costmap", "waypoint"):
        put_for(login(service), cmd_vel("r1"), 0.7)
    assert robot.received(DENIED) == set()


def test_a_service_cannot_publish_robot_sensor_data(login):
    costmap = Inbox(login("costmap"), keys.robot_wildcard(Topic.SCAN))
    assert put_until(login("r1"), scan("r1"), costmap)  # control
    for service in ("inference", "waypoint", "worker"):
        put_for(login(service), scan("r2"), 0.7)
    assert costmap.received() == {scan("r1")}


def test_a_worker_reads_scans_answers_with_commands_and_refusals_and_sees_other_workers(login):
    worker = login("worker")
    scans = Inbox(worker, keys.robot_wildcard(Topic.SCAN))
    assert put_until(login("r1"), scan("r1"), scans)
    for topic in (Topic.CMD_VEL, Topic.REFUSAL):
        robot = Inbox(login("r1"), keys.robot_key("r1", topic))
        assert put_until(worker, keys.robot_key("r1", topic), robot), topic
    # Only an edge answers a robot: r2 may not refuse r1 (nor publish any refusal).
    observer = Inbox(login("ops"), keys.robot_wildcard(Topic.REFUSAL))
    assert put_until(worker, keys.robot_key("r1", Topic.REFUSAL), observer)  # control
    put_for(login("r2"), keys.robot_key("r1", Topic.REFUSAL))
    assert observer.received(DENIED) == set()
    # Workers share the robots by watching each other's liveliness tokens.
    tokens: queue.Queue[str] = queue.Queue()
    worker.liveliness().declare_subscriber(
        keys.service_alive_wildcard("worker"), lambda s: tokens.put(str(s.key_expr)), history=True
    )
    login("worker").liveliness().declare_token(keys.service_alive_key("worker", "w2"))
    assert tokens.get(timeout=WAIT_S) == keys.service_alive_key("worker", "w2")


def test_goal_results_reach_their_robot_and_cancels_come_from_it_or_ops_only(login):
    result = keys.robot_key("r1", Topic.GOAL_RESULT)
    for edge in ("worker", "waypoint"):  # the edge of either deployment tells the verdict
        assert put_until(login(edge), result, Inbox(login("r1"), result)), edge
    cancel = keys.robot_key("r1", Topic.CANCEL)
    edges = [Inbox(login(e), keys.robot_wildcard(Topic.CANCEL)) for e in ("worker", "waypoint")]
    robot = Inbox(login("r1"), cancel)
    assert put_until(login("ops"), cancel, *edges, robot)  # an operator's cancel
    own = keys.robot_key("r2", Topic.CANCEL)
    assert put_until(login("r2"), own, *edges)  # a robot's own
    # Another robot may neither cancel r1's goal nor tell r1 a verdict.
    told = Inbox(login("r1"), result)
    put_for(login("r2"), cancel)
    put_for(login("r2"), result, 0.7)
    assert robot.received(DENIED) == set() and told.received(DENIED) == set()
    assert all(cancel not in e.received(DENIED) for e in edges)


def test_an_operators_goal_reaches_its_robot_and_the_workers_plan_reaches_ops(login):
    goal = keys.robot_key("r1", Topic.GOAL)
    assert put_until(login("ops"), goal, Inbox(login("r1"), goal))  # sacplanner goal, dashboard
    plan = keys.robot_key("r1", Topic.WAYPOINT)
    assert put_until(
        login("worker"), plan, Inbox(login("ops"), keys.robot_wildcard(Topic.WAYPOINT))
    )
    # Another robot's goals stay out of reach: r2 cannot read r1's.
    theirs = Inbox(login("r2"), goal)
    put_for(login("ops"), goal)
    assert theirs.received(DENIED) == set()


def test_the_sim_user_acts_only_as_sim_robots(login):
    costmap = Inbox(login("costmap"), keys.robot_wildcard(Topic.SCAN))
    sim = login("sim")
    assert put_until(sim, scan("sim-3f2a9c1d7e4b"), costmap)  # control
    put_for(sim, scan("r1"))
    assert costmap.received() == {scan("sim-3f2a9c1d7e4b")}


# --- make-credentials.sh --------------------------------------------------------------------

needs_bash = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def run_script(script: Path, out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(script), "-o", str(out), *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def make_credentials(out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """make-credentials.sh into `out`, after make-certs.sh made the router's certificate
    there (for a fleet of one: what is under test is the credentials script)."""
    if not (out / "tls" / "router.crt").exists():
        certs = run_script(MAKE_CERTS, out, "1")
        assert certs.returncode == 0, certs.stderr
    return run_script(MAKE_CREDENTIALS, out, *args)


def read_credentials(path: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in path.read_text().splitlines())


@needs_bash
def test_the_shipped_router_secure_is_what_the_script_generates(tmp_path):
    assert make_credentials(tmp_path, "3").returncode == 0
    assert (tmp_path / "router-secure.json5").read_text() == ROUTER_SECURE.read_text()


@needs_bash
def test_generated_credentials_work_and_survive_adding_a_robot(tmp_path):
    dictionary, tls = str(tmp_path / "credentials.txt"), str(tmp_path / "tls")
    result = make_credentials(tmp_path, "-d", dictionary, "-m", tls, "2")
    assert result.returncode == 0, result.stderr
    first = read_credentials(tmp_path / "credentials.txt")
    assert set(first) == {"r1", "r2", *OTHER_USERS}
    assert len(set(first.values())) == len(first), "one random password each"
    assert all(len(pw) >= 24 for pw in first.values())
    assert os.stat(tmp_path / "credentials.txt").st_mode & 0o077 == 0
    assert set(json5.loads((tmp_path / "clients" / "r1.json5").read_text())) >= {"transport"}

    result = make_credentials(tmp_path, "-d", dictionary, "-m", tls, "r1", "r2", "x9")
    assert result.returncode == 0, result.stderr
    second = read_credentials(tmp_path / "credentials.txt")
    assert {user: second[user] for user in first} == first, "existing users keep passwords"
    assert "x9" in second

    # The generated router config, credentials and client config work together over TLS,
    # for x9 too.
    endpoint = loopback_endpoint().replace("tcp/", "tls/")
    config = zenoh.Config.from_file(str(tmp_path / "router-secure.json5"))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(config), ExitStack() as stack:

        def client(user: str) -> zenoh.Session:
            generated = zenoh.Config.from_file(str(tmp_path / "clients" / f"{user}.json5"))
            generated.insert_json5("connect/endpoints", json.dumps([endpoint]))
            return stack.enter_context(zenoh.open(generated))

        costmap = Inbox(client("costmap"), keys.robot_wildcard(Topic.SCAN))
        x9 = client("x9")
        assert put_until(x9, scan("x9"), costmap)  # control
        put_for(x9, scan("r1"))
        assert costmap.received() == {scan("x9")}


@needs_bash
@pytest.mark.parametrize(
    "ids", [["costmap"], ["r/1"], ["sim-7"], ["r1", "r1"], ["robots"], ["0"]], ids=str
)
def test_the_script_rejects_unusable_robot_ids(tmp_path, ids):
    result = make_credentials(tmp_path, *ids)
    assert result.returncode == 2
    assert "error" in result.stderr
    assert not (tmp_path / "credentials.txt").exists()


@needs_bash
def test_the_script_needs_the_router_certificate(tmp_path):
    result = run_script(MAKE_CREDENTIALS, tmp_path, "2")
    assert result.returncode == 2 and "run make-certs.sh first" in result.stderr
    assert not (tmp_path / "credentials.txt").exists()


# --- a mesh of two secure routers (the recipe of docs/deploy.md) -----------------------------

ROUTER_A_ID = "a1a1a1a1a1a1a1a1"  # the listening router's fixed Zenoh id


def mesh_router_b(endpoint: str, router_a: str, dictionary: Path, peer_subject: bool):
    """Router B dials router A as user `router`; A's link carries no username on B's side
    (user/password authenticates the dialling side only), so B knows A by its zid."""
    config = router_config(ROUTER_SECURE, endpoint, dictionary)
    config.insert_json5("connect/endpoints", json.dumps([router_a]))
    config.insert_json5("transport/auth/usrpwd/user", '"router"')
    config.insert_json5("transport/auth/usrpwd/password", json.dumps(PASSWORDS["router"]))
    if peer_subject:
        acl = json.loads(config.get_json("access_control"))
        acl["subjects"].append({"id": "mesh-peers", "zids": [ROUTER_A_ID]})
        (policy,) = [p for p in acl["policies"] if p["id"] == "router"]
        policy["subjects"].append("mesh-peers")
        config.insert_json5("access_control", json.dumps(acl))
    return config


@pytest.mark.parametrize("peer_subject", [True, False], ids=["with-zid-subject", "without"])
def test_two_secure_routers_relay_only_with_the_zid_subject(tmp_path, peer_subject):
    dictionary = tmp_path / "credentials.txt"
    dictionary.write_text("".join(f"{user}:{pw}\n" for user, pw in PASSWORDS.items()))
    a_endpoint, b_endpoint = loopback_endpoint(), loopback_endpoint()
    a_config = router_config(ROUTER_SECURE, a_endpoint, dictionary)
    a_config.insert_json5("id", json.dumps(ROUTER_A_ID))
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(a_config))
        b = stack.enter_context(
            zenoh.open(mesh_router_b(b_endpoint, a_endpoint, dictionary, peer_subject))
        )
        assert wait_until(lambda: bool(b.info.routers_zid()), time.monotonic() + WAIT_S)

        def on(endpoint: str, user: str) -> zenoh.Session:
            config = client_config(endpoint, user, PASSWORDS[user])
            return stack.enter_context(zenoh.open(config))

        r1_on_a = on(a_endpoint, "r1")
        robot = Inbox(r1_on_a, cmd_vel("r1"))
        costmap = Inbox(on(b_endpoint, "costmap"), keys.robot_wildcard(Topic.SCAN))
        inference = on(b_endpoint, "inference")
        if peer_subject:
            assert put_until(r1_on_a, scan("r1"), costmap), "r1 on A -> costmap on B"
            assert put_until(inference, cmd_vel("r1"), robot), "inference on B -> r1 on A"
        else:  # B denies everything on its link to A: the mesh carries nothing
            put_for(r1_on_a, scan("r1"))
            put_for(inference, cmd_vel("r1"))
            assert costmap.received() == set()
            assert robot.received() == set()
