"""deploy/docker-compose.yml (+ docker-compose.mtls.yml or docker-compose.secure.yml) and
deploy/Dockerfile, checked without Docker: against the Compose Specification's JSON schema,
and against the project itself (sub-commands and flags, SACP_* settings fields, health
checks, Zenoh configs).

The schema is the one check-jsonschema vendors (check_jsonschema/builtin_schemas/vendor/
compose-spec.json, from the compose-spec project). The helpers at the top (interpolation,
override merging, path mapping into the image) are shared with test_deploy_smoke.py.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import re
import shlex
import tomllib
from contextlib import redirect_stderr
from importlib import resources
from io import StringIO
from pathlib import Path, PurePosixPath
from typing import Any

import json5
import jsonschema
import pytest
import yaml
import zenoh
from pydantic import BaseModel
from pydantic_settings import BaseSettings

from common.config import AgentZenohSettings, ZenohSettings
from robot_agent.agent import AgentSettings
from sacplanner.cli import build_parser
from services.edge import SERVICE_NAMES, EdgeSettings

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
SECURE = DEPLOY / "docker-compose.secure.yml"  # user/password over TLS
MTLS = DEPLOY / "docker-compose.mtls.yml"  # mutual TLS, the recommended mode
DOCKERFILE = DEPLOY / "Dockerfile"
ENV_EXAMPLE = DEPLOY / ".env.example"
ROUTER = "router"
SIM = "sim-robot"
EDGE_SERVICES = tuple(SERVICE_NAMES)  # costmap, waypoint, inference: compose services too
WORKERS = "edge"  # the pipeline workers' compose service (profile "workers")
MONITORING = ("prometheus", "grafana")  # official images (profile "monitoring")
IMAGE_ENTRYPOINT = ["sacplanner"]
SAMPLE_HOSTNAME = "3f2a9c1d7e4b"  # what Docker sets HOSTNAME to: the short container id

# --- helpers shared with test_deploy_smoke.py -----------------------------------------------

_VARIABLE = re.compile(r"\$(?:(\$)|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?-)([^}]*))?\}|([A-Za-z_]\w*))")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable interpolation: $$ -> $, ${VAR}, ${VAR:-default}, ${VAR-default}."""
    if isinstance(value, dict):
        return {key: interpolate(item, env) for key, item in value.items()}
    if isinstance(value, list):
        return [interpolate(item, env) for item in value]
    if not isinstance(value, str):
        return value

    def replace(match: re.Match[str]) -> str:
        escaped, name, op, default, bare = match.groups()
        if escaped:
            return "$"
        name = name or bare
        if name in env and not (op == ":-" and env[name] == ""):
            return env[name]
        return default if op else ""

    return _VARIABLE.sub(replace, value)


def merge_override(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Compose's merge of an override file: mappings merge, command/entrypoint are replaced,
    volumes merge by target, other sequences are replaced."""
    merged = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_override(merged[key], value)
        elif key == "volumes" and isinstance(merged.get(key), list):
            by_target = {volume_target(v): v for v in merged[key]}
            by_target.update({volume_target(v): copy.deepcopy(v) for v in value})
            merged[key] = list(by_target.values())
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def load_compose(*files: Path, env: dict[str, str] | None = None) -> dict[str, Any]:
    """The compose model of `files` (later ones override), interpolated with `env`."""
    model: dict[str, Any] = {}
    for path in files:
        model = merge_override(model, yaml.safe_load(path.read_text()))
    return interpolate(model, {} if env is None else env)


def volume_target(volume: str | dict[str, Any]) -> str:
    return volume["target"] if isinstance(volume, dict) else volume.split(":")[1]


def bind_mounts(service: dict[str, Any]) -> list[tuple[Path, PurePosixPath]]:
    """(host path, container path) of each bind mount; host paths relative to deploy/."""
    mounts = []
    for volume in service.get("volumes", []):
        if isinstance(volume, dict):
            assert volume["type"] == "bind", volume
            source, target = volume["source"], volume["target"]
        else:
            source, target = volume.split(":")[:2]
        assert source.startswith("./"), f"bind mounts are relative to deploy/: {volume}"
        mounts.append(((DEPLOY / source).resolve(), PurePosixPath(target)))
    return mounts


def dockerfile_instructions(path: Path = DOCKERFILE) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    logical, current = [], ""
    for line in path.read_text().splitlines():
        stripped = line.strip()
        if not current and (not stripped or stripped.startswith("#")):
            continue
        current += " " + stripped.removesuffix("\\").strip()
        if not stripped.endswith("\\"):
            logical.append(current.strip())
            current = ""
    return [(text.split(None, 1)[0].upper(), text.split(None, 1)[1]) for text in logical]


def image_files() -> list[tuple[PurePosixPath, Path]]:
    """(path in the image, path in the repo) of each COPY from the build context."""
    copies = []
    for instruction, args in dockerfile_instructions():
        if instruction == "COPY" and not args.startswith("--from"):
            source, target = args.split()
            copies.append((PurePosixPath(target), (ROOT / source).resolve()))
    return copies


def image_env() -> dict[str, str]:
    """The ENV of the final image stage (KEY=VALUE forms)."""
    instructions = dockerfile_instructions()
    last_from = max(i for i, (instruction, _) in enumerate(instructions) if instruction == "FROM")
    env: dict[str, str] = {}
    for instruction, args in instructions[last_from:]:
        if instruction == "ENV":
            for item in shlex.split(args):
                key, _, value = item.partition("=")
                env[key] = value
    return env


def host_path(
    container_path: str | PurePosixPath, mounts: list[tuple[Path, PurePosixPath]]
) -> Path:
    """Where a container path comes from: a bind mount of the service, else a COPY into the
    image. AssertionError if it comes from neither."""
    path = PurePosixPath(container_path)
    sources = [(target, host) for host, target in mounts]
    sources += image_files()
    for target, source in sources:
        if path == target:
            return source
        if path.is_relative_to(target) and target != PurePosixPath("/"):
            return source / path.relative_to(target)
    raise AssertionError(f"{container_path} is neither mounted nor copied into the image")


def service_argv(service: dict[str, Any], hostname: str = SAMPLE_HOSTNAME) -> list[str]:
    """The sacplanner argv a service runs (after the image's ENTRYPOINT sacplanner); a
    `/bin/sh -c` entrypoint is expanded the way the shell would, with HOSTNAME set."""
    entrypoint = service.get("entrypoint", IMAGE_ENTRYPOINT)
    command = service.get("command", [])
    if entrypoint == IMAGE_ENTRYPOINT:
        assert isinstance(command, list), "exec form, so no shell sits between Docker and PID 1"
        return list(command)
    assert entrypoint == ["/bin/sh", "-c"], entrypoint
    (script,) = command
    script = script.replace("${HOSTNAME}", hostname).replace("$HOSTNAME", hostname)
    words = shlex.split(script)
    assert words[:2] == ["exec", "sacplanner"], f"the shell must exec sacplanner: {script}"
    return words[2:]


def parse_cli(argv: list[str]) -> argparse.Namespace:
    """Parse with the real CLI; a usage error fails the test with argparse's message."""
    stderr = StringIO()
    try:
        with redirect_stderr(stderr):
            return build_parser().parse_args(argv)
    except SystemExit:
        pytest.fail(f"`sacplanner {shlex.join(argv)}` does not parse: {stderr.getvalue()}")


def settings_model(args: argparse.Namespace) -> type[BaseSettings]:
    """The settings model whose SACP_* variables the command reads."""
    return {"serve": EdgeSettings, "agent": AgentSettings, "router": ZenohSettings}[args.command]


def settings_field(model: type[BaseModel], variable: str) -> str:
    """The dotted field a SACP_* variable sets in `model` (nested with __); AssertionError
    when it names no field, which pydantic-settings would ignore without a word."""
    prefix = model.model_config.get("env_prefix", "")  # SACP_, or SACP_ZENOH__ for Zenoh's
    assert prefix.startswith("SACP_") and variable.startswith(prefix), (variable, prefix)
    parts = variable.removeprefix(prefix).lower().split("__")
    current: Any = model
    for depth, part in enumerate(parts):
        fields = current.model_fields
        assert part in fields, f"{variable}: {current.__name__} has no field {part!r}"
        annotation = fields[part].annotation
        if depth < len(parts) - 1:
            assert isinstance(annotation, type) and issubclass(annotation, BaseModel), (
                f"{variable}: {part!r} is not a nested settings model"
            )
            current = annotation
    return ".".join(parts)


def field_value(settings: BaseModel, dotted: str) -> Any:
    value: Any = settings
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def zenoh_config_of(path: Path) -> zenoh.Config:
    return zenoh.Config.from_file(str(path))


def config_json(config: zenoh.Config, key: str) -> Any:
    return json.loads(config.get_json(key))


# --- fixtures -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose(COMPOSE, env={})


@pytest.fixture(scope="module")
def secure() -> dict[str, Any]:
    return load_compose(COMPOSE, SECURE, env={})


@pytest.fixture(scope="module")
def mtls() -> dict[str, Any]:
    return load_compose(COMPOSE, MTLS, env={})


MODES = {"insecure": (COMPOSE,), "secure": (COMPOSE, SECURE), "mtls": (COMPOSE, MTLS)}


@pytest.fixture(scope="module", params=list(MODES))
def any_mode(request) -> tuple[str, dict[str, Any]]:
    """(mode, compose model) of each way to run the stack."""
    return request.param, load_compose(*MODES[request.param], env={})


@pytest.fixture(scope="module")
def compose_schema() -> dict[str, Any]:
    vendor = resources.files("check_jsonschema.builtin_schemas.vendor")
    return json.loads((vendor / "compose-spec.json").read_text())


def schema_errors(schema: dict[str, Any], document: Any) -> list[str]:
    validator_class = jsonschema.validators.validator_for(schema)
    validator_class.check_schema(schema)
    validator = validator_class(schema, format_checker=validator_class.FORMAT_CHECKER)
    return [
        f"{'/'.join(map(str, error.absolute_path))}: {error.message}"
        for error in validator.iter_errors(document)
    ]


# --- the Compose Specification --------------------------------------------------------------


@pytest.mark.parametrize("path", [COMPOSE, SECURE, MTLS], ids=lambda p: p.name)
def test_compose_file_is_valid_against_the_compose_specification(compose_schema, path):
    assert compose_schema["title"] == "Compose Specification"
    assert schema_errors(compose_schema, yaml.safe_load(path.read_text())) == []


def test_the_schema_check_catches_a_misspelt_key(compose_schema):
    document = yaml.safe_load(COMPOSE.read_text())
    document["services"]["costmap"]["restrat"] = "always"
    document["services"]["inference"]["healthcheck"]["interval"] = ["15s"]
    errors = schema_errors(compose_schema, document)
    assert any("restrat" in error for error in errors), errors
    assert any(error.startswith("services/inference/healthcheck/interval") for error in errors)


def test_interpolation_follows_compose():
    env = {"SET": "x", "EMPTY": ""}
    assert interpolate("${SET:-d} ${EMPTY:-d} ${EMPTY-d} ${UNSET-d} $$HOME $SET", env) == (
        "x d  d $HOME x"
    )


# --- services -------------------------------------------------------------------------------


def test_the_stack_is_a_router_the_three_services_and_the_sim_robots(compose):
    assert set(compose["services"]) == {ROUTER, *EDGE_SERVICES, SIM, WORKERS, *MONITORING}
    assert compose["services"][SIM]["profiles"] == ["sim"]
    for name in MONITORING:
        assert compose["services"][name]["profiles"] == ["monitoring"], name
    assert compose["services"][WORKERS]["profiles"] == ["workers"], "not beside the services"
    for name in (ROUTER, *EDGE_SERVICES):
        assert "profiles" not in compose["services"][name], f"{name} must start by default"


def test_every_service_is_built_from_the_one_dockerfile(compose):
    for name in (ROUTER, *EDGE_SERVICES, SIM, WORKERS):
        service = compose["services"][name]
        build = service["build"]
        assert (DEPLOY / build["context"]).resolve() == ROOT
        assert (ROOT / build["dockerfile"]).resolve() == DOCKERFILE
        assert service["image"] == compose["services"]["costmap"]["image"], "one image"


def test_the_router_is_the_project_router_and_its_health_check_dials_it(any_mode):
    mode, model = any_mode
    router = model["services"][ROUTER]
    args = parse_cli(service_argv(router))
    assert args.command == "router" and not args.listen, "listens where its config says"
    listen = config_json(zenoh_config_of(router_config_path(model)), "listen/endpoints")
    check = router["healthcheck"]["test"]
    assert check[:2] == ["CMD", "sacplanner"]
    health = parse_cli(check[2:])
    assert health.command == "health" and health.router and not health.service
    (endpoint,) = health.connect
    protocol, port = endpoint.split("/")[0], endpoint.rsplit(":", 1)[1]
    assert [f"{protocol}/0.0.0.0:{port}"] == listen, (mode, endpoint, listen)
    assert protocol == ("tcp" if mode == "insecure" else "tls")
    config_path = host_path(health.config, bind_mounts(router))
    if mode == "secure":  # written by make-credentials.sh (the smoke test runs that check)
        assert config_path == DEPLOY / "zenoh" / "clients" / "router.json5"
    else:
        assert config_json(zenoh_config_of(config_path), "mode") == "client"
    assert health.timeout < int(router["healthcheck"]["timeout"].removesuffix("s"))


def test_every_service_waits_for_a_healthy_router(any_mode):
    _, model = any_mode
    for name in (*EDGE_SERVICES, SIM, WORKERS):
        depends = model["services"][name]["depends_on"]
        assert depends[ROUTER]["condition"] == "service_healthy", name


def test_every_container_is_unprivileged_read_only_and_bounded(any_mode):
    _, model = any_mode
    for name, service in model["services"].items():
        assert service["user"].split(":")[0] not in ("0", "root"), name
        assert service["read_only"] is True, name
        assert any(t.split(":")[0] == "/tmp" for t in service["tmpfs"]), f"{name}: a /tmp"
        assert service["cap_drop"] == ["ALL"], name
        assert "no-new-privileges:true" in service["security_opt"], name
        assert service["pids_limit"] > 0, name
        limits = service["deploy"]["resources"]["limits"]
        assert float(limits["cpus"]) > 0 and re.fullmatch(r"\d+[mg]", limits["memory"]), name


def test_the_env_example_lists_exactly_the_variables_compose_reads():
    read = set()
    for path in (COMPOSE, SECURE, MTLS):
        read |= {m[1] for m in _VARIABLE.findall(path.read_text()) if m[1]}
    read.discard("HOSTNAME")  # the container's own, expanded by its shell
    lines = [line for line in ENV_EXAMPLE.read_text().splitlines() if "=" in line]
    example = dict(line.split("=", 1) for line in lines if not line.startswith("#"))
    assert set(example) == read
    defaults = load_compose(COMPOSE, env={})
    assert load_compose(COMPOSE, env=example) == defaults, "the example holds the defaults"


@pytest.mark.parametrize("name", EDGE_SERVICES)
def test_each_service_runs_serve_only_itself_in_client_mode(compose, name):
    args = parse_cli(service_argv(compose["services"][name]))
    assert args.command == "serve"
    assert args.only == [name]
    settings = edge_settings_from(compose["services"][name]["environment"], args)
    assert settings.zenoh.mode == "client"
    assert settings.zenoh.connect == [f"tcp/{ROUTER}:7447"]


def test_the_workers_scale_as_one_worker_per_replica_in_client_mode(compose):
    service = compose["services"][WORKERS]
    args = parse_cli(service_argv(service))
    assert args.command == "serve" and args.workers == 1 and not args.only
    settings = edge_settings_from(service["environment"], args)
    assert settings.zenoh.mode == "client"
    assert settings.zenoh.connect == [f"tcp/{ROUTER}:7447"]
    assert "SACP_INSTANCE" not in service["environment"], "each replica names itself"
    assert "container_name" not in service and "ports" not in service, "or it cannot scale"
    check = parse_cli(service["healthcheck"]["test"][2:])
    assert check.command == "health" and check.service == ["worker"]


def edge_settings_from(environment: dict[str, str], args: argparse.Namespace) -> EdgeSettings:
    from sacplanner.commands.serve import edge_settings

    with _environment(environment):
        return edge_settings(args)


class _environment:
    """Temporarily replace every SACP_* variable of os.environ with `values`."""

    def __init__(self, values: dict[str, str]):
        self.values = {key: str(value) for key, value in values.items()}

    def __enter__(self) -> None:
        self.saved = {k: v for k, v in os.environ.items() if k.startswith("SACP_")}
        for key in self.saved:
            del os.environ[key]
        os.environ.update(self.values)

    def __exit__(self, *_exc: object) -> None:
        for key in [k for k in os.environ if k.startswith("SACP_")]:
            del os.environ[key]
        os.environ.update(self.saved)


def test_the_sim_robots_scale_with_a_robot_id_per_replica(compose):
    service = compose["services"][SIM]
    ids = {parse_cli(service_argv(service, host)).robot_ids[0] for host in ("a1b2c3", "d4e5f6")}
    assert ids == {"sim-a1b2c3", "sim-d4e5f6"}
    args = parse_cli(service_argv(service))
    assert args.command == "agent"
    assert args.driver == "sim"
    assert args.duration is None, "a service runs until stopped"
    assert service["stop_signal"] == "SIGINT", "the agent stops its robot and reports on Ctrl-C"
    assert "container_name" not in service and "ports" not in service, "or it cannot scale"
    with _environment(service["environment"]):
        settings = AgentSettings()
    assert settings.zenoh.mode == "client"
    assert settings.zenoh.connect == [f"tcp/{ROUTER}:7447"]


def same_value(field: Any, text: str) -> bool:
    """Whether a settings field holds what the environment variable `text` says."""
    if isinstance(field, list):
        return field == [part.strip() for part in text.split(",")]
    if isinstance(field, bool):
        return field == (text.lower() in ("1", "true", "yes", "on"))
    if isinstance(field, int | float):
        return float(field) == float(text)
    return str(field) == text


def test_the_image_sacp_variables_set_real_serve_settings():
    image = {k: v for k, v in image_env().items() if k.startswith("SACP_")}
    assert set(image) == {"SACP_POLICY_PATH"}
    with _environment(image):
        settings = EdgeSettings()
    for variable, value in image.items():
        assert same_value(field_value(settings, settings_field(EdgeSettings, variable)), value)


def test_every_sacp_variable_sets_a_real_settings_field(compose, secure):
    checked = 0
    for model in (compose, secure):
        for name in (*EDGE_SERVICES, SIM, WORKERS):
            service = model["services"][name]
            args = parse_cli(service_argv(service))
            settings_class = settings_model(args)
            environment = service["environment"]
            assert all(key.startswith("SACP_") for key in environment), name
            with _environment(environment):
                settings = settings_class()
                health = AgentZenohSettings()  # what the healthcheck reads from the same env
            for variable, value in environment.items():
                dotted = settings_field(settings_class, variable)
                assert same_value(field_value(settings, dotted), value), (
                    f"{name}: {variable}={value!r} did not reach {dotted}"
                )
                if dotted.startswith("zenoh."):
                    health_field = settings_field(AgentZenohSettings, variable)
                    assert field_value(health, health_field) == field_value(settings, dotted)
                checked += 1
    assert checked >= 16


def test_a_misspelt_variable_is_caught():
    with pytest.raises(AssertionError, match="no field 'plannr'"):
        settings_field(EdgeSettings, "SACP_PLANNR")
    with pytest.raises(AssertionError, match="no field 'mod'"):
        settings_field(EdgeSettings, "SACP_ZENOH__MOD")
    assert settings_field(EdgeSettings, "SACP_COSTMAP__INFLATION_RADIUS") == (
        "costmap.inflation_radius"
    )


@pytest.mark.parametrize("name", EDGE_SERVICES)
def test_each_service_health_check_asks_for_that_service(compose, name):
    check = compose["services"][name]["healthcheck"]
    test = check["test"]
    assert test[0] == "CMD", "exec form: no shell in the image's health path"
    assert test[1] == "sacplanner"
    args = parse_cli(test[2:])
    assert args.command == "health"
    assert args.service == [name]
    timeout_s = int(check["timeout"].removesuffix("s"))
    assert args.timeout < timeout_s, "health must answer before Docker kills it"
    assert compose["services"][name]["restart"] == "unless-stopped"


def test_the_image_health_check_and_entrypoint_are_the_cli():
    instructions = dict(dockerfile_instructions())
    check = instructions["HEALTHCHECK"]
    options, _, command = check.partition("CMD ")
    assert "--interval=" in options and "--timeout=" in options
    argv = json.loads(command)
    assert argv[0] == "sacplanner"
    assert parse_cli(argv[1:]).command == "health"
    assert json.loads(instructions["ENTRYPOINT"]) == IMAGE_ENTRYPOINT
    assert parse_cli(json.loads(instructions["CMD"])).command == "serve"


def test_the_sim_robot_needs_no_health_check_but_a_healthy_inference(compose):
    service = compose["services"][SIM]
    assert service["healthcheck"] == {"disable": True}
    assert service["depends_on"]["inference"]["condition"] == "service_healthy"


def test_only_the_router_publishes_a_port_and_only_7447(compose):
    for name, service in compose["services"].items():
        if name == "grafana":  # the operators' page: on the edge box itself only
            assert all(port.startswith("127.0.0.1:") for port in service["ports"])
        elif name != ROUTER:
            assert "ports" not in service, f"{name} must not be reachable from outside"
    (port,) = compose["services"][ROUTER]["ports"]
    assert port.endswith(":7447/tcp")


def test_the_services_network_is_internal(compose):
    networks = compose["networks"]
    assert networks["edge"]["internal"] is True
    for name in (*EDGE_SERVICES, SIM, WORKERS):
        assert compose["services"][name]["networks"] == ["edge"], name
    assert set(compose["services"][ROUTER]["networks"]) == {"edge", "robots"}
    assert networks["robots"].get("internal") is not True, "published ports need egress"


def test_every_service_restarts(compose):
    for name, service in compose["services"].items():
        assert service["restart"] == "unless-stopped", name
        assert service["init"] is True, name


# --- Zenoh configs ------------------------------------------------------------------------------


def router_config_path(model: dict[str, Any]) -> Path:
    router = model["services"][ROUTER]
    return host_path(router["environment"]["SACP_ZENOH__CONFIG_FILE"], bind_mounts(router))


ROUTER_CONFIGS = {
    "insecure": "router.json5",
    "secure": "router-secure.json5",
    "mtls": "router-mtls.json5",
}
TLS_FILES = ("root_ca_certificate", "listen_certificate", "listen_private_key")


def test_the_router_config_is_mounted_and_parses(any_mode):
    mode, model = any_mode
    path = router_config_path(model)
    assert path == DEPLOY / "zenoh" / ROUTER_CONFIGS[mode]
    document = json5.loads(path.read_text())
    config = zenoh_config_of(path)
    assert config_json(config, "mode") == document["mode"] == "router"
    listen = config_json(config, "listen/endpoints")
    assert listen == [("tcp" if mode == "insecure" else "tls") + "/0.0.0.0:7447"], (
        "the port compose publishes; plain tcp only without security"
    )
    assert config_json(config, "scouting/multicast/enabled") is False
    assert config_json(config, "access_control/enabled") is (mode != "insecure")
    if mode == "insecure":
        return
    assert config_json(config, "access_control/default_permission") == "deny"
    mounts = bind_mounts(model["services"][ROUTER])
    tls = config_json(config, "transport/link/tls")
    for field in TLS_FILES:  # what make-certs.sh writes, mounted where the config reads it
        assert host_path(tls[field], mounts).parent == DEPLOY / "zenoh" / "tls", field
    if mode == "secure":
        dictionary = config_json(config, "transport/auth/usrpwd/dictionary_file")
        assert host_path(dictionary, mounts) == DEPLOY / "zenoh" / "credentials.txt"
        assert not tls["enable_mtls"]
    else:
        assert tls["enable_mtls"] is True and tls["close_link_on_expiration"] is True
        assert config_json(config, "transport/auth/usrpwd/dictionary_file") is None
        subjects = config_json(config, "access_control/subjects")
        identified = [{k for k, v in s.items() if v is not None} for s in subjects]
        assert all(keys == {"id", "cert_common_names"} for keys in identified), subjects


@pytest.mark.parametrize("name", [*EDGE_SERVICES, SIM, WORKERS])
def test_the_client_config_each_service_reads_is_in_the_image(compose, name):
    service = compose["services"][name]
    path = host_path(service["environment"]["SACP_ZENOH__CONFIG_FILE"], bind_mounts(service))
    assert path == DEPLOY / "zenoh" / "client.json5"
    config = zenoh_config_of(path)
    assert config_json(config, "mode") == "client"
    assert config_json(config, "connect/timeout_ms") > 0, "waits for the router a while"
    assert config_json(config, "transport/auth/usrpwd/user") is None


def assert_read_only_files(service: dict[str, Any]) -> None:
    for volume in service["volumes"]:
        assert volume["read_only"] is True
        assert volume["bind"]["create_host_path"] is False, "a missing file must fail, not mkdir"


def identity_of(name: str) -> str:
    """The user (secure) or certificate (mtls) a compose service uses."""
    return {SIM: "sim", WORKERS: "worker"}.get(name, name)


@pytest.mark.parametrize("name", [*EDGE_SERVICES, SIM, WORKERS])
def test_secure_mode_mounts_each_service_its_own_credentials_over_tls(secure, name):
    service = secure["services"][name]
    mounts = bind_mounts(service)
    path = host_path(service["environment"]["SACP_ZENOH__CONFIG_FILE"], mounts)
    user = identity_of(name)
    assert path == DEPLOY / "zenoh" / "clients" / f"{user}.json5"
    assert service["environment"]["SACP_ZENOH__CONNECT"] == f"tls/{ROUTER}:7447"
    assert_read_only_files(service)
    acl = json5.loads((DEPLOY / "zenoh" / "router-secure.json5").read_text())["access_control"]
    usernames = {u for subject in acl["subjects"] for u in subject.get("usernames", [])}
    assert user in usernames


@pytest.mark.parametrize("name", [*EDGE_SERVICES, SIM, WORKERS])
def test_mtls_mounts_each_service_its_own_certificate(mtls, name):
    service = mtls["services"][name]
    mounts = bind_mounts(service)
    config = zenoh_config_of(host_path(service["environment"]["SACP_ZENOH__CONFIG_FILE"], mounts))
    assert service["environment"]["SACP_ZENOH__CONNECT"] == f"tls/{ROUTER}:7447"
    tls = config_json(config, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    identity = identity_of(name)
    tls_dir = DEPLOY / "zenoh" / "tls"
    assert host_path(tls["root_ca_certificate"], mounts) == tls_dir / "ca.crt"
    assert host_path(tls["connect_certificate"], mounts) == tls_dir / f"{identity}.crt"
    assert host_path(tls["connect_private_key"], mounts) == tls_dir / f"{identity}.key"
    assert_read_only_files(service)
    acl = json5.loads((DEPLOY / "zenoh" / "router-mtls.json5").read_text())["access_control"]
    names = {n for subject in acl["subjects"] for n in subject.get("cert_common_names", [])}
    assert identity in names


def test_the_client_templates_parse_and_carry_credentials():
    for template, user in (("client-robot.json5", "r1"), ("client-service.json5", "inference")):
        config = zenoh_config_of(DEPLOY / "zenoh" / template)
        assert config_json(config, "mode") == "client"
        assert config_json(config, "transport/auth/usrpwd/user") == user
        assert "CHANGE-ME" in config_json(config, "transport/auth/usrpwd/password")
        assert all(e.startswith("tls/") for e in config_json(config, "connect/endpoints"))
        assert config_json(config, "transport/link/tls/root_ca_certificate")


def test_the_example_credentials_are_obviously_fake():
    lines = (DEPLOY / "zenoh" / "credentials.example.txt").read_text().splitlines()
    users = [line.split(":", 1)[0] for line in lines]
    assert {"r1", "costmap", "waypoint", "inference"} <= set(users)
    assert all(":EXAMPLE-not-a-secret-" in line for line in lines)
    ignored = (DEPLOY / "zenoh" / ".gitignore").read_text().split()
    assert {"credentials.txt", "clients/", "tls/"} <= set(ignored)


# --- the Dockerfile -------------------------------------------------------------------------


def test_the_image_is_python_311_slim_pinned_with_cpu_torch_at_the_project_pin():
    instructions = dockerfile_instructions()
    args = dict(a.split("=", 1) for i, a in instructions if i == "ARG" and "=" in a)
    froms = {interpolate(a.split()[0], args) for i, a in instructions if i == "FROM"}
    (base,) = froms
    assert re.fullmatch(r"python:3\.11\.\d+-slim-[a-z]+(@sha256:[0-9a-f]{64})?", base), (
        f"{base}: pinned to a release and a Debian, not floating"
    )
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    (torch_pin,) = [
        d for d in dependencies["optional-dependencies"]["edge"] if d.startswith("torch==")
    ]
    runs = [interpolate(a, args) for i, a in instructions if i == "RUN"]
    torch_install = [r for r in runs if "pip install" in r and "torch==" in r]
    assert torch_install, runs
    assert f'"{torch_pin}"' in torch_install[0] or torch_pin in torch_install[0].split()
    assert "--index-url https://download.pytorch.org/whl/cpu" in torch_install[0]
    assert any('pip install "/src[sim,edge,train]"' in r for r in runs), "the project, whole"


def test_the_image_ships_the_models_and_runs_as_a_non_root_user():
    copies = dict((str(target), source) for target, source in image_files())
    assert copies["/opt/sacplanner/models"] == ROOT / "models"
    policy = PurePosixPath(image_env()["SACP_POLICY_PATH"])
    assert policy.is_relative_to("/opt/sacplanner/models")
    users = [a for i, a in dockerfile_instructions() if i == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")


def test_the_build_context_leaves_the_venv_and_secrets_out():
    ignored = (DEPLOY / "Dockerfile.dockerignore").read_text().split()
    secrets = ("deploy/zenoh/credentials.txt", "deploy/zenoh/clients", "deploy/zenoh/tls")
    for path in (".venv", ".git", "runs", *secrets):
        assert path in ignored
    copied_sources = {source for _, source in image_files()}
    assert (DEPLOY / "zenoh" / "client.json5") in copied_sources
    assert (DEPLOY / "zenoh" / "client-mtls.json5") in copied_sources
