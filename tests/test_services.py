"""Each service over real Zenoh sessions in the test process: its keys, its replies, its refusals."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from services.evaluator.service import EvaluatorService
from services.executor.service import ExecutorService
from services.fusion.service import FusionService
from services.render.service import RenderService
from services.twin.service import TwinService
from shared import keys, palette, tasks
from shared.bus import Bus
from shared.errors import RemoteError
from shared.imaging import decode_png
from shared.messages import (
    AssessRequest,
    BeginRequest,
    DecideRequest,
    ExecuteRequest,
    FilterRequest,
    Proposal,
    RenderRequest,
    ResetRequest,
    TwinState,
    ValidateRequest,
)

from .conftest import eventually, health

TIMEOUT = 20.0


async def _reset(bus: Bus, episode: str = "ep1", seed: int = 0):
    return await bus.request(
        keys.TWIN_RESET.key("c0", "main"),
        keys.TWIN_RESET,
        ResetRequest(episode_id=episode, task="sponge_stacking", seed=seed),
        TIMEOUT,
    )


async def _filter(bus: Bus, state: TwinState, *offsets, episode: str = "ep1"):
    here = np.array(state.tcp.position)
    proposals = [Proposal(id=i + 1, target=tuple(here + np.array(o))) for i, o in enumerate(offsets)]
    return await bus.request(
        keys.TWIN_FILTER.key("c0", "main"),
        keys.TWIN_FILTER,
        FilterRequest(episode_id=episode, version=state.version, stage=0, proposals=proposals),
        TIMEOUT,
    )


async def _validate(bus: Bus, state: TwinState, segment, gripper="none", episode: str = "ep1"):
    return await bus.request(
        keys.TWIN_VALIDATE.key("c0", "main"),
        keys.TWIN_VALIDATE,
        ValidateRequest(episode_id=episode, version=state.version, segment=segment, gripper=gripper),
        TIMEOUT,
    )


async def test_twin_serves_reset_filter_validate_and_publishes_each_committed_state(
    start_service, client_bus
):
    published: list[TwinState] = []

    async def on_state(_key: str, state: TwinState) -> None:
        published.append(state)

    client_bus.subscribe("ag/c0/twin/*/state", TwinState, on_state)
    await start_service(TwinService, "main")  # ready: its health answered client_bus after the subscription
    reset = await _reset(client_bus)
    assert reset.state.version == reset.grant.to_version
    filtered = await _filter(client_bus, reset.state, (0.05, 0.0, -0.05), (0.0, 0.0, -0.6))
    assert [o.id for o in filtered.outcomes] == [1, 2]
    assert filtered.outcomes[0].status == "ok" and filtered.outcomes[1].status == "prefix"
    validated = await _validate(client_bus, reset.state, filtered.outcomes[0].segment)
    assert validated.ok and validated.state.version == reset.state.version + 1
    await eventually(lambda: len(published) >= 2, "both states published", timeout=2.0)
    assert [s.version for s in published] == [reset.state.version, validated.state.version]


async def test_twin_refuses_stale_versions_and_bad_payloads_and_keeps_serving(start_service, client_bus):
    await start_service(TwinService, "main")
    reset = await _reset(client_bus)
    stale = reset.state.model_copy(update={"version": reset.state.version - 1})
    with pytest.raises(RemoteError) as caught:
        await _filter(client_bus, stale, (0.05, 0, 0))
    assert caught.value.code == "stale_version"
    replies = await asyncio.to_thread(
        lambda: list(
            client_bus.session.get(keys.TWIN_FILTER.key("c0", "main"), payload=b"\x93garbage", timeout=5.0)
        )
    )
    assert replies and replies[0].err is not None and b"bad_request" in replies[0].err.payload.to_bytes()
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(
            keys.TWIN_RESET.key("c0", "main"),
            keys.TWIN_RESET,
            ResetRequest(episode_id="e", task="nope", seed=0),
            TIMEOUT,
        )
    assert caught.value.code == "bad_task" and "unknown task 'nope'" in caught.value.remote_message
    assert (await _filter(client_bus, reset.state, (0.05, 0, 0))).outcomes[0].status == "ok"


async def test_render_worker_draws_the_twin_state_and_refuses_other_versions(
    start_service, client_bus, config
):
    await start_service(TwinService, "main")
    await start_service(RenderService, "w0")
    reset = await _reset(client_bus)
    filtered = await _filter(client_bus, reset.state, (0.1, 0.1, -0.05), (-0.1, 0.05, 0.0))
    segments = [o.segment for o in filtered.outcomes]
    request = RenderRequest(
        episode_id="ep1", version=reset.state.version, views=[1, 5], segments=segments, width=320, height=240
    )
    reply = await client_bus.request(keys.RENDER_VIEWS.key("c0", "w0"), keys.RENDER_VIEWS, request, TIMEOUT)
    assert [i.view for i in reply.images] == [1, 5]
    top = decode_png(reply.images[1].png)
    assert top.shape == (240, 320, 3)
    # The candidates' colours are drawn (the top view sees both endpoints).
    for segment in segments:
        colour = np.array(palette.colour_rgb(segment.id))
        assert np.any(np.all(np.abs(top.astype(int) - colour) < 8, axis=2)), palette.colour_name(segment.id)
    again = await client_bus.request(keys.RENDER_VIEWS.key("c0", "w0"), keys.RENDER_VIEWS, request, TIMEOUT)
    assert again.images == reply.images  # same state, candidates and settings: the same bytes
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(
            keys.RENDER_VIEWS.key("c0", "w0"),
            keys.RENDER_VIEWS,
            request.model_copy(update={"version": reset.state.version - 1}),
            TIMEOUT,
        )
    assert caught.value.code == "stale_version"


async def test_oracle_evaluator_answers_every_drawn_candidate_in_the_vlm_schema(start_service, client_bus):
    await start_service(TwinService, "main")
    await start_service(EvaluatorService, "oracle")
    reset = await _reset(client_bus)
    filtered = await _filter(client_bus, reset.state, (0.1, 0.0, -0.1), (-0.1, 0.0, 0.1), (0.0, 0.1, 0.0))
    task = tasks.load_task("sponge_stacking")
    request = AssessRequest(
        episode_id="ep1",
        step=0,
        version=reset.state.version,
        kind="assess",
        task=task.context(0),
        segments=[o.segment for o in filtered.outcomes],
        views=[1, 4, 7],
        images=[b"layout"],
    )
    reply = await client_bus.request(keys.EVAL_ASSESS.key("c0", "oracle"), keys.EVAL_ASSESS, request, TIMEOUT)
    assert reply.provider == "oracle" and reply.template_version.startswith("oracle")
    assert [v.view for v in reply.views] == [1, 4, 7]
    for view in reply.views:
        assert view.valid and 0 <= view.clarity <= 10
        assert sorted(s.id for s in view.scores) == [1, 2, 3]
    again = await client_bus.request(keys.EVAL_ASSESS.key("c0", "oracle"), keys.EVAL_ASSESS, request, TIMEOUT)
    assert again.views == reply.views
    bad = request.model_copy(update={"kind": "view"})  # a single-view request with three views
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(keys.EVAL_ASSESS.key("c0", "oracle"), keys.EVAL_ASSESS, bad, TIMEOUT)
    assert caught.value.code == "bad_request"


async def test_fusion_renders_ranks_assesses_and_chooses(start_service, client_bus):
    for service, instance in (
        (TwinService, "main"),
        (RenderService, "w0"),
        (RenderService, "w1"),
        (EvaluatorService, "oracle"),
        (FusionService, "main"),
    ):
        await start_service(service, instance)
    await eventually(  # fusion follows the workers' tokens: all of them, so every run shares the views alike
        lambda: health(client_bus, "fusion"),
        "fusion sees both render workers",
        until=lambda h: h.detail["render_workers"] == 2,
    )
    reset = await _reset(client_bus)
    filtered = await _filter(client_bus, reset.state, (0.1, 0.0, -0.1), (-0.1, 0.0, 0.1), (0.0, 0.1, 0.0))
    task = tasks.load_task("sponge_stacking")
    request = DecideRequest(
        episode_id="ep1",
        step=0,
        version=reset.state.version,
        task=task.context(0),
        segments=[o.segment for o in filtered.outcomes],
        evaluators=["oracle"],
    )
    reply = await client_bus.request(
        keys.FUSION_DECIDE.key("c0", "main"), keys.FUSION_DECIDE, request, TIMEOUT
    )
    assert reply.chosen in (1, 2, 3)
    assert len(reply.active_views) == 3
    assert sorted(s.id for s in reply.scores) == [1, 2, 3]
    assert reply.chosen == max(reply.scores, key=lambda s: s.score).id
    ranked = [v for v in reply.views if v.rank_score is not None]
    assert len(ranked) == 8  # eager: every view ranked
    alphas = [v.alpha for v in reply.views if v.active]
    assert sum(alphas) == pytest.approx(1.0)
    assert reply.evaluators[0].ok and reply.evaluators[0].calls == 9  # 8 ranking prompts + 1 assessment
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(
            keys.FUSION_DECIDE.key("c0", "main"),
            keys.FUSION_DECIDE,
            request.model_copy(update={"evaluators": ["gpt9"]}),
            TIMEOUT,
        )
    assert caught.value.code == "bad_request" and "gpt9" in caught.value.remote_message


async def test_executor_runs_only_validated_segments_once_and_inside_the_box(start_service, client_bus):
    await start_service(TwinService, "main")
    await start_service(ExecutorService, "main")
    reset = await _reset(client_bus)
    exec_key = keys.EXEC_EXECUTE.key("c0", "main")
    begin = await client_bus.request(
        keys.EXEC_BEGIN.key("c0", "main"),
        keys.EXEC_BEGIN,
        BeginRequest(grant=reset.grant, scene=reset.scene),
        TIMEOUT,
    )
    assert begin.backend == "sim"
    filtered = await _filter(client_bus, reset.state, (0.05, 0.0, -0.05))
    validated = await _validate(client_bus, reset.state, filtered.outcomes[0].segment)
    request = ExecuteRequest(validated=validated.validated, predicted=validated.state)
    moved = validated.validated.segment.waypoints.copy()
    moved[-1, 2] -= 0.05
    forged = request.model_copy(
        update={
            "validated": validated.validated.model_copy(
                update={"segment": validated.validated.segment.model_copy(update={"waypoints": moved})}
            )
        }
    )
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(exec_key, keys.EXEC_EXECUTE, forged, TIMEOUT)
    assert caught.value.code == "bad_token"
    reply = await client_bus.request(exec_key, keys.EXEC_EXECUTE, request, TIMEOUT)
    assert reply.ok and reply.divergence.tcp_m < 0.01
    np.testing.assert_allclose(reply.tcp.position, validated.state.tcp.position, atol=0.01)
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(exec_key, keys.EXEC_EXECUTE, request, TIMEOUT)  # replay
    assert caught.value.code == "bad_token"
    # A segment the twin validates but that leaves the executor's workspace box (y beyond 0.30 m).
    high = await _filter(client_bus, validated.state, (0.0, 0.32, 0.0))
    assert high.outcomes[0].status == "ok"
    up = await _validate(client_bus, validated.state, high.outcomes[0].segment)
    assert up.ok
    with pytest.raises(RemoteError) as caught:
        await client_bus.request(
            exec_key, keys.EXEC_EXECUTE, ExecuteRequest(validated=up.validated, predicted=up.state), TIMEOUT
        )
    assert caught.value.code == "refused" and "workspace box" in caught.value.remote_message
