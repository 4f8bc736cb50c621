"""deploy/docker-compose.yml brought up without Docker: every service of the compose file as a
local process, with the compose file's own command and environment, and two simulated robots
that must reach their goals.

What is translated, and nothing else: endpoints naming a compose service (tcp/router:7447,
tls/router:7447) or the container itself (127.0.0.1:7447, localhost:7447) point at
127.0.0.1 on a free port, with their protocol kept; container paths of the Zenoh configs
and the policy map to the files that the compose mounts or the Dockerfile copies, inside
the Zenoh configs too (certificates, credentials: a copy of the config is written); the
router listens on the free port; a metrics endpoint (one port per container, each in its
own network namespace) gets a free port on 127.0.0.1 of its own; each sim-robot replica
gets its own HOSTNAME, as Docker gives each container. Services are stopped with the
compose stop signals (SIGTERM; SIGINT for the robots).

The secure variants add docker-compose.mtls.yml (mutual TLS) or docker-compose.secure.yml
(user/password over TLS), after running make-certs.sh (and make-credentials.sh) the way
docs/deploy.md says (into a copy of deploy/zenoh, so no secret lands in the tree).
The inference service runs the compose default planner (sac, the shipped policy) when the
policy file is there, else SACP_PLANNER=sp; either way it also loads dwa and sp, and the
robots drive with sp, which they choose at run time (SACP_PLANNER of the agent, added to
their environment): what is under test is the deployment, not the policy's driving, which
the evaluation in models/ reports.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh
from netutil import free_tcp_port
from test_deploy_compose import (
    COMPOSE,
    DEPLOY,
    EDGE_SERVICES,
    MTLS,
    ROUTER,
    SECURE,
    SIM,
    WORKERS,
    bind_mounts,
    host_path,
    image_env,
    load_compose,
    service_argv,
)
from waiting import wait_for

from common import keys
from common.codec import MessageError, decode
from common.keys import Topic
from common.messages import Status

pytestmark = pytest.mark.timeout(120)

SACPLANNER = Path(sys.executable).with_name("sacplanner")
ROBOT_HOSTS = ("smoke1", "smoke2")  # two replicas of the scalable sim-robot service
ROBOT_PLANNER = {"SACP_PLANNER": "sp"}  # the robots' run-time choice (see the docstring)
HEALTHY_WITHIN_S = 45.0
GOAL_WITHIN_S = 60.0  # c1 takes about 20 s of driving with sp
STOP_WITHIN_S = 10.0


@dataclass
class Process:
    name: str
    popen: subprocess.Popen[str]
    log: Path
    stop_signal: int = signal.SIGTERM

    def tail(self, lines: int = 25) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return f"--- {self.name} (rc {self.popen.poll()}) ---\n" + "\n".join(
            text.splitlines()[-lines:]
        )


@dataclass
class LocalStack:
    """The compose model's services as processes on this machine."""

    model: dict[str, Any]
    workdir: Path
    zenoh_dir: Path = DEPLOY / "zenoh"  # what ./zenoh bind mounts come from
    port: int = field(default_factory=free_tcp_port)
    processes: list[Process] = field(default_factory=list)

    @property
    def protocol(self) -> str:
        """tcp, or tls where the router's config listens on tls/."""
        router = self.model["services"][ROUTER]
        config = host_path(router["environment"]["SACP_ZENOH__CONFIG_FILE"], self.mounts(router))
        (listen,) = json.loads(zenoh.Config.from_file(str(config)).get_json("listen/endpoints"))
        return listen.split("/")[0]

    @property
    def endpoint(self) -> str:
        return f"{self.protocol}/127.0.0.1:{self.port}"

    # --- translation ----------------------------------------------------------------------

    def rewrite_endpoints(self, text: str, endpoint: str | None = None) -> str:
        names = "|".join(map(re.escape, [*self.model["services"], "localhost", "127.0.0.1"]))
        address = (endpoint or self.endpoint).split("/", 1)[1]
        return re.sub(rf"\b(tcp|tls|quic)/(?:{names}):\d+", rf"\1/{address}", text)

    def localized(self, path: Path, mounts: list[tuple[Path, Any]]) -> Path:
        """`path`, or a copy in the workdir where the config names mounted container paths
        (certificates, credentials), with the host paths instead."""
        text = original = path.read_text()
        for host, target in mounts:
            text = text.replace(f'"{target}"', f'"{host}"').replace(f'"{target}/', f'"{host}/')
        if text == original:
            return path
        copy = self.workdir / f"{len(list(self.workdir.glob('*.json5')))}-{path.name}"
        copy.write_text(text)
        return copy

    def container_path(self, value: str, service: dict[str, Any]) -> str:
        """The host file of a container path of the service (a config file localized)."""
        mounts = self.mounts(service)
        path = host_path(value, mounts)
        return str(self.localized(path, mounts) if path.suffix == ".json5" else path)

    def mounts(self, service: dict[str, Any]) -> list[tuple[Path, Any]]:
        zenoh_dir = (DEPLOY / "zenoh").resolve()
        mounts = []
        for host, target in bind_mounts(service):
            if host.is_relative_to(zenoh_dir):
                host = self.zenoh_dir / host.relative_to(zenoh_dir)
            mounts.append((host, target))
        return mounts

    def environment(self, name: str, hostname: str, endpoint: str | None = None) -> dict[str, str]:
        service = self.model["services"][name]
        env = {k: v for k, v in os.environ.items() if not k.startswith("SACP_")}
        env["PATH"] = f"{SACPLANNER.parent}{os.pathsep}{env.get('PATH', '')}"
        env["HOSTNAME"] = hostname
        for key, value in {**image_env(), **service.get("environment", {})}.items():
            if key == "PATH":
                continue
            if key.endswith(("CONFIG_FILE", "_PATH")) and value.startswith("/"):
                value = self.container_path(value, service)
            elif key == "SACP_METRICS__PORT":
                value = str(free_tcp_port())
            elif key == "SACP_METRICS__ADDR":
                value = "127.0.0.1"
            env[key] = self.rewrite_endpoints(str(value), endpoint)
        return env

    # --- processes ------------------------------------------------------------------------

    def spawn(self, name: str, argv: list[str], env: dict[str, str], stop_signal: int) -> Process:
        log = self.workdir / f"{name}.log"
        robot = name.startswith(SIM)  # its JSON summary comes on stdout, its log on stderr
        with log.open("w") as log_file:
            popen = subprocess.Popen(
                argv,
                env=env,
                cwd=self.workdir,
                stdout=subprocess.PIPE if robot else log_file,
                stderr=log_file if robot else subprocess.STDOUT,
                text=True,
                start_new_session=True,
            )
        process = Process(name, popen, log, stop_signal)
        self.processes.append(process)
        return process

    def start_router(self, listen: str | None = None, connect: str | None = None) -> Process:
        """The router service; `listen`/`connect` make a second router of a mesh."""
        router = self.model["services"][ROUTER]
        argv = [str(SACPLANNER), *service_argv(router), "--listen", listen or self.endpoint]
        env = self.environment(ROUTER, "smoke-router")
        if connect is not None:
            env["SACP_ZENOH__CONNECT"] = connect
        return self.spawn(f"{ROUTER}-{'b' if listen else 'a'}", argv, env, signal.SIGTERM)

    def start_service(self, name: str, endpoint: str | None = None, replica: int = 1) -> Process:
        service = self.model["services"][name]
        argv = [str(SACPLANNER), *service_argv(service)]
        env = self.environment(name, f"smoke-{name}-{replica}", endpoint)
        return self.spawn(f"{name}-{replica}", argv, env, signal.SIGTERM)

    def start_robot(self, hostname: str, endpoint: str | None = None) -> Process:
        service = self.model["services"][SIM]
        assert service["entrypoint"] == ["/bin/sh", "-c"]
        argv = ["/bin/sh", "-c", self.rewrite_endpoints(service["command"][0], endpoint)]
        stop = getattr(signal, service["stop_signal"])
        env = {**self.environment(SIM, hostname, endpoint), **ROBOT_PLANNER}
        return self.spawn(f"{SIM}-{hostname}", argv, env, stop)

    def healthcheck(self, name: str, endpoint: str | None = None) -> int:
        """Run the service's compose healthcheck in its environment; the exit code."""
        service = self.model["services"][name]
        test = service["healthcheck"]["test"]
        assert test[0] == "CMD"
        argv = [
            self.container_path(word, service)
            if word.startswith("/")
            else self.rewrite_endpoints(word, endpoint)
            for word in test[2:]
        ]
        result = subprocess.run(
            [str(SACPLANNER), *argv],
            env=self.environment(name, f"smoke-{name}-health", endpoint),
            cwd=self.workdir,
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        return result.returncode

    def wait_healthy(
        self, names: tuple[str, ...], within_s: float, endpoint: str | None = None
    ) -> None:
        deadline = time.monotonic() + within_s
        pending = list(names)
        while pending:
            assert time.monotonic() < deadline, f"not healthy in {within_s} s: {pending}"
            self.assert_running()
            pending = [name for name in pending if self.healthcheck(name, endpoint) != 0]

    def assert_running(self) -> None:
        dead = [p for p in self.processes if p.popen.poll() is not None]
        assert not dead, "\n".join(p.tail() for p in dead)

    def stop(self, process: Process) -> tuple[int, str]:
        """Send the compose stop signal; (exit code, stdout) once it exited."""
        if process.popen.poll() is None:
            os.killpg(process.popen.pid, process.stop_signal)
        try:
            out, _ = process.popen.communicate(timeout=STOP_WITHIN_S)
        except subprocess.TimeoutExpired:
            os.killpg(process.popen.pid, signal.SIGKILL)
            out, _ = process.popen.communicate()
            pytest.fail(f"{process.name} did not stop within {STOP_WITHIN_S} s\n{process.tail()}")
        return process.popen.returncode, out or ""

    def kill_all(self) -> None:
        for process in self.processes:
            if process.popen.poll() is None:
                os.killpg(process.popen.pid, signal.SIGKILL)
                process.popen.communicate()


class StatusWatch:
    """Latest Status state of each robot, as published on {prefix}/robot/*/status."""

    def __init__(self, session: zenoh.Session, prefix: str = keys.DEFAULT_PREFIX):
        self.states: dict[str, str] = {}
        self._changed = threading.Condition()
        self.subscriber = session.declare_subscriber(
            keys.robot_wildcard(Topic.STATUS, prefix=prefix), self._on_status
        )

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = decode(sample.payload, Status)
        except MessageError:
            return
        with self._changed:
            self.states[status.robot_id] = status.state
            self._changed.notify_all()

    def wait_all(self, robots: set[str], state: str, within_s: float) -> bool:
        with self._changed:
            return self._changed.wait_for(
                lambda: all(self.states.get(r) == state for r in robots), within_s
            )


def planner_env() -> dict[str, str]:
    """Compose variables: the default planner unless the shipped policy is missing."""
    policy = host_path(image_env()["SACP_POLICY_PATH"], [])
    return {} if policy.is_file() else {"SACP_PLANNER": "sp"}


def run_script(zenoh_dir: Path, script: str, *args: str) -> None:
    result = subprocess.run(
        ["bash", str(zenoh_dir / script), *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr


@pytest.fixture
def mtls_zenoh_dir(tmp_path) -> Path:
    """A copy of deploy/zenoh after `make-certs.sh 3`, as an operator would run it."""
    zenoh_dir = tmp_path / "zenoh"
    shutil.copytree(DEPLOY / "zenoh", zenoh_dir, ignore=shutil.ignore_patterns("clients", "tls"))
    run_script(zenoh_dir, "make-certs.sh", "3")
    assert (zenoh_dir / "router-mtls.json5").read_text() == (
        DEPLOY / "zenoh" / "router-mtls.json5"
    ).read_text()
    return zenoh_dir


@pytest.fixture
def secure_zenoh_dir(mtls_zenoh_dir) -> Path:
    """The same after `make-credentials.sh 3` as well (the router's certificate is needed)."""
    (mtls_zenoh_dir / "credentials.txt").unlink(missing_ok=True)
    run_script(mtls_zenoh_dir, "make-credentials.sh", "3")
    assert (mtls_zenoh_dir / "router-secure.json5").read_text() == (
        DEPLOY / "zenoh" / "router-secure.json5"
    ).read_text()
    return mtls_zenoh_dir


def observer_config(stack: LocalStack, mode: str = "insecure") -> zenoh.Config:
    """An operator's read-only tools: user (or certificate) ops in the secure modes."""
    zenoh_dir = stack.zenoh_dir
    tls = [
        (zenoh_dir / "tls" / "ca.crt", "/etc/sacplanner/tls/ca.crt"),
        (zenoh_dir / "tls" / "ops.crt", "/etc/sacplanner/tls/client.crt"),
        (zenoh_dir / "tls" / "ops.key", "/etc/sacplanner/tls/client.key"),
    ]
    path = {
        "insecure": zenoh_dir / "client.json5",
        "secure": zenoh_dir / "clients" / "ops.json5",
        "mtls": zenoh_dir / "client-mtls.json5",
    }[mode]
    config = zenoh.Config.from_file(str(stack.localized(path, tls)))
    config.insert_json5("connect/endpoints", json.dumps([stack.endpoint]))
    return config


def run_stack(model: dict[str, Any], workdir: Path, zenoh_dir: Path, mode: str) -> None:
    stack = LocalStack(model, workdir, zenoh_dir)
    try:
        stack.start_router()
        stack.wait_healthy((ROUTER,), HEALTHY_WITHIN_S)
        assert stack.healthcheck("costmap") == 1, "no service serves yet"
        services = {name: stack.start_service(name) for name in EDGE_SERVICES}
        stack.wait_healthy(EDGE_SERVICES, HEALTHY_WITHIN_S)

        with zenoh.open(observer_config(stack, mode)) as observer:
            watch = StatusWatch(observer)
            robots = {host: stack.start_robot(host) for host in ROBOT_HOSTS}
            robot_ids = {f"sim-{host}" for host in ROBOT_HOSTS}
            reached = watch.wait_all(robot_ids, "goal_reached", GOAL_WITHIN_S)
            stack.assert_running()
            assert reached, f"robots' last states: {watch.states}\n" + "\n".join(
                p.tail() for p in stack.processes
            )

        for host, process in robots.items():
            code, out = stack.stop(process)
            assert code == 0, process.tail()
            summary = json.loads(out.strip().splitlines()[-1])
            assert summary["robot_id"] == f"sim-{host}"
            assert summary["final_state"] == "goal_reached", summary
            assert summary["collision"] is None, summary
            assert summary["accepted"] > 20, summary
        for name in EDGE_SERVICES:
            assert stack.healthcheck(name) == 0, name
        for name, process in services.items():
            code, _ = stack.stop(process)
            assert code == 0, f"{name} did not shut down cleanly\n{process.tail()}"
    finally:
        stack.kill_all()


def test_the_compose_stack_drives_two_sim_robots_to_their_goals(tmp_path):
    model = load_compose(COMPOSE, env=planner_env())
    run_stack(model, tmp_path, DEPLOY / "zenoh", "insecure")


def test_the_mtls_compose_stack_drives_two_sim_robots_to_their_goals(tmp_path, mtls_zenoh_dir):
    model = load_compose(COMPOSE, MTLS, env=planner_env())
    run_stack(model, tmp_path, mtls_zenoh_dir, "mtls")


def test_the_secure_compose_stack_drives_two_sim_robots_to_their_goals(tmp_path, secure_zenoh_dir):
    model = load_compose(COMPOSE, SECURE, env=planner_env())
    run_stack(model, tmp_path, secure_zenoh_dir, "secure")


def test_two_inference_replicas_behind_a_second_router_of_a_mesh(tmp_path):
    """docs/deploy.md's scale-out: router B (the same router.json5) connects to router A;
    the robot and costmap/waypoint use A, two inference replicas use B. The robot reaches
    its goal, and both replicas answered it: each scan got two commands, the later one
    dropped by the agent as a duplicate."""
    model = load_compose(COMPOSE, env=planner_env())
    stack = LocalStack(model, tmp_path)
    router_b = f"tcp/127.0.0.1:{free_tcp_port()}"
    try:
        stack.start_router()
        stack.start_router(listen=router_b, connect=stack.endpoint)
        replicas = [stack.start_service("inference", router_b, replica=i) for i in (1, 2)]
        for name in ("costmap", "waypoint"):
            stack.start_service(name)
        stack.wait_healthy(EDGE_SERVICES, HEALTHY_WITHIN_S)
        with zenoh.open(observer_config(stack)) as observer:
            # The healthcheck passes on the first replica up; the second may still be loading.
            instances: set[str] = set()

            def both_replicas_answer() -> bool:
                replies = observer.get(keys.service_health_wildcard("inference"), timeout=2.0)
                instances.update(str(r.ok.key_expr) for r in replies if r.ok is not None)
                return len(instances) == 2

            assert wait_for(both_replicas_answer, HEALTHY_WITHIN_S, period=0.5), instances
            watch = StatusWatch(observer)
            robot = stack.start_robot(ROBOT_HOSTS[0])
            reached = watch.wait_all({f"sim-{ROBOT_HOSTS[0]}"}, "goal_reached", GOAL_WITHIN_S)
            stack.assert_running()
            assert reached, f"last state: {watch.states}\n{robot.tail()}"
        code, out = stack.stop(robot)
        assert code == 0, robot.tail()
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["final_state"] == "goal_reached", summary
        assert summary["dropped"].get("duplicate", 0) > summary["accepted"] / 4, summary
        for replica in replicas:
            assert stack.stop(replica)[0] == 0, replica.tail()
    finally:
        stack.kill_all()


def run_workers(model: dict[str, Any], workdir: Path, zenoh_dir: Path, mode: str) -> None:
    """`--profile workers up -d router edge --scale edge=2`: two pipeline workers, each robot
    served by exactly one of them, both robots at their goals."""
    stack = LocalStack(model, workdir, zenoh_dir)
    try:
        stack.start_router()
        stack.wait_healthy((ROUTER,), HEALTHY_WITHIN_S)
        assert stack.healthcheck(WORKERS) == 1, "no worker serves yet"
        workers = [stack.start_service(WORKERS, replica=i) for i in (1, 2)]
        stack.wait_healthy((WORKERS,), HEALTHY_WITHIN_S)
        robot_ids = {f"sim-{host}" for host in ROBOT_HOSTS}
        with zenoh.open(observer_config(stack, mode)) as observer:
            watch = StatusWatch(observer)
            robots = [stack.start_robot(host) for host in ROBOT_HOSTS]
            reached = watch.wait_all(robot_ids, "goal_reached", GOAL_WITHIN_S)
            stack.assert_running()
            assert reached, f"last states: {watch.states}\n" + "\n".join(
                p.tail() for p in stack.processes
            )
            replies = observer.get(keys.service_health_wildcard("worker"), timeout=5.0)
            health = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        assert len(health) == 2, health
        owned = [set(h["owned"]) for h in health]
        assert owned[0] | owned[1] == robot_ids and not owned[0] & owned[1], owned
        for process in [*robots, *workers]:
            assert stack.stop(process)[0] == 0, process.tail()
    finally:
        stack.kill_all()


def test_two_replicas_of_the_workers_service_share_two_sim_robots(tmp_path):
    run_workers(load_compose(COMPOSE, env=planner_env()), tmp_path, DEPLOY / "zenoh", "insecure")


def test_the_secure_workers_share_two_sim_robots(tmp_path, secure_zenoh_dir):
    model = load_compose(COMPOSE, SECURE, env=planner_env())
    run_workers(model, tmp_path, secure_zenoh_dir, "secure")
