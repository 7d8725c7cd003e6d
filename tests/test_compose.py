"""docker-compose.yml, run without Docker: its services started as local processes, one episode through the API.

There is no Docker engine here, so the compose file is read with PyYAML and each service (but the Zenoh router) is
started the way compose would start it: its ``command`` (``python`` being this interpreter), its ``environment``
(with compose's ``${VAR:-default}`` / ``${VAR:?error}`` interpolation), ``deploy.replicas`` copies, container paths
under /app mapped back to this checkout. A Zenoh peer opened by the test listens where the router would be. Only
what cannot work outside a container network is overridden: the Zenoh endpoints (``AG_ZENOH_CONNECT`` /
``AG_ZENOH_LISTEN``; ``tcp/zenoh:7447`` does not resolve here) and the control service's port, bind address and
store (``--set``).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
import zenoh

from shared.settings.project import load_project_config

REPO = Path(__file__).resolve().parents[1]
COMPOSE_FILE = REPO / "docker-compose.yml"
CONTAINER_ROOT = "/app"  # WORKDIR of deploy/Dockerfile, where the image holds a copy of this checkout
SECRET_ENV = "AG_TOKEN_SECRET"
API_TOKEN_ENV = "AG_API_TOKEN"
SECRET_HOLDERS = {"twin", "executor"}
# What a container gets from the host is only what the compose file gives it; a process here needs a few more.
HOST_ENV = ("PATH", "HOME", "TMPDIR", "LANG", "LC_ALL", "LC_CTYPE", "TZ")

READY_TIMEOUT_S = 90.0
EPISODE_TIMEOUT_S = 150.0
STOP_TIMEOUT_S = 15.0
ROUTER_DELAY_S = 3.0

_INTERPOLATION = re.compile(
    r"\$(?:(?P<escaped>\$)"
    r"|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>[^}]*))?\}"
    r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))"
)


class InterpolationError(ValueError):
    pass


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution over every string of the parsed file: $VAR, ${VAR}, ${VAR:-d}, ${VAR-d},
    ${VAR:?err}, ${VAR?err}, ${VAR:+alt}, ${VAR+alt} and $$ for a literal dollar."""
    if isinstance(value, dict):
        return {key: interpolate(item, env) for key, item in value.items()}
    if isinstance(value, list):
        return [interpolate(item, env) for item in value]
    if not isinstance(value, str):
        return value

    def substitute(match: re.Match[str]) -> str:
        if match["escaped"]:
            return "$"
        name = match["braced"] or match["bare"]
        op, arg = match["op"], match["arg"] or ""
        present = name in env
        nonempty = bool(env.get(name))
        if op in (":-", "-"):
            return env[name] if (nonempty if op == ":-" else present) else arg
        if op in (":?", "?"):
            if not (nonempty if op == ":?" else present):
                raise InterpolationError(f"required variable {name} is missing a value: {arg}")
            return env[name]
        if op in (":+", "+"):
            return arg if (nonempty if op == ":+" else present) else ""
        return env.get(name, "")

    return _INTERPOLATION.sub(substitute, value)


def load_compose(env: dict[str, str]) -> dict[str, Any]:
    with COMPOSE_FILE.open(encoding="utf-8") as handle:
        raw = yaml.safe_load(handle)  # resolves the x-service / x-env anchors and `<<` merge keys
    return interpolate(raw, env)


def environment_of(service: dict[str, Any]) -> dict[str, str]:
    """A service's ``environment``, in either of compose's forms (mapping, or a list of KEY=VALUE)."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        pairs = (item.partition("=") for item in env)
        return {key: value for key, sep, value in pairs if sep}
    return {str(key): "" if value is None else str(value) for key, value in env.items()}


def path_mapper(service: dict[str, Any]):
    """Container path -> path here: bind mounts of the service (./x:/app/x), then the image's copy of the repo."""
    mounts: list[tuple[str, Path]] = []
    for volume in service.get("volumes") or []:
        source, _, rest = str(volume).partition(":")
        target = rest.split(":")[0]
        if source.startswith((".", "/")):  # a bind mount, not a named volume
            mounts.append((target.rstrip("/"), (REPO / source).resolve()))
    mounts.append((CONTAINER_ROOT, REPO))
    mounts.sort(key=lambda item: len(item[0]), reverse=True)

    def to_local(value: str) -> str:
        for target, local in mounts:
            if value == target or value.startswith(target + "/"):
                return str(local / value[len(target) :].lstrip("/"))
        return value

    return to_local


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def open_hub(endpoint: str) -> zenoh.Session:
    """A Zenoh peer listening where the services dial: it stands in for the compose `zenoh` router."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/endpoints", json.dumps([]))
    config.insert_json5("scouting/multicast/enabled", json.dumps(False))
    return zenoh.open(config)


class Proc:
    def __init__(self, name: str, args: list[str], env: dict[str, str], log: Path) -> None:
        self.name = name
        self.args = args
        self.log = log
        self._handle = log.open("wb")
        self.popen = subprocess.Popen(args, cwd=REPO, env=env, stdout=self._handle, stderr=subprocess.STDOUT)

    def tail(self, lines: int = 25) -> str:
        self._handle.flush()
        text = self.log.read_text(encoding="utf-8", errors="replace").splitlines()
        return f"--- {self.name} (exit {self.popen.poll()}) {' '.join(self.args[1:])}\n" + "\n".join(
            text[-lines:]
        )

    def close(self) -> None:
        self._handle.close()


def logs(procs: list[Proc]) -> str:
    return "\n".join(proc.tail() for proc in procs)


def services_of(compose: dict[str, Any], profile: str | None = None) -> dict[str, dict[str, Any]]:
    """The services ``docker compose up`` runs: those without ``profiles``; with ``profile``, those of that profile."""
    chosen = {}
    for name, service in compose["services"].items():
        profiles = service.get("profiles") or []
        if (profile in profiles) if profile else not profiles:
            chosen[name] = service
    return chosen


def is_router(service: dict[str, Any]) -> bool:
    """The Zenoh router runs from the eclipse/zenoh image; every AntiGrounding service is built from deploy/."""
    return "build" not in service and str(service.get("image", "")).startswith("eclipse/zenoh")


def plan(
    compose: dict[str, Any],
    hub: str,
    control_port: int,
    store: Path,
    logdir: Path,
    profile: str | None = None,
    extra_env: dict[str, str] | None = None,
    prepare_env: Callable[[str, dict[str, Any], dict[str, str]], dict[str, str]] | None = None,
) -> list[dict]:
    """One entry per process compose would run: name, argv, env.

    ``extra_env`` replaces the default endpoint overrides (a listen endpoint per peer); ``prepare_env`` may rewrite
    a service's environment (the secure profile maps its certificate mount, tests/test_security.py)."""
    host_env = {key: os.environ[key] for key in HOST_ENV if key in os.environ}
    overrides = {"AG_ZENOH_LISTEN": "tcp/127.0.0.1:0"} if extra_env is None else extra_env
    runs = []
    for name, service in services_of(compose, profile).items():
        if is_router(service):
            continue
        command = list(service["command"])
        assert command[:2] == ["python", "-m"], f"{name}: command {command} is not `python -m ...`"
        to_local = path_mapper(service)
        args = [sys.executable, *(to_local(str(part)) for part in command[1:])]
        env = {key: to_local(value) for key, value in environment_of(service).items()}
        env = {**host_env, **env, "AG_ZENOH_CONNECT": hub, **overrides}
        if prepare_env is not None:
            env = prepare_env(name, service, env)
        if command[2] == "services.control":
            args += [
                "--set",
                f"control.port={control_port}",
                "--set",
                'control.host="127.0.0.1"',
                "--set",
                f"control.store={json.dumps(str(store))}",
            ]
        replicas = int((service.get("deploy") or {}).get("replicas", 1))
        for k in range(replicas):
            argv = list(args)
            label = name
            if command[2] == "services.render":
                argv += ["--instance", f"render-{k}"]
                label = f"{name}-{k}"
            elif replicas > 1:
                label = f"{name}-{k}"
            runs.append({"name": label, "args": argv, "env": env, "log": logdir / f"{label}.log"})
    return runs


def expected_instances(runs: list[dict]) -> set[tuple[str, str | None]]:
    """(service, instance) the control service should list; None where the default instance is used."""
    found = set()
    for run in runs:
        args = run["args"]
        service = args[args.index("-m") + 1].removeprefix("services.")
        instance = args[args.index("--instance") + 1] if "--instance" in args else None
        found.add((service, instance))
    return found


def wait_ready(client: httpx.Client, procs: list[Proc], expected: set[tuple[str, str | None]]) -> dict:
    deadline = time.monotonic() + READY_TIMEOUT_S
    last: Any = None
    while time.monotonic() < deadline:
        dead = [p for p in procs if p.popen.poll() is not None]
        assert not dead, f"exited while starting: {[p.name for p in dead]}\n{logs(procs)}"
        try:
            response = client.get("/health", timeout=5.0)
            last = response.text
            body = response.json()
        except (httpx.HTTPError, ValueError):
            time.sleep(0.5)
            continue
        seen = {(i["service"], i["instance"]) for i in body.get("instances", []) if i.get("healthy")}
        services = {s for s, _ in seen}
        complete = all((s, i) in seen if i is not None else s in services for s, i in expected)
        if body.get("ok") is True and complete:
            return body
        time.sleep(0.5)
    pytest.fail(f"not ready within {READY_TIMEOUT_S:.0f} s; last /health: {last}\n{logs(procs)}")


def run_episode(client: httpx.Client, procs: list[Proc], token: str | None = None) -> dict:
    headers = {"Authorization": f"Bearer {token}"} if token else None
    response = client.post("/episodes", json={"task": "sponge_stacking", "seed": 2}, headers=headers)
    assert response.status_code == 201, response.text
    created = response.json()
    assert {"id", "status"} <= created.keys(), created
    deadline = time.monotonic() + EPISODE_TIMEOUT_S
    while time.monotonic() < deadline:
        dead = [p for p in procs if p.popen.poll() is not None]
        assert not dead, f"exited during the episode: {[p.name for p in dead]}\n{logs(procs)}"
        record = client.get(f"/episodes/{created['id']}").json()
        if record["status"] not in ("pending", "running"):
            return record
        time.sleep(0.5)
    pytest.fail(f"episode {created['id']} still running after {EPISODE_TIMEOUT_S:.0f} s\n{logs(procs)}")


def stop_all(procs: list[Proc]) -> dict[str, int | None]:
    for proc in procs:
        if proc.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.popen.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    codes: dict[str, int | None] = {}
    for proc in procs:
        try:
            codes[proc.name] = proc.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            codes[proc.name] = None
    return codes


def kill_all(procs: list[Proc]) -> None:
    """Whatever is still running after a test (a failed one included) is killed and its log closed."""
    for proc in procs:
        if proc.popen.poll() is None:
            proc.popen.kill()
            proc.popen.wait(timeout=10)
        proc.close()


def test_compose_file_shape() -> None:
    """The file itself: the secret is required and reaches only the twin and the executor; configs that exist."""
    with pytest.raises(InterpolationError, match=SECRET_ENV):
        load_compose({})
    compose = load_compose({SECRET_ENV: "s" * 32, API_TOKEN_ENV: "t" * 32})
    services = services_of(compose)  # the default services; the secure profile: tests/test_security.py
    assert "zenoh" in services
    assert all(is_router(s) == (n == "zenoh") for n, s in services.items())
    for name, service in services.items():
        if name == "zenoh":
            continue
        if service.get("profiles"):  # opt-in extras (URSim): a pinned image, never started by default
            assert ":" in service["image"] and not service["image"].endswith(":latest"), name
            continue
        assert service["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile"}, name
        assert "./configs:/app/configs:ro" in service["volumes"], name
        assert service["depends_on"] == ["zenoh"], name
        module = service["command"][2].removeprefix("services.")
        has_secret = SECRET_ENV in environment_of(service)
        assert has_secret == (module in SECRET_HOLDERS), f"{name}: {SECRET_ENV} present: {has_secret}"
        to_local = path_mapper(service)
        config_path = Path(to_local(service["command"][service["command"].index("--config") + 1]))
        load_project_config(config_path)
        base = environment_of(service).get("ZENOH_CONFIG")
        if base:
            zenoh.Config.from_file(to_local(base))
    router = services["zenoh"]
    mount = next(v for v in router["volumes"] if v.split(":")[1] == "/router.json5")
    zenoh.Config.from_file(str(REPO / mount.split(":")[0]))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_compose_services_run_an_episode(tmp_path: Path) -> None:
    """docker-compose.yml's services, started as it defines them, run an episode (no Docker engine here).
    Slow: every service docker-compose.yml defines, as a process with its command and environment, and an
    episode through them."""
    secret = "compose-test-" + os.urandom(12).hex()
    token = "compose-api-" + os.urandom(12).hex()
    compose = load_compose({**os.environ, SECRET_ENV: secret, API_TOKEN_ENV: token})
    hub = f"tcp/127.0.0.1:{free_port()}"
    control_port = free_port()
    runs = plan(compose, hub, control_port, tmp_path / "episodes.sqlite", tmp_path)
    assert {r["name"] for r in runs if SECRET_ENV in r["env"]} == {"twin", "executor"}
    assert all(r["env"].get(SECRET_ENV, secret) == secret for r in runs)

    procs: list[Proc] = []
    session: zenoh.Session | None = None
    try:
        for run in runs:
            procs.append(Proc(run["name"], run["args"], run["env"], run["log"]))
        # The router comes up after the services, as it may in compose (depends_on waits for a container to
        # start, not for zenohd to listen): the services must keep dialing it (deploy/zenoh/peer.json5).
        time.sleep(ROUTER_DELAY_S)
        session = open_hub(hub)
        with httpx.Client(base_url=f"http://127.0.0.1:{control_port}", timeout=30.0) as client:
            health = wait_ready(client, procs, expected_instances(runs))
            # Every replica answers under its own instance (deploy.replicas copies of the render service).
            renders = sorted(i["instance"] for i in health["instances"] if i["service"] == "render")
            assert renders == sorted(i for s, i in expected_instances(runs) if s == "render"), renders
            record = run_episode(client, procs, token)
        assert record["status"] == "succeeded", f"{record['status']}: {record.get('reason')}\n{logs(procs)}"
        assert record["steps"] >= 1, record

        codes = stop_all(procs)
        bad = {name: code for name, code in codes.items() if code != 0}
        assert not bad, (
            f"not a clean exit on SIGTERM (None: still running after {STOP_TIMEOUT_S:.0f} s): {bad}\n{logs(procs)}"
        )
    finally:
        kill_all(procs)
        if session is not None:
            session.close()
