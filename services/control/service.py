"""Control as a service: the REST API in the same asyncio loop as the Zenoh bridge, episodes as asyncio tasks."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import time
import uuid
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import uvicorn
from fastapi import HTTPException

from services.control.api import EpisodeReads, create_app
from services.control.episode import EpisodeRunner
from services.control.events import EventHub
from services.control.metrics import Metrics
from services.control.overview import OverviewCache, running_fingerprint
from services.control.records import (
    EpisodeOverview,
    EpisodeRecord,
    EpisodeRequest,
    StepRecord,
    VerdictRequest,
)
from services.control.store import EpisodeStore
from shared import keys, tasks
from shared.bus import Bus
from shared.config import resolve_path
from shared.errors import AGError, ConfigError, TaskError
from shared.logging import register_secret
from shared.messages import ExecutorResetReply, ExecutorResetRequest, HealthRequest, policy_name
from shared.service import Service
from shared.settings.project import ProjectConfig

if TYPE_CHECKING:
    from services.control.recording import EpisodeRecording

log = logging.getLogger("ag.control")


class _EmbeddedServer(uvicorn.Server):
    """uvicorn inside our loop: the service owns SIGINT/SIGTERM, not uvicorn."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def listening_socket(host: str, port: int) -> socket.socket:
    """The REST API's bound socket, made here so that a port in use is a config error naming it.

    Its protocol is named (``IPPROTO_TCP``, not 0): asyncio turns Nagle's algorithm off (``TCP_NODELAY``) only on
    sockets whose ``proto`` says TCP, and uvicorn writes a response's head and body in two sends, so with Nagle on
    every body waited for the client's delayed ACK of the head: ~40 ms on each request, whatever the load (``ag
    bench api`` with one poller: p50 47.6 ms; services/control/README.md, "Under load").
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ConfigError(f"[control] cannot listen on {host}:{port}: {exc.strerror}") from None
    return sock


class ControlService(Service):
    name = "control"

    def __init__(self, bus: Bus, instance: str, config: ProjectConfig) -> None:
        super().__init__(bus, instance)
        self.config = config
        self.store = EpisodeStore(resolve_path(config.control.store))
        self.evaluator_names = [e.name for e in config.evaluators]
        self.runners: dict[str, tuple[EpisodeRunner, asyncio.Task[EpisodeRecord]]] = {}
        self.alive: set[tuple[str, str]] = set()
        self.app = create_app(self)
        self.port: int | None = None
        self._server: _EmbeddedServer | None = None
        self._server_task: asyncio.Task[None] | None = None
        self.hub = EventHub(self.store)
        self.summaries = OverviewCache()
        self.metrics = Metrics()
        self.api_token = self._api_token()

    # ------------------------------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self.bus.watch_alive(None, self._on_alive)
        sock = listening_socket(self.config.control.host, self.config.control.port)
        self.port = sock.getsockname()[1]
        self._server = _EmbeddedServer(
            uvicorn.Config(
                EpisodeReads(self.app, self), log_level="warning", lifespan="off", access_log=False
            )
        )
        self._server_task = asyncio.create_task(self._server.serve(sockets=[sock]))
        while not self._server.started:
            if self._server_task.done():
                self._server_task.result()
                raise ConfigError("the REST server stopped while starting")
            await asyncio.sleep(0.01)
        log.info("REST API on http://%s:%d", self.config.control.host, self.port)

    async def stop(self) -> None:
        for runner, task in list(self.runners.values()):
            runner.abort("control service stopping")
            task.cancel()
        for episode_id, (_, task) in list(self.runners.items()):
            try:
                await task
            except asyncio.CancelledError:
                pass  # the runner stopped the robot and recorded the episode before it ended
            except Exception:  # the runner catches everything on purpose: this is a bug, and it is said
                log.exception("episode %s did not end cleanly while control stopped", episode_id)
        if self._server is not None and self._server_task is not None:
            self._server.should_exit = True
            try:
                await self._server_task
            except asyncio.CancelledError:
                pass
            except Exception:
                log.exception("the REST server did not stop cleanly")
        self.store.close()

    def _on_alive(self, service: str, instance: str, alive: bool) -> None:
        (self.alive.add if alive else self.alive.discard)((service, instance))

    # ------------------------------------------------------------------------------------------ episodes
    async def start_episode(self, body: EpisodeRequest) -> EpisodeRecord:
        try:
            task = tasks.load_task(body.task)
        except TaskError as exc:
            raise HTTPException(422, f"task: {exc.message}") from None
        evaluators = body.evaluators or list(self.evaluator_names)
        unknown = [e for e in evaluators if e not in self.evaluator_names]
        if unknown:
            raise HTTPException(
                422, f"evaluators: not configured: {unknown} (configured: {self.evaluator_names})"
            )
        policy = policy_name(body.variant)
        configured = [p.name for p in self.config.policies]
        if policy is not None and policy not in configured:
            raise HTTPException(
                422, f"variant: no policy named {policy!r} is configured (configured: {configured})"
            )
        backend = body.backend or self.config.executor.backend
        if backend not in self.config.executor.backends:
            raise HTTPException(
                422, f"backend: {backend!r} is not enabled (enabled: {self.config.executor.backends})"
            )
        running = [i for i, (_, t) in self.runners.items() if not t.done()]
        if len(running) >= self.config.control.max_episodes:
            raise HTTPException(
                409, f"episode {running[0]} is still running on cell {self.cell}: abort it or wait"
            )
        record = EpisodeRecord(
            id=uuid.uuid4().hex[:12],
            task=body.task,
            instruction=body.instruction or task.instruction,
            seed=body.seed,
            variant=body.variant,
            evaluators=evaluators,
            backend=backend,
            status="pending",
            created_at=time.time(),
        )
        self.store.save_episode(record)
        recording = self._recording(record)

        def on_step(step: StepRecord) -> None:
            self.metrics.record_step(step)
            if recording is not None:
                try:
                    recording.log_step(step)
                except Exception as exc:  # a recording is for people; it never stops an episode
                    log.warning("rerun recording of episode %s: %s", record.id, exc)

        runner = EpisodeRunner(self.bus, self.config, self.store, record, self.hub.publish, on_step)
        task = asyncio.create_task(runner.run(), name=f"episode-{record.id}")
        task.add_done_callback(lambda t: asyncio.ensure_future(self._finished(t)))
        if recording is not None:
            task.add_done_callback(lambda _: recording.close())
        self.runners[record.id] = (runner, task)
        self.metrics.started.inc()
        return record

    def _recording(self, record: EpisodeRecord) -> EpisodeRecording | None:
        """``[control] rerun``: the episode logged live to the Rerun viewer or to a file of its own."""
        target = self.config.control.rerun
        if target == "off":
            return None
        from services.control.recording import EpisodeRecording, recording_path  # rerun-sdk only when asked

        try:
            recording = EpisodeRecording(record, self.store.image_path)
            if target == "spawn":
                return recording.spawn()
            return recording.save(resolve_path(str(recording_path(target, record.id))))
        except Exception as exc:  # no viewer, an unwritable folder: the episode runs, unrecorded
            log.warning("rerun recording of episode %s not started: %s", record.id, exc)
            return None

    async def _finished(self, task: asyncio.Task[EpisodeRecord]) -> None:
        if not task.cancelled() and task.exception() is None:
            self.metrics.episodes.labels(status=task.result().status).inc()

    def _api_token(self) -> str | None:
        """The bearer token for the motion endpoints, from the environment (never from a file).

        ``auth = "auto"`` requires it when a real robot backend is enabled and uses it whenever it is set.
        """
        control = self.config.control
        token = os.environ.get(control.api_token_env) or None
        needed = control.auth == "required" or (
            control.auth == "auto" and "rtde" in self.config.executor.backends
        )
        if control.auth == "off":
            return None
        if needed and not token:
            raise ConfigError(
                f"[control] the REST API needs a bearer token for the endpoints that start or stop motion: set "
                f"{control.api_token_env} (auth = {control.auth!r}, executor backends {self.config.executor.backends})"
            )
        if token is not None and len(token) < 16:
            raise ConfigError(f"{control.api_token_env} is too short: use at least 16 characters")
        register_secret(token)
        return token

    def episode(self, episode_id: str) -> EpisodeRecord | None:
        """The whole episode, steps included (the running one from memory)."""
        if episode_id in self.runners:
            return self.runners[episode_id][0].record
        return self.store.get(episode_id)

    def head(self, episode_id: str) -> EpisodeRecord | None:
        """The episode without reading its steps (the running one's record carries them: it is in memory)."""
        if episode_id in self.runners:
            return self.runners[episode_id][0].record
        return self.store.head(episode_id)

    def overview(self, episode_id: str) -> EpisodeOverview | None:
        """``GET /episodes/{id}``: the episode, its step count and its last step's summary; no step is parsed
        beyond the last one, whatever the episode's length."""
        if episode_id in self.runners:
            record = self.runners[episode_id][0].record
            return EpisodeOverview.of(record, len(record.steps), record.steps[-1] if record.steps else None)
        head = self.store.head(episode_id)
        if head is None:
            return None
        return EpisodeOverview.of(head, self.store.step_count(episode_id), self.store.last_step(episode_id))

    def overview_json(self, episode_id: str) -> bytes | None:
        """``GET /episodes/{id}``'s body: the summary above, encoded again only when the episode changed."""
        if episode_id in self.runners:
            record = self.runners[episode_id][0].record
            fingerprint: Any = running_fingerprint(record)
        else:
            fingerprint = ("stored", self.store.writes(episode_id))
        return self.summaries.get(episode_id, fingerprint, lambda: self.overview(episode_id))

    def overviews(self, records: list[EpisodeRecord]) -> list[EpisodeOverview]:
        """List entries: the episodes with their step counts (no step read)."""
        counts = self.store.step_counts([r.id for r in records])
        return [EpisodeOverview.of(r, counts.get(r.id, 0), None) for r in records]

    def steps(self, episode_id: str, after: int, limit: int) -> list[StepRecord] | None:
        if episode_id in self.runners:
            record = self.runners[episode_id][0].record
            return [s for s in record.steps if s.index > after][:limit]
        if self.store.head(episode_id) is None:
            return None
        return self.store.steps(episode_id, after, limit)

    def step(self, episode_id: str, index: int) -> StepRecord | None:
        if episode_id in self.runners:
            return next((s for s in self.runners[episode_id][0].record.steps if s.index == index), None)
        return self.store.step(episode_id, index)

    def record_verdict(self, record: EpisodeRecord, body: VerdictRequest) -> EpisodeRecord:
        """Turn a ``completed`` episode into succeeded or failed on a person's word (``judged_by: operator``)."""
        if record.status != "completed":
            raise HTTPException(
                409,
                f"episode {record.id} is {record.status}: a verdict is for a completed episode (the twin judged it "
                "done on a backend that cannot see the task)",
            )
        record.status = "succeeded" if body.success else "failed"
        record.judged_by = "operator"
        record.verdict = {"success": body.success, "note": body.note, "at": time.time()}
        record.reason = f"operator verdict: {'achieved' if body.success else 'not achieved'}" + (
            f" ({body.note})" if body.note else ""
        )
        self.store.save_episode(record)
        self.metrics.episodes.labels(status=record.status).inc()
        log.info("episode %s: %s", record.id, record.reason)
        return record

    async def reset_executor(self, body: ExecutorResetRequest) -> ExecutorResetReply:
        try:
            return await self.bus.request(
                keys.EXEC_RESET.key(self.cell, self.config.executor.instance),
                keys.EXEC_RESET,
                body,
                timeout=self.config.control.executor_timeout_s,
            )
        except AGError as exc:
            raise HTTPException(503, f"the executor did not reset: {exc}") from None

    async def abort_episode(self, episode_id: str) -> EpisodeRecord:
        if episode_id not in self.runners:
            record = self.store.get(episode_id)
            if record is None:
                raise HTTPException(404, f"episode_id: no episode {episode_id!r}")
            raise HTTPException(409, f"episode {episode_id} is not running (status {record.status})")
        runner, task = self.runners[episode_id]
        if task.done():
            raise HTTPException(409, f"episode {episode_id} is not running (status {runner.record.status})")
        runner.abort("aborted through the REST API")
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        return runner.record

    # -------------------------------------------------------------------------------------------- health
    async def health(self) -> dict[str, Any]:
        async def probe(service: str, instance: str) -> dict[str, Any]:
            entry: dict[str, Any] = {"service": service, "instance": instance, "alive": True}
            try:
                reply = await self.bus.request(
                    keys.health(service).key(self.cell, instance),
                    keys.health(service),
                    HealthRequest(),
                    timeout=2.0,
                )
                entry.update(healthy=reply.state == "running", state=reply.state, detail=reply.detail)
            except AGError as exc:
                entry.update(healthy=False, state="unreachable", detail={"error": exc.message})
            return entry

        seen = sorted(self.alive | {(self.name, self.instance)})
        instances = await asyncio.gather(*(probe(s, i) for s, i in seen))
        present = {s for s, _ in seen}
        expected = {"twin", "render", "fusion", "executor", "control"}
        missing = sorted(expected - present)
        missing += [f"evaluator/{e}" for e in self.evaluator_names if ("evaluator", e) not in seen]
        ok = not missing and all(i["healthy"] for i in instances)
        return {"ok": ok, "cell": self.cell, "missing": missing, "instances": list(instances)}

    def health_detail(self) -> dict[str, str | int | float | bool | None]:
        return {"port": self.port, "running": sum(1 for _, t in self.runners.values() if not t.done())}
