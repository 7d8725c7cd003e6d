"""The REST API (FastAPI) served by control. OpenAPI is published at ``/openapi.json``.

Every bad request is a 4xx whose ``detail`` names the field and what was expected; none is a 5xx.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from fastapi import FastAPI, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.control.records import EpisodeRecord, EpisodeRequest, EpisodeSummary
from shared import tasks
from shared.messages import EpisodeStatus

if TYPE_CHECKING:
    from services.control.service import ControlService


def _field_errors(exc: RequestValidationError) -> list[str]:
    messages = []
    for error in exc.errors():
        location = ".".join(str(p) for p in error.get("loc", ()) if p != "body") or "body"
        messages.append(f"{location}: {error.get('msg', 'invalid')}")
    return messages


def create_app(control: ControlService) -> FastAPI:
    app = FastAPI(
        title="AntiGrounding control",
        version="0.1.0",
        description="Start and inspect episodes of the AntiGrounding planning loop (simulation results are simulation results).",
    )

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        messages = _field_errors(exc)
        return JSONResponse(status_code=422, content={"detail": "; ".join(messages), "errors": messages})

    @app.post("/episodes", status_code=201, response_model=EpisodeSummary)
    async def start_episode(body: EpisodeRequest) -> EpisodeSummary:
        record = await control.start_episode(body)
        return EpisodeSummary(id=record.id, status=record.status)

    @app.get("/episodes", response_model=list[EpisodeRecord])
    async def list_episodes(
        status: EpisodeStatus | None = None,
        task: str | None = Query(None, max_length=64),
        limit: int = Query(50, ge=1, le=500),
        offset: int = Query(0, ge=0),
    ) -> list[EpisodeRecord]:
        return control.store.list(status=status, task=task, limit=limit, offset=offset)

    @app.get("/episodes/{episode_id}", response_model=EpisodeRecord)
    async def get_episode(episode_id: str) -> EpisodeRecord:
        record = control.episode(episode_id)
        if record is None:
            raise HTTPException(404, f"episode_id: no episode {episode_id!r}")
        return record

    @app.post("/episodes/{episode_id}/abort", response_model=EpisodeSummary)
    async def abort_episode(episode_id: str) -> EpisodeSummary:
        record = await control.abort_episode(episode_id)
        return EpisodeSummary(id=record.id, status=record.status)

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

    return app
