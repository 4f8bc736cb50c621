"""Mutual TLS at a real Zenoh router on loopback: deploy/zenoh/make-certs.sh's certificates
and router-mtls.json5, and the mTLS deployment run as local processes under another key
prefix.

Every certificate is made here by the script, into temporary folders: the fleet's, another
fleet's (another CA), and an expired one of the fleet's CA. A refused client fails in
zenoh.open (the router ends the TLS handshake); a denied message of an accepted client is
dropped at the router, asserted as in test_deploy_security.py: not received, next to an
allowed control that is.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh
from netutil import loopback_endpoint
from test_deploy_compose import COMPOSE, MTLS, WORKERS, load_compose
from test_deploy_security import Inbox, put_for, put_until
from test_deploy_smoke import (
    GOAL_WITHIN_S,
    HEALTHY_WITHIN_S,
    ROBOT_PLANNER,
    ROUTER,
    SACPLANNER,
    SIM,
    LocalStack,
    StatusWatch,
    planner_env,
    run_script,
)

from common import keys
from common.keys import Topic
from common.transport import is_connected

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
CLIENT_MTLS = ZENOH_DIR / "client-mtls.json5"
ROBOTS = ("r1", "r2")
PREFIX = "fleet7"

pytestmark = pytest.mark.timeout(120)


def make_certs(out: Path, *args: str) -> Path:
    """make-certs.sh into `out`, the router config reading the files where they are."""
    out.mkdir(parents=True, exist_ok=True)
    for script in ("make-certs.sh", "acl.sh"):
        shutil.copy(ZENOH_DIR / script, out / script)
    run_script(out, "make-certs.sh", "-m", str(out / "tls"), *args)
    return out


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    return make_certs(tmp_path_factory.mktemp("fleet"), *ROBOTS)


@pytest.fixture(scope="module")
def router(fleet) -> Iterator[str]:
    """Endpoint of a router running the generated router-mtls.json5."""
    config = zenoh.Config.from_file(str(fleet / "router-mtls.json5"))
    endpoint = loopback_endpoint().replace("tcp/", "tls/")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    session = zenoh.open(config)
    try:
        yield endpoint
    finally:
        session.close()


def client_config(endpoint: str, ca: Path, cert: Path | None, key: Path | None) -> zenoh.Config:
    """client-mtls.json5 with these files; no certificate at all when `cert` is None."""
    config = zenoh.Config.from_file(str(CLIENT_MTLS))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/timeout_ms", "3000")
    tls = {"root_ca_certificate": str(ca)}
    if cert is None:
        tls |= {"enable_mtls": False, "connect_certificate": None, "connect_private_key": None}
    else:
        tls |= {"connect_certificate": str(cert), "connect_private_key": str(key)}
    for field, value in tls.items():
        config.insert_json5(f"transport/link/tls/{field}", json.dumps(value))
    return config


def identity(fleet: Path, name: str) -> tuple[Path, Path, Path]:
    tls = fleet / "tls"
    return tls / "ca.crt", tls / f"{name}.crt", tls / f"{name}.key"


@pytest.fixture
def login(router, fleet) -> Iterator:
    """`login(name)`: a client session with the fleet's certificate `name`, closed after."""
    with ExitStack() as stack:

        def open_as(name: str) -> zenoh.Session:
            config = client_config(router, *identity(fleet, name))
            return stack.enter_context(zenoh.open(config))

        yield open_as


# --- who may connect ------------------------------------------------------------------------


def test_a_robot_with_its_own_certificate_links_to_the_router(router, fleet):
    with zenoh.open(client_config(router, *identity(fleet, "r1"))) as session:
        assert is_connected(session)


def test_a_client_without_a_certificate_is_refused(router, fleet):
    ca, _, _ = identity(fleet, "r1")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, ca, None, None))


def test_a_certificate_of_another_ca_is_refused(router, fleet, tmp_path):
    other = make_certs(tmp_path / "other", *ROBOTS)
    ca, _, _ = identity(fleet, "r1")
    _, cert, key = identity(other, "r1")  # same name, another fleet's CA
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, ca, cert, key))
    # and a client that trusts only the other CA does not accept this router
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, *identity(other, "r1")))


def test_an_expired_certificate_is_refused_and_rotation_issues_a_good_one(router, fleet, tmp_path):
    copy = tmp_path / "rotated"
    shutil.copytree(fleet, copy)
    run_script(copy, "make-certs.sh", "-m", str(copy / "tls"), "-v", "-1", "-r", "r1", *ROBOTS)
    expired = identity(copy, "r1")
    assert expired[1].read_bytes() != identity(fleet, "r1")[1].read_bytes()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(router, *expired))
    # Running the script again issues what is due (the expired one) and keeps the rest.
    r2_before = (copy / "tls" / "r2.crt").read_bytes()
    run_script(copy, "make-certs.sh", "-m", str(copy / "tls"), *ROBOTS)
    assert (copy / "tls" / "r2.crt").read_bytes() == r2_before
    with zenoh.open(client_config(router, *identity(copy, "r1"))) as session:
        assert is_connected(session)


# --- what an accepted certificate may do ------------------------------------------------------


def scan(robot: str) -> str:
    return keys.robot_key(robot, Topic.SCAN, prefix=PREFIX)


def cmd_vel(robot: str) -> str:
    return keys.robot_key(robot, Topic.CMD_VEL, prefix=PREFIX)


@pytest.fixture(scope="module")
def fleet7(tmp_path_factory) -> Path:
    return make_certs(tmp_path_factory.mktemp("fleet7"), "-p", PREFIX, *ROBOTS)


@pytest.fixture
def login7(fleet7) -> Iterator:
    """Clients of a router whose ACL is for key prefix fleet7."""
    config = zenoh.Config.from_file(str(fleet7 / "router-mtls.json5"))
    endpoint = loopback_endpoint().replace("tcp/", "tls/")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(config), ExitStack() as stack:

        def open_as(name: str) -> zenoh.Session:
            return stack.enter_context(zenoh.open(client_config(endpoint, *identity(fleet7, name))))

        yield open_as


def test_a_robot_certificate_cannot_publish_another_robots_keys(login7):
    worker = Inbox(login7("worker"), keys.robot_wildcard(Topic.SCAN, prefix=PREFIX))
    r2 = login7("r2")
    assert put_until(r2, scan("r2"), worker)  # control: its own scan arrives
    put_for(r2, scan("r1"))
    assert worker.received() == {scan("r2")}


def test_a_robot_certificate_cannot_subscribe_to_another_robots_commands(login7):
    r1, r2 = login7("r1"), login7("r2")
    own = Inbox(r1, cmd_vel("r1"))
    spy = Inbox(r2, cmd_vel("r1"))
    worker = login7("worker")
    assert put_until(worker, cmd_vel("r1"), own)  # control: r1 gets its command
    put_for(worker, cmd_vel("r1"))
    assert spy.received() == set()


def test_two_mtls_routers_relay_with_their_certificates_alone(fleet):
    """A mesh of two routers of router-mtls.json5: B dials A with the router's certificate,
    and each knows the other by its common name (router), so the mesh needs no more."""

    def router_on(endpoint: str, connect: str | None = None) -> zenoh.Config:
        config = zenoh.Config.from_file(str(fleet / "router-mtls.json5"))
        config.insert_json5("listen/endpoints", json.dumps([endpoint]))
        if connect is not None:
            config.insert_json5("connect/endpoints", json.dumps([connect]))
        return config

    a, b = (loopback_endpoint().replace("tcp/", "tls/") for _ in range(2))
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_on(a)))
        stack.enter_context(zenoh.open(router_on(b, connect=a)))

        def on(endpoint: str, name: str) -> zenoh.Session:
            return stack.enter_context(zenoh.open(client_config(endpoint, *identity(fleet, name))))

        r1 = on(a, "r1")
        robot = Inbox(r1, keys.robot_key("r1", Topic.CMD_VEL))
        costmap = Inbox(on(b, "costmap"), keys.robot_wildcard(Topic.SCAN))
        assert put_until(r1, keys.robot_key("r1", Topic.SCAN), costmap), "r1 on A -> B"
        assert put_until(on(b, "inference"), keys.robot_key("r1", Topic.CMD_VEL), robot)
        put_for(on(b, "r2"), keys.robot_key("r1", Topic.SCAN))  # across the mesh: still denied
        assert costmap.received() == {keys.robot_key("r1", Topic.SCAN)}


# --- the whole mTLS deployment under prefix fleet7, as local processes ------------------------


def client_file(stack: LocalStack, name: str) -> Path:
    """client-mtls.json5 with the fleet's certificate `name` where it reads its own."""
    tls = stack.zenoh_dir / "tls"
    mounts = [
        (tls / "ca.crt", "/etc/sacplanner/tls/ca.crt"),
        (tls / f"{name}.crt", "/etc/sacplanner/tls/client.crt"),
        (tls / f"{name}.key", "/etc/sacplanner/tls/client.key"),
    ]
    return stack.localized(stack.zenoh_dir / "client-mtls.json5", mounts)


def as_client(stack: LocalStack, name: str, env: dict[str, str]) -> dict[str, str]:
    """A process environment logged in with certificate `name`."""
    config = str(client_file(stack, name))
    return {**env, "SACP_ZENOH__CONFIG_FILE": config, "SACP_ZENOH__CONNECT": stack.endpoint}


def health(stack: LocalStack, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(SACPLANNER), "health", "--timeout", "5"],
        env=env,
        cwd=stack.workdir,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def test_the_mtls_deployment_under_prefix_fleet7_drives_robot_r1_to_its_goal(tmp_path):
    zenoh_dir = tmp_path / "zenoh"
    shutil.copytree(ZENOH_DIR, zenoh_dir, ignore=shutil.ignore_patterns("clients", "tls"))
    run_script(zenoh_dir, "make-certs.sh", "-p", PREFIX, *ROBOTS)
    model = load_compose(COMPOSE, MTLS, env={**planner_env(), "SACP_KEY_PREFIX": PREFIX})
    assert model["services"][WORKERS]["environment"]["SACP_KEY_PREFIX"] == PREFIX
    stack = LocalStack(model, tmp_path, zenoh_dir)
    try:
        stack.start_router()
        stack.wait_healthy((ROUTER,), HEALTHY_WITHIN_S)
        stack.start_service(WORKERS)
        stack.wait_healthy((WORKERS,), HEALTHY_WITHIN_S)
        # r1 with its own certificate (not the sim fleet's), as a real robot's agent would.
        robot_env = as_client(stack, "r1", stack.environment(SIM, "smoke-r1"))
        argv = [str(SACPLANNER), "agent", "--driver", "sim", "--robot-id", "r1", "--scenario", "c1"]
        observer = zenoh.Config.from_file(str(client_file(stack, "ops")))
        observer.insert_json5("connect/endpoints", json.dumps([stack.endpoint]))
        with zenoh.open(observer) as session:
            watch = StatusWatch(session, prefix=PREFIX)
            robot = stack.spawn(f"{SIM}-r1", argv, {**robot_env, **ROBOT_PLANNER}, signal.SIGINT)
            reached = watch.wait_all({"r1"}, "goal_reached", GOAL_WITHIN_S)
            stack.assert_running()
            assert reached, f"last state: {watch.states}\n" + "\n".join(
                p.tail() for p in stack.processes
            )
        ops_env = as_client(stack, "ops", stack.environment(SIM, "smoke-ops"))
        checked = health(stack, ops_env)
        assert checked.returncode == 0, checked.stderr
        assert json.loads(checked.stdout.splitlines()[0])["service"] == "worker"
        # control: the same check on the default prefix finds no edge
        default = {k: v for k, v in ops_env.items() if k != "SACP_KEY_PREFIX"}
        assert health(stack, default).returncode == 1
        code, out = stack.stop(robot)
        assert code == 0, robot.tail()
        assert json.loads(out.strip().splitlines()[-1])["final_state"] == "goal_reached"
    finally:
        stack.kill_all()


# --- the links the latency benchmark compares -------------------------------------------------


def test_the_benchmark_links_carry_samples_over_mutual_tls_and_quic():
    from common.config import ZenohSettings
    from common.transport import open_session, open_session_retrying
    from sacplanner.benchmarks.links import links

    with links(["tcp", "tls", "quic"]) as by_protocol:
        assert by_protocol["tcp"].listen_config is None
        for protocol in ("tls", "quic"):
            link = by_protocol[protocol]
            endpoint = link.endpoint()
            assert endpoint.startswith(f"{protocol}/127.0.0.1:")
            listening = ZenohSettings(listen=[endpoint], config_file=link.listen_config)
            dialling = ZenohSettings(listen=[], connect=[endpoint], config_file=link.connect_config)
            with open_session(listening) as server, open_session_retrying(dialling, 10) as client:
                inbox = Inbox(server, "bench/link")
                assert put_until(client, "bench/link", inbox), protocol
            # control: the same endpoint without the client's certificate links to nothing
            endpoint = link.endpoint()  # a fresh port: a closed QUIC socket lingers a while
            listening = ZenohSettings(listen=[endpoint], config_file=link.listen_config)
            plain = ZenohSettings(listen=[], connect=[endpoint])
            with (
                open_session(listening),
                pytest.raises(TimeoutError),
                open_session_retrying(plain, timeout_s=2),
            ):
                pass


@pytest.mark.parametrize("text", ["", "tcp,tcp", "udp", "tls,ws"])
def test_the_benchmark_refuses_unknown_or_repeated_transports(text):
    from sacplanner.benchmarks.links import parse_protocols

    with pytest.raises(ValueError, match="transports are some of tcp, tls, quic"):
        parse_protocols(text)
    assert parse_protocols("quic, tcp") == ["quic", "tcp"]
