"""The REST API (FastAPI) served by control. OpenAPI is published at ``/openapi.json``; the dashboard at ``/``.

Every bad request is a 4xx whose ``detail`` names the field and what was expected; none is a 5xx. The endpoints
that start or stop motion (``POST /episodes``, ``POST /episodes/{id}/abort``) take a bearer token when one is
configured (``[control] auth``, ``api_token_env``).
"""

from __future__ import annotations

import hmac
import json
import re
from pathlib import Path
from typing import Annotated, Any, Protocol

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.control.events import EventHub
from services.control.metrics import Metrics
from services.control.records import (
    EpisodeOverview,
    EpisodeRecord,
    EpisodeRequest,
    EpisodeSummary,
    StepRecord,
    StepSummary,
    VerdictRequest,
)
from services.control.store import EpisodeStore
from shared import palette, tasks
from shared.messages import (
    CRITERIA,
    POLICY_PREFIX,
    VARIANTS,
    EpisodeStatus,
    ExecutorResetReply,
    ExecutorResetRequest,
)
from shared.settings.project import ProjectConfig


class Control(Protocol):
    """What the HTTP API asks of the control service (``services.control.service.ControlService`` is one). The
    service builds the app (``create_app(self)``); the API depends on this, not on the service's module."""

    config: ProjectConfig
    store: EpisodeStore
    hub: EventHub
    metrics: Metrics
    api_token: str | None

    def head(self, episode_id: str) -> EpisodeRecord | None: ...
    def overview(self, episode_id: str) -> EpisodeOverview | None: ...
    def overview_json(self, episode_id: str) -> bytes | None: ...
    def overviews(self, records: list[EpisodeRecord]) -> list[EpisodeOverview]: ...
    def steps(self, episode_id: str, after: int, limit: int) -> list[StepRecord] | None: ...
    def step(self, episode_id: str, index: int) -> StepRecord | None: ...
    def record_verdict(self, record: EpisodeRecord, body: VerdictRequest) -> EpisodeRecord: ...
    async def start_episode(self, body: EpisodeRequest) -> EpisodeRecord: ...
    async def reset_executor(self, body: ExecutorResetRequest) -> ExecutorResetReply: ...
    async def abort_episode(self, episode_id: str) -> EpisodeRecord: ...
    async def health(self) -> dict[str, Any]: ...


DASHBOARD = Path(__file__).with_name("dashboard.html")
EPISODE_ID = PathParam(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
EPISODE_PATH_PATTERN = r"/episodes/([A-Za-z0-9_-]{1,64})"  # GET /episodes/{id} with EPISODE_ID's constraints
_bearer = HTTPBearer(auto_error=False)


def _field_errors(exc: RequestValidationError) -> list[str]:
    messages = []
    for error in exc.errors():
        location = ".".join(str(p) for p in error.get("loc", ()) if p != "body") or "body"
        messages.append(f"{location}: {error.get('msg', 'invalid')}")
    return messages


class EpisodeReads:
    """ASGI in front of the FastAPI app: ``GET /episodes/{id}`` of a known episode answered straight from its cached
    bytes, everything else (an unknown id, a malformed one, any other path or method) passed on to FastAPI.

    The route stays declared in FastAPI (the OpenAPI schema, the 404 and 422 answers, the same body, which it gets
    from the same ``overview_json``). Why: dashboards poll this resource, and under ``ag bench api``'s load (100
    event streams, 50 pollers) the middleware stack, routing and parameter handling of FastAPI were most of the
    control process's CPU per request (py-spy, services/control/README.md, "Under load"); this path skips them and nothing else.
    """

    _PATH = re.compile(EPISODE_PATH_PATTERN)

    def __init__(self, app: FastAPI, control: Control) -> None:
        self.app = app
        self.control = control

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "GET":
            match = self._PATH.fullmatch(scope["path"])
            body = self.control.overview_json(match[1]) if match else None
            if body is not None:
                headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
                await send({"type": "http.response.start", "status": 200, "headers": headers})
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)


def create_app(control: Control) -> FastAPI:
    app = FastAPI(
        title="AntiGrounding control",
        version="0.1.0",
        description="Start and inspect episodes of the AntiGrounding planning loop "
        "(simulation results are simulation results; the oracle evaluator is an oracle, not a VLM).",
    )

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        messages = _field_errors(exc)
        return JSONResponse(status_code=422, content={"detail": "; ".join(messages), "errors": messages})

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse(status_code=exc.status_code, content={"detail": exc.detail}, headers=exc.headers)

    def motion_allowed(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
        """Bearer auth for the endpoints that start or stop motion (when a token is configured)."""
        if control.api_token is None:
            return
        if credentials is None or not hmac.compare_digest(
            credentials.credentials.encode(), control.api_token.encode()
        ):
            raise HTTPException(
                401, "Authorization: a valid 'Bearer <token>' is required to start or stop motion",
                headers={"WWW-Authenticate": "Bearer"},
            )  # fmt: skip

    def episode_or_404(episode_id: str) -> EpisodeRecord:
        """The episode's record (its steps only when it is running: it is in memory)."""
        record = control.head(episode_id)
        if record is None:
            raise HTTPException(404, f"episode_id: no episode {episode_id!r}")
        return record

    def step_or_404(episode_id: str, index: int) -> StepRecord:
        step = control.step(episode_id, index)
        if step is None:
            overview = control.overview(episode_id)
            if overview is None:
                raise HTTPException(404, f"episode_id: no episode {episode_id!r}")
            raise HTTPException(
                404, f"step: episode {episode_id} has no step {index} ({overview.steps} steps)"
            )
        return step

    dashboard_page = DASHBOARD.read_text().replace(
        '/*VOCABULARY*/{"criteria": [], "variants": [], "palette": ["#888"]}',
        json.dumps(
            {
                "criteria": list(CRITERIA),
                "variants": [*VARIANTS, *(f"{POLICY_PREFIX}{p.name}" for p in control.config.policies)],
                "palette": [f"#{r:02x}{g:02x}{b:02x}" for _, (r, g, b) in palette.PALETTE],
            }
        ),
    )

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    async def dashboard() -> HTMLResponse:
        return HTMLResponse(dashboard_page)

    @app.post(
        "/episodes", status_code=201, response_model=EpisodeSummary, dependencies=[Depends(motion_allowed)]
    )
    async def start_episode(body: EpisodeRequest) -> EpisodeSummary:
        record = await control.start_episode(body)
        return EpisodeSummary(id=record.id, status=record.status)

    @app.get("/episodes", response_model=list[EpisodeOverview])
    async def list_episodes(
        status: EpisodeStatus | None = None,
        task: str | None = Query(None, max_length=64),
        limit: int = Query(50, ge=1, le=500),
        offset: int = Query(0, ge=0, le=10**9),
    ) -> list[EpisodeOverview]:
        """The newest episodes first, each with its step count (``last_step`` is left out of the list)."""
        return control.overviews(control.store.list(status=status, task=task, limit=limit, offset=offset))

    @app.get("/episodes/{episode_id}", response_model=EpisodeOverview)
    async def get_episode(episode_id: Annotated[str, EPISODE_ID]) -> Response:
        """The episode: status, who judged it, stage, counts, its last step's summary and links; its steps are
        paged at ``/episodes/{id}/steps`` and whole one at a time at ``/episodes/{id}/steps/{n}``."""
        # The summary's bytes, encoded once per change of the episode (overview.py): dashboards poll this.
        body = control.overview_json(episode_id)
        if body is None:
            raise HTTPException(404, f"episode_id: no episode {episode_id!r}")
        return Response(body, media_type="application/json")

    @app.get("/episodes/{episode_id}/steps", response_model=list[StepSummary])
    async def list_steps(
        episode_id: Annotated[str, EPISODE_ID],
        after: int = Query(-1, ge=-1, le=10**6, description="only steps with a higher index"),
        limit: int = Query(100, ge=1, le=1000),
    ) -> list[StepSummary]:
        """The steps' summaries in order, paged: ``?after=<last index seen>&limit=M``."""
        steps = control.steps(episode_id, after, limit)
        if steps is None:
            raise HTTPException(404, f"episode_id: no episode {episode_id!r}")
        return [StepSummary.of(s) for s in steps]

    @app.get("/episodes/{episode_id}/steps/{step}", response_model=StepRecord)
    async def get_step(
        episode_id: Annotated[str, EPISODE_ID], step: Annotated[int, PathParam(ge=0, le=10**6)]
    ) -> StepRecord:
        """Everything the loop recorded for one step."""
        return step_or_404(episode_id, step)

    @app.get("/episodes/{episode_id}/steps/{step}/views/{view}.png", response_class=FileResponse)
    async def get_view_image(
        episode_id: Annotated[str, EPISODE_ID],
        step: Annotated[int, PathParam(ge=0, le=10**6)],
        view: Annotated[int, PathParam(ge=0, le=64)],
    ) -> FileResponse:
        return _image(step_or_404(episode_id, step), str(view))

    @app.get("/episodes/{episode_id}/steps/{step}/layout.png", response_class=FileResponse)
    async def get_layout_image(
        episode_id: Annotated[str, EPISODE_ID], step: Annotated[int, PathParam(ge=0, le=10**6)]
    ) -> FileResponse:
        return _image(step_or_404(episode_id, step), "layout")

    def _image(step: StepRecord, key: str) -> FileResponse:
        name = step.images.get(key)
        path = control.store.image_path(name) if name else None
        if path is None:
            have = ", ".join(sorted(step.images)) or "none"
            raise HTTPException(404, f"view: step {step.index} has no image {key!r} (stored: {have})")
        return FileResponse(path, media_type="image/png")

    @app.get("/episodes/{episode_id}/events")
    async def episode_events(
        episode_id: Annotated[str, EPISODE_ID],
        live: bool = True,
        last_event_id: Annotated[int | None, Header(ge=0)] = None,
    ) -> StreamingResponse:
        """Server-sent events: step started, candidates, scores, chosen, executed, finished."""
        record = episode_or_404(episode_id)
        running = record.status in ("pending", "running")

        return StreamingResponse(
            control.hub.stream(episode_id, last_event_id or 0, live and running),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache"},
        )

    @app.post(
        "/episodes/{episode_id}/abort", response_model=EpisodeSummary, dependencies=[Depends(motion_allowed)]
    )
    async def abort_episode(episode_id: Annotated[str, EPISODE_ID]) -> EpisodeSummary:
        record = await control.abort_episode(episode_id)
        return EpisodeSummary(id=record.id, status=record.status)

    @app.post(
        "/episodes/{episode_id}/verdict",
        response_model=EpisodeSummary,
        dependencies=[Depends(motion_allowed)],
    )
    async def record_verdict(episode_id: Annotated[str, EPISODE_ID], body: VerdictRequest) -> EpisodeSummary:
        """A person's verdict on a ``completed`` episode (the twin said done; the real cell decides)."""
        record = control.record_verdict(episode_or_404(episode_id), body)
        return EpisodeSummary(id=record.id, status=record.status)

    @app.post("/executor/reset", response_model=ExecutorResetReply, dependencies=[Depends(motion_allowed)])
    async def reset_executor(body: ExecutorResetRequest) -> ExecutorResetReply:
        """Clear an executor fault (a stop that could not be delivered) after a person checked the robot."""
        return await control.reset_executor(body)

    @app.get("/tasks")
    async def list_tasks() -> list[dict[str, Any]]:
        out = []
        for name in tasks.task_names():
            task = tasks.load_task(name)
            out.append(
                {"name": name, "instruction": task.instruction, "stages": [s.name for s in task.stages]}
            )
        return out

    @app.get("/health")
    async def health() -> dict[str, Any]:
        return await control.health()

    @app.get("/metrics", response_class=Response)
    async def metrics() -> Response:
        return Response(control.metrics.render(), media_type=CONTENT_TYPE_LATEST)

    return app
