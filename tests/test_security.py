"""The secure profile: mutual TLS and the router's access-control policy, over real Zenoh sessions.

A Zenoh router is opened in the test process with the shipped deploy/zenoh/router-secure.json5 (only its listen
port and its certificate paths changed), certificates come from deploy/make-certs.sh run into the test's tmp dir,
and every other session is a client built from the shipped deploy/zenoh/secure/client.json5 and the [zenoh] table
of configs/compose-secure.toml, its /certs paths pointed at one identity directory (what the container's bind
mount does). The real twin and executor serve over such sessions; callers hold the control certificate, a
certificate of the CA whose common name the policy does not know, a certificate of another CA, or none.
"""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys
import time
import tomllib
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh

from services.executor.service import ExecutorService
from services.twin.service import TwinService
from shared import keys
from shared.bus import Bus, zenoh_config
from shared.config import ZenohSettings
from shared.errors import ConfigError, NoResponder, RemoteError
from shared.messages import (
    AbortRequest,
    BeginRequest,
    ExecuteRequest,
    FilterRequest,
    HealthRequest,
    Proposal,
    ResetRequest,
    SceneRequest,
    TwinState,
    ValidateRequest,
)
from shared.service import Service
from shared.settings.project import ProjectConfig, load_project_config

from . import test_compose as compose_run
from .conftest import answered, eventually, free_port, health, service_ready

REPO = Path(__file__).resolve().parents[1]
MAKE_CERTS = REPO / "deploy" / "make-certs.sh"
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router-secure.json5"
CLIENT_CONFIG = REPO / "deploy" / "zenoh" / "secure" / "client.json5"
SECURE_TOML = REPO / "configs" / "compose-secure.toml"
IDENTITIES = ("zenoh-router", "twin", "render", "evaluator", "fusion", "executor", "control", "perception")
SERVICES = IDENTITIES[1:]
TIMEOUT = 20.0
# A denied query is not an error to its sender: it gets no reply (measured: the get ends at once, with none).
DENIED_TIMEOUT = 2.0
_CERT_PATH = re.compile(r'"(/certs/[^"]*)"')


# ----------------------------------------------------------------------------------------------- helpers
def make_certs(directory: Path, *args: str, **env: str) -> str:
    result = subprocess.run(
        [str(MAKE_CERTS), str(directory), *args],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def openssl(*args: str) -> str:
    result = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    return result.stdout


def sign_identity(certs: Path, name: str) -> Path:
    """An identity the policy does not know: a certificate of the deployment's own CA with common name ``name``."""
    out = certs / name
    out.mkdir()
    openssl(
        "genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(out / "service.key")
    )
    openssl("req", "-new", "-key", str(out / "service.key"), "-subj", f"/CN={name}", "-out", str(out / "csr"))
    (out / "ext").write_text("extendedKeyUsage=clientAuth\nsubjectAltName=DNS:" + name + "\n")
    openssl(
        "x509", "-req", "-in", str(out / "csr"), "-CA", str(certs / "ca" / "ca.crt"),
        "-CAkey", str(certs / "ca" / "ca.key"), "-CAserial", str(certs / "ca" / "ca.srl"),
        "-days", "2", "-extfile", str(out / "ext"), "-out", str(out / "service.crt"),
    )  # fmt: skip
    (out / "ca.crt").write_bytes((certs / "ca" / "ca.crt").read_bytes())
    return out


def mapped_config(source: Path, to_local: Callable[[str], str], target: Path) -> Path:
    """A copy of a shipped Zenoh config whose /certs/... paths are mapped the way a bind mount on /certs maps them."""
    text = source.read_text(encoding="utf-8")
    mapped, count = _CERT_PATH.subn(lambda m: json.dumps(to_local(m.group(1))), text)
    assert count == 3, f"{source}: expected 3 certificate paths under /certs, found {count}"
    target.write_text(mapped, encoding="utf-8")
    return target


def identity_mount(identity: Path) -> Callable[[str], str]:
    return lambda path: str(identity / path.removeprefix("/certs/"))


def router_session(certs: Path, port: int, workdir: Path) -> zenoh.Session:
    config_file = mapped_config(
        ROUTER_CONFIG, identity_mount(certs / "zenoh-router"), workdir / "router.json5"
    )
    config = zenoh.Config.from_file(str(config_file))
    config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    return zenoh.open(config)


def raw_client_config(
    identity: Path | None, port: int, workdir: Path, trust: Path, scheme: str = "tls"
) -> zenoh.Config:
    """A bare zenoh client config from the shipped file that gives up after 1 s (the shipped one retries forever).

    It trusts ``trust`` (the deployment's CA certificate), so a refused link is the router refusing the client,
    never the client refusing the router. ``identity`` None: TLS without a client certificate."""
    if identity is None:
        config = zenoh.Config.from_file(str(CLIENT_CONFIG))
        config.insert_json5("transport/link/tls/enable_mtls", "false")
        config.insert_json5("transport/link/tls/connect_certificate", "null")
        config.insert_json5("transport/link/tls/connect_private_key", "null")
    else:
        name = f"client-{identity.parent.name}-{identity.name}.json5"
        config = zenoh.Config.from_file(
            str(mapped_config(CLIENT_CONFIG, identity_mount(identity), workdir / name))
        )
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(trust)))
    if scheme != "tls":
        config.insert_json5("transport/link/protocols", json.dumps([scheme]))
    config.insert_json5("connect/endpoints", json.dumps([f"{scheme}/localhost:{port}"]))
    config.insert_json5("connect/timeout_ms", "1000")
    config.insert_json5("connect/exit_on_failure", "true")
    return config


def secure_settings(identity: Path, port: int, workdir: Path) -> ZenohSettings:
    """What a service of the secure profile runs with: compose-secure.toml's [zenoh] over client.json5."""
    base = mapped_config(CLIENT_CONFIG, identity_mount(identity), workdir / f"client-{identity.name}.json5")
    config, _ = load_project_config(
        SECURE_TOML, [f'zenoh.connect=["tls/localhost:{port}"]', f"zenoh.config_file={json.dumps(str(base))}"]
    )
    return config.zenoh


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs")
    make_certs(directory)
    sign_identity(directory, "intruder")
    return directory


@pytest.fixture(scope="module")
def rogue(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another CA's certificates, with the same common names (a forged `control` among them)."""
    directory = tmp_path_factory.mktemp("rogue")
    make_certs(directory)
    return directory


@pytest.fixture
def router(certs: Path, tmp_path: Path) -> Iterator[int]:
    port = free_port()
    session = router_session(certs, port, tmp_path)
    try:
        yield port
    finally:
        session.close()


@pytest.fixture
def secure_config(tmp_path: Path, secret: str) -> ProjectConfig:
    config, _ = load_project_config(SECURE_TOML, [f'control.store="{tmp_path}/episodes.sqlite"'])
    return config


@pytest.fixture
async def connect(
    router: int, certs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> AsyncIterator[Callable[[str], Any]]:
    """``await connect("control")``: a Bus over a client session holding that identity's certificate."""
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)  # the per-identity base file must be the one used
    buses: list[Bus] = []

    async def open_bus(name: str) -> Bus:
        bus = await Bus.connect(secure_settings(certs / name, router, tmp_path), "c0")
        buses.append(bus)
        return bus

    try:
        yield open_bus
    finally:
        for bus in reversed(buses):
            await bus.close()


@pytest.fixture
async def serve(
    connect: Callable[[str], Any], secure_config: ProjectConfig
) -> AsyncIterator[Callable[..., Any]]:
    """``await serve(TwinService, "twin")``: a real service on a client session with that identity."""
    started: list[Service] = []

    async def start(service_type: type[Service], identity: str) -> Any:
        bus = await connect(identity)
        service = service_type(bus, "main", secure_config)
        await service.launch()
        started.append(service)
        return service

    try:
        yield start
    finally:
        for service in reversed(started):
            await service.shutdown()


# ------------------------------------------------------------------------------------------ the files
def test_make_certs_issues_one_identity_per_service_and_is_idempotent(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    first = make_certs(out)
    assert "CA: made" in first and all(f"{name}: made" in first for name in IDENTITIES), first
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    assert stat.S_IMODE((out / "ca").stat().st_mode) == 0o700
    assert stat.S_IMODE((out / "ca" / "ca.key").stat().st_mode) == 0o600
    before = {}
    for name in IDENTITIES:
        identity = out / name
        assert sorted(p.name for p in identity.iterdir()) == ["ca.crt", "sans", "service.crt", "service.key"]
        assert not (identity / "ca.key").exists()
        subject = openssl(
            "x509", "-in", str(identity / "service.crt"), "-noout", "-subject", "-nameopt", "RFC2253"
        )
        assert subject.strip() == f"subject=CN={name},O=AntiGrounding", subject
        sans = openssl("x509", "-in", str(identity / "service.crt"), "-noout", "-ext", "subjectAltName")
        expected = "DNS:zenoh" if name == "zenoh-router" else f"DNS:{name}"
        assert f"{expected}," in sans and "DNS:localhost" in sans, sans
        openssl("verify", "-CAfile", str(out / "ca" / "ca.crt"), str(identity / "service.crt"))
        before[name] = (identity / "service.crt").read_bytes()

    again = make_certs(out)
    assert "CA: kept" in again and all(f"{name}: kept" in again for name in IDENTITIES), again
    assert all((out / name / "service.crt").read_bytes() == before[name] for name in IDENTITIES)

    # A router reached under another name on other hosts: only its identity is issued again.
    extra = make_certs(out, AG_ROUTER_SANS="DNS:router.lab.example,IP:10.0.0.5")
    assert "zenoh-router: made" in extra and "twin: kept" in extra, extra
    sans = openssl(
        "x509", "-in", str(out / "zenoh-router" / "service.crt"), "-noout", "-ext", "subjectAltName"
    )
    assert "DNS:router.lab.example" in sans and "IP Address:10.0.0.5" in sans, sans

    forced = make_certs(out, "--force")
    assert "CA: made" in forced
    assert (out / "twin" / "service.crt").read_bytes() != before["twin"]

    bad = subprocess.run([str(MAKE_CERTS), str(out), "--bogus"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "unknown option --bogus" in bad.stderr


def test_the_secure_configs_load_and_say_mtls_client_default_deny() -> None:
    router = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/[::]:7448"]
    assert json.loads(router.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(router.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {rule["permission"] for rule in acl["rules"]} == {"allow"}
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {name: [name] for name in SERVICES}

    def granted(subject: str, message: str, flow: str) -> set[str]:
        rules = {r["id"]: r for r in acl["rules"]}
        found: set[str] = set()
        for policy in acl["policies"]:
            if subject in policy["subjects"]:
                for rule in (rules[r] for r in policy["rules"]):
                    if message in rule["messages"] and flow in rule["flows"]:
                        found |= set(rule["key_exprs"])
        return found

    motion = {f"ag/*/executor/*/{verb}" for verb in ("begin", "execute", "abort")}
    guarded = motion | {"ag/*/twin/*/validate", "ag/*/twin/*/reset"}
    for subject in SERVICES:
        assert (granted(subject, "query", "ingress") >= guarded) == (subject == "control"), subject
        served = granted(subject, "declare_queryable", "ingress")
        assert (served >= motion) == (subject == "executor"), subject
        assert ("ag/*/twin/*/validate" in served) == (subject == "twin"), subject

    client = zenoh.Config.from_file(str(CLIENT_CONFIG))
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("listen/endpoints")) == []
    assert json.loads(client.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(client.get_json("transport/link/tls/verify_name_on_connect")) is True

    # compose-secure.toml is compose.toml with another [zenoh] table, which says what client.json5 says.
    plain = tomllib.loads((REPO / "configs" / "compose.toml").read_text())
    secure = tomllib.loads(SECURE_TOML.read_text())
    zenoh_table = secure.pop("zenoh")
    plain.pop("zenoh")
    assert secure == plain
    assert zenoh_table["mode"] == "client" and zenoh_table["listen"] == []
    assert zenoh_table["connect"] == json.loads(client.get_json("connect/endpoints"))
    load_project_config(SECURE_TOML)


def test_a_missing_certificate_is_a_config_error_naming_the_key(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"transport/link/tls/root_ca_certificate: /certs/ca.crt does not exist"
    ):
        zenoh_config(ZenohSettings(mode="client", config_file=str(CLIENT_CONFIG)))
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", transport: { link: { tls: { enable_mtls: "yes" } } } }')
    with pytest.raises(ConfigError, match=f"{bad}: not a valid Zenoh config"):
        zenoh_config(ZenohSettings(mode="client", config_file=str(bad)))
    env = {**os.environ, "ZENOH_CONFIG": str(CLIENT_CONFIG)}
    result = subprocess.run(
        [sys.executable, "-m", "services.executor", "--config", str(SECURE_TOML)],
        env=env, cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "root_ca_certificate: /certs/ca.crt does not exist" in result.stderr


def test_the_compose_secure_profile_mounts_each_service_its_own_identity_only() -> None:
    compose = compose_run.load_compose({"AG_TOKEN_SECRET": "s" * 32, "AG_API_TOKEN": "t" * 32})
    secure = compose_run.services_of(compose, "secure")
    default = compose_run.services_of(compose)
    assert {name.removesuffix("-secure") for name in secure} == {name for name in default}
    assert all("/certs" not in " ".join(s.get("volumes", [])) for s in default.values())

    router = secure["zenoh-secure"]
    assert router["image"] == default["zenoh"]["image"]
    assert router["command"] == ["-c", "/router-secure.json5", "--rest-http-port", "none"]
    assert "./deploy/zenoh/router-secure.json5:/router-secure.json5:ro" in router["volumes"]
    assert "./deploy/certs/zenoh-router:/certs:ro" in router["volumes"]
    assert router["networks"] == {"secure": {"aliases": ["zenoh"]}}

    identity_of = {"evaluator-oracle-secure": "evaluator", "perception-sim-secure": "perception"}
    for name, service in secure.items():
        if name == "zenoh-secure":
            continue
        identity = identity_of.get(name, name.removesuffix("-secure"))
        assert service["command"][2] == f"services.{identity}", name
        assert (
            service["command"][service["command"].index("--config") + 1] == "/app/configs/compose-secure.toml"
        )
        env = compose_run.environment_of(service)
        assert env["ZENOH_CONFIG"] == "/app/deploy/zenoh/secure/client.json5", name
        assert "AG_ZENOH_LISTEN" not in env and "AG_ZENOH_CONNECT" not in env, name
        assert ("AG_TOKEN_SECRET" in env) == (identity in compose_run.SECRET_HOLDERS), name
        mounts = [v for v in service["volumes"] if "/certs" in v]
        assert mounts == [f"./deploy/certs/{identity}:/certs:ro"], (name, mounts)
        assert service["networks"] == ["secure"], name
        assert "zenoh-secure" in service["depends_on"], name
        assert service["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile"}, name
    assert set(secure["control-secure"]["depends_on"]) == set(secure) - {"control-secure"}
    assert secure["control-secure"]["ports"] == ["8081:8080"]
    # The keys stay out of git and out of the image (deploy/Dockerfile copies deploy/).
    for ignore in (".gitignore", ".dockerignore"):
        assert "deploy/certs/" in (REPO / ignore).read_text().splitlines(), ignore


# ------------------------------------------------------------------------------------- the behaviour
def test_sessions_without_a_valid_certificate_cannot_open(
    router: int, certs: Path, rogue: Path, tmp_path: Path
):
    trust = certs / "ca" / "ca.crt"
    attempts = {
        "no client certificate": raw_client_config(None, router, tmp_path, trust),
        "a `control` certificate of another CA": raw_client_config(
            rogue / "control", router, tmp_path, trust
        ),
        "plain TCP": raw_client_config(None, router, tmp_path, trust, scheme="tcp"),
    }
    for label, config in attempts.items():
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(config).close()
            pytest.fail(f"{label}: the session opened")
    # The same router and client settings let the deployment's own control certificate in.
    zenoh.open(raw_client_config(certs / "control", router, tmp_path, trust)).close()


async def _reset(bus: Bus, episode: str = "sec1") -> Any:
    return await bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id=episode, task="sponge_stacking", seed=0),
        TIMEOUT,
    )


async def test_only_control_reaches_the_executor_and_the_twin_validation(
    serve: Callable[..., Any], connect: Callable[[str], Any]
) -> None:
    twin = await serve(TwinService, "twin")
    executor = await serve(ExecutorService, "executor")
    control = await connect("control")
    render = await connect("render")
    # A certificate of the deployment's CA, with a common name the policy does not know.
    intruder = await connect("intruder")
    # Ready: control reaches both services through the router (so a denied query below is denied, not unrouted).
    # Their health answers only: the policy lets control watch liveliness tokens, not query them.
    await service_ready(control, "twin", "main", token=False)
    await service_ready(control, "executor", "main", token=False)

    # What render and evaluators are allowed: the twin's state and scene.
    received: dict[str, list[int]] = {"render": [], "intruder": []}

    def collector(name: str) -> Callable[[str, TwinState], Any]:
        async def on_state(_key: str, state: TwinState) -> None:
            received[name].append(state.version)

        return on_state

    render.subscribe("ag/c0/twin/*/state", TwinState, collector("render"))
    intruder.subscribe("ag/c0/twin/*/state", TwinState, collector("intruder"))
    # The router has dealt with both subscriptions: it handles a client's messages in order and answers (or ends,
    # when denied) a later query only after them.
    await answered(render, keys.TWIN_SCENE.any_instance("c0"), keys.TWIN_SCENE, SceneRequest())
    await _through_the_router(intruder)

    reset = await _reset(control)
    begin = await control.request(
        keys.EXEC_BEGIN.key("c0", "main"),
        keys.EXEC_BEGIN,
        BeginRequest(grant=reset.grant, scene=reset.scene),
        TIMEOUT,
    )
    assert begin.backend == "sim"
    scene = await render.request(keys.TWIN_SCENE.any_instance("c0"), keys.TWIN_SCENE, SceneRequest(), TIMEOUT)
    assert scene.state is not None and scene.state.version == reset.state.version

    here = np.array(reset.state.tcp.position)
    filtered = await control.request(
        keys.TWIN_FILTER.key("c0", "main"),
        keys.TWIN_FILTER,
        FilterRequest(
            episode_id="sec1",
            version=reset.state.version,
            stage=0,
            proposals=[Proposal(id=1, target=tuple(here + np.array((0.05, 0.0, -0.05))))],
        ),
        TIMEOUT,
    )
    validate = ValidateRequest(
        episode_id="sec1", version=reset.state.version, segment=filtered.outcomes[0].segment
    )

    # Outside the policy: no reply, for every key that validates or moves, and no error that says why.
    for caller in (render, intruder):
        for key, endpoint, message in (
            (keys.TWIN_VALIDATE.key("c0", "main"), keys.TWIN_VALIDATE, validate),
            (keys.TWIN_RESET.key("c0", "main"), keys.TWIN_RESET, ResetRequest(episode_id="x", task="sponge_stacking", seed=1)),
            (keys.EXEC_BEGIN.key("c0", "main"), keys.EXEC_BEGIN, BeginRequest(grant=reset.grant, scene=reset.scene)),
            (keys.EXEC_ABORT.key("c0", "main"), keys.EXEC_ABORT, AbortRequest(episode_id="sec1", reason="intrusion")),
            (keys.health("executor").key("c0", "main"), keys.health("executor"), HealthRequest()),
        ):  # fmt: skip
            # NoResponder, not RequestTimeout: the router ends the denied query with no reply at all.
            with pytest.raises(NoResponder):
                await caller.request(key, endpoint, message, DENIED_TIMEOUT)
    # The intruder cannot stand in for the executor either: its queryable and token never reach control.
    intruder.serve(keys.EXEC_EXECUTE.key("c0", "impostor"), keys.EXEC_EXECUTE, _refuse)
    intruder.declare_alive("executor", "impostor")
    render.serve(keys.TWIN_VALIDATE.key("c0", "impostor"), keys.TWIN_VALIDATE, _refuse)
    # The router has dealt with those declarations (refused them): render's next answer, the intruder's next end.
    await render.request(keys.TWIN_SCENE.any_instance("c0"), keys.TWIN_SCENE, SceneRequest(), TIMEOUT)
    await _through_the_router(intruder)
    executors: set[str] = set()
    control.watch_alive("executor", lambda _s, instance, alive: alive and executors.add(instance))
    await eventually(lambda: executors, "control sees the executor's token")
    await health(control, "executor")  # the router sent control every token it holds before this answer
    assert executors == {"main"}, executors

    validated = await control.request(
        keys.TWIN_VALIDATE.key("c0", "main"), keys.TWIN_VALIDATE, validate, TIMEOUT
    )
    assert validated.ok
    execute = ExecuteRequest(validated=validated.validated, predicted=validated.state)
    for caller in (render, intruder):
        with pytest.raises(NoResponder):
            await caller.request(
                keys.EXEC_EXECUTE.key("c0", "main"), keys.EXEC_EXECUTE, execute, DENIED_TIMEOUT
            )
    with pytest.raises(NoResponder):
        await control.request(
            keys.EXEC_EXECUTE.key("c0", "impostor"), keys.EXEC_EXECUTE, execute, DENIED_TIMEOUT
        )
    with pytest.raises(NoResponder):
        await control.request(
            keys.TWIN_VALIDATE.key("c0", "impostor"), keys.TWIN_VALIDATE, validate, DENIED_TIMEOUT
        )
    assert executor.executed == 0, "a denied query moved the robot"

    # The control certificate reaches the real executor through the router, and the segment runs once.
    executed = await control.request(keys.EXEC_EXECUTE.key("c0", "main"), keys.EXEC_EXECUTE, execute, TIMEOUT)
    assert executed.ok and executed.divergence.tcp_m < 0.01
    assert executor.executed == 1
    with pytest.raises(RemoteError) as caught:  # a replay is answered, with the executor's own refusal
        await control.request(keys.EXEC_EXECUTE.key("c0", "main"), keys.EXEC_EXECUTE, execute, TIMEOUT)
    assert caught.value.code == "bad_token"

    # A forged state from the intruder reaches nobody; the twin's states reach render, never the intruder.
    intruder.publish(
        keys.TWIN_STATE.key("c0", "main"), keys.TWIN_STATE, reset.state.model_copy(update={"version": 999})
    )
    # The router has dealt with the publication (dropped it, or sent it on), and what it sent render before
    # render's next answer has reached render.
    await _through_the_router(intruder)
    await render.request(keys.TWIN_SCENE.any_instance("c0"), keys.TWIN_SCENE, SceneRequest(), TIMEOUT)
    await eventually(
        lambda: set(received["render"]) >= {reset.state.version, validated.state.version}, "the twin's states"
    )
    await eventually(lambda: received["intruder"], "the intruder's own publication")
    assert received["render"] and 999 not in received["render"], received
    assert set(received["render"]) >= {reset.state.version, validated.state.version}
    # Its own publication, delivered inside its own session only.
    assert received["intruder"] == [999], received
    assert twin.state.value == "running"


async def _refuse(_request: Any) -> Any:
    raise AssertionError("an impostor queryable was reached")


async def _through_the_router(client: Bus) -> None:
    """A round trip through the router for a client that may ask nothing: its denied query ends (NoResponder) only
    once the router has handled everything the client sent before, and after all the router sent the client before.
    (A client sends every query to its router; measured: with the router stopped, such a query times out.)"""
    with pytest.raises(NoResponder):
        await client.request(
            keys.TWIN_SCENE.any_instance("c0"), keys.TWIN_SCENE, SceneRequest(), DENIED_TIMEOUT
        )


# ---------------------------------------------------------------------------------- the whole profile
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_secure_profile_runs_an_episode(certs: Path, tmp_path: Path) -> None:
    """The secure services of docker-compose.yml as local processes (tests/test_compose.py does the same for the
    default ones), each with its own certificate, through a router opened here with the profile's config.

    Slow: a TLS router and every secure service as its own process, each with its own certificate, and an episode
    through them."""
    secret = "secure-test-" + os.urandom(12).hex()
    token = "secure-api-" + os.urandom(12).hex()
    compose = compose_run.load_compose(
        {**os.environ, "AG_TOKEN_SECRET": secret, "AG_API_TOKEN": token, "AG_CERTS_DIR": str(certs)}
    )
    router_service = compose_run.services_of(compose, "secure")["zenoh-secure"]
    assert "7448:7448" in router_service["ports"]
    port = free_port()
    control_port = free_port()

    def prepare_env(name: str, service: dict[str, Any], env: dict[str, str]) -> dict[str, str]:
        # The container's bind mount on /certs, done on the file that names the paths.
        to_local = compose_run.path_mapper(service)
        env["ZENOH_CONFIG"] = str(
            mapped_config(Path(env["ZENOH_CONFIG"]), to_local, tmp_path / f"{name}.json5")
        )
        return env

    runs = compose_run.plan(
        compose,
        f"tls/localhost:{port}",
        control_port,
        tmp_path / "episodes.sqlite",
        tmp_path,
        profile="secure",
        extra_env={},
        prepare_env=prepare_env,
    )
    assert {r["name"] for r in runs if "AG_TOKEN_SECRET" in r["env"]} == {"twin-secure", "executor-secure"}

    procs: list[compose_run.Proc] = []
    router: zenoh.Session | None = None
    try:
        for run in runs:
            procs.append(compose_run.Proc(run["name"], run["args"], run["env"], run["log"]))
        time.sleep(compose_run.ROUTER_DELAY_S)  # clients wait for a router that comes up late
        to_local = compose_run.path_mapper(router_service)
        config_file = Path(to_local(router_service["command"][1]))
        config = zenoh.Config.from_file(str(mapped_config(config_file, to_local, tmp_path / "router.json5")))
        config.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
        router = zenoh.open(config)
        with httpx.Client(base_url=f"http://127.0.0.1:{control_port}", timeout=30.0) as client:
            health = compose_run.wait_ready(client, procs, compose_run.expected_instances(runs))
            renders = sorted(i["instance"] for i in health["instances"] if i["service"] == "render")
            assert renders == ["render-0", "render-1"], renders
            record = compose_run.run_episode(client, procs, token)
            twin = next(i for i in client.get("/health").json()["instances"] if i["service"] == "twin")
        assert record["status"] == "succeeded", (
            f"{record['status']}: {record.get('reason')}\n{compose_run.logs(procs)}"
        )
        # Re-registration's capture queries and the perception source's answers pass the policy both ways.
        assert twin["detail"]["captured"] >= 1, twin
        codes = compose_run.stop_all(procs)
        assert all(code == 0 for code in codes.values()), f"{codes}\n{compose_run.logs(procs)}"
    finally:
        compose_run.kill_all(procs)
        if router is not None:
            router.close()
