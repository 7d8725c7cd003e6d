"""The control service over the real services (separate processes): step records, stored images, server-sent
events, metrics, bearer auth on the motion endpoints, and reliability when services die mid-episode."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time

import httpx
import pytest
from rerun.chunk import RrdReader

from services.cli.bench.http_load import RawConnection
from services.cli.supervisor import Supervisor
from shared import keys
from shared.messages import HealthRequest

from .conftest import (
    SECRET,
    ended,
    episode_until,
    eventually,
    running_system,
    subprocess_env,
    system_overrides,
    whole_episode,
)

pytestmark = pytest.mark.slow
TOKEN = "test-api-token-0123456789"


async def _start(client: httpx.AsyncClient, headers: dict | None = None, **body) -> str:
    response = await client.post(
        "/episodes", json={"task": "sponge_stacking", "seed": 2, **body}, headers=headers
    )
    assert response.status_code == 201, response.text
    return response.json()["id"]


def _child(supervisor: Supervisor, service: str, instance: str):
    return next(c for c in supervisor.children if c.service == service and c.instance == instance)


async def _health(supervisor: Supervisor, service: str, instance: str):
    endpoint = keys.health(service)
    return await supervisor.hub.request(endpoint.key("c0", instance), endpoint, HealthRequest(), 5.0)


async def _event(client: httpx.AsyncClient, episode: str, kind: str, since: float, where) -> dict:
    """The first ``kind`` event of the episode's live stream stamped at or after ``since`` (``time.time()``) whose
    data ``where`` accepts."""
    async with client.stream("GET", f"/episodes/{episode}/events") as stream:
        name = None
        async for line in stream.aiter_lines():
            if line.startswith("event: "):
                name = line.removeprefix("event: ")
            elif line.startswith("data: ") and name == kind:
                event = json.loads(line.removeprefix("data: "))
                if event["time"] >= since and where(event["data"]):
                    return event
    raise AssertionError(f"the episode's event stream ended without the {kind} event waited for")


def _rerun_entities(path) -> dict[str, set[str]]:
    """Entity path -> its component columns, read back with Rerun's own reader."""
    entities: dict[str, set[str]] = {}
    for chunk in RrdReader(path).stream():
        names = chunk.to_record_batch().schema.names
        entities.setdefault(chunk.entity_path, set()).update(n for n in names if ":" in n)
    return entities


def _assert_recording(path, steps: int, views: list[int]) -> None:
    entities = _rerun_entities(path)
    for entity in (
        "/world/candidates/feasible",
        "/world/chosen",
        "/world/tcp",
        "/views/layout",
        "/scores/chosen",
    ):
        assert entity in entities, sorted(entities)
    assert "LineStrips3D:strips" in entities["/world/chosen"]
    assert "EncodedImage:blob" in entities["/views/layout"]
    assert views and all("EncodedImage:blob" in entities[f"/views/view_{v}"] for v in views)
    bodies = [e for e in entities if e.startswith("/world/bodies/") and e.count("/") == 3]
    assert "/world/bodies/yellow_sponge" in bodies and all(
        "Transform3D:translation" in entities[b] for b in bodies
    )
    assert any(
        "Boxes3D:half_sizes" in entities[e] for e in entities if e.startswith("/world/bodies/yellow_sponge/")
    )
    ticks = {
        row
        for chunk in RrdReader(path).stream()
        if chunk.entity_path == "/step/outcome"
        for row in chunk.to_record_batch().column("step").to_pylist()
    }
    assert ticks == set(range(steps))


async def test_steps_images_events_and_metrics_are_served(tmp_path):
    """Steps, rendered images, the event stream and Prometheus metrics of a running episode are served. Slow:
    every service as its own process under ag up's supervisor, an episode through them, renders on."""
    live = f'control.rerun="{tmp_path}/live/{{episode}}.rrd"'
    async with running_system(tmp_path, "planner.max_steps=4", live) as (_, client, _):
        episode = await _start(client)
        # Live server-sent events from the start to the finished event.
        kinds = []
        async with client.stream("GET", f"/episodes/{episode}/events") as stream:
            assert stream.headers["content-type"].startswith("text/event-stream")
            async for line in stream.aiter_lines():
                if line.startswith("event: "):
                    kinds.append(line.removeprefix("event: "))
                    if kinds[-1] == "finished":
                        break
        assert kinds[0] == "started" and kinds[-1] == "finished"
        for kind in ("step_started", "candidates", "scores", "chosen", "executed"):
            assert kind in kinds
        record = await episode_until(client, episode, ended)
        # The episode resource is a summary however long the episode: counts, the last step's summary, links.
        assert (
            record["steps"] == 4
            and record["last_step"]["index"] == 3
            and "candidates" not in record["last_step"]
        )
        assert record["links"]["steps"] == f"/episodes/{episode}/steps"
        page = (await client.get(f"/episodes/{episode}/steps", params={"after": 0, "limit": 2})).json()
        assert [s["index"] for s in page] == [1, 2] and {"proposed", "feasible", "outcome"} <= page[0].keys()
        # The summary is served from bytes cached per change of the episode: the last step as it ended, not as it
        # was when it joined the record (its outcome and time are filled in after it executed).
        steps = (await client.get(f"/episodes/{episode}/steps")).json()
        assert record["last_step"] == steps[-1] and "executing" not in record["last_step"]["outcome"]
        resource = await client.get(f"/episodes/{episode}")
        assert resource.headers["content-type"] == "application/json" and resource.json() == record
        unknown = await client.get("/episodes/nosuchepisode")
        assert unknown.status_code == 404 and unknown.json()["detail"].startswith("episode_id: no episode")
        assert (await client.get(f"/episodes/{'x' * 65}")).status_code == 422
        # The bench's light client reads the same resource and event stream.
        async with await RawConnection.open(client.base_url.host, client.base_url.port) as raw:
            status, body = await raw.get(f"/episodes/{episode}")
            assert status == 200 and json.loads(body) == record
            seen = [0]
            await raw.stream_events(f"/episodes/{episode}/events?live=false", asyncio.Event(), seen)
            assert seen[0] == len(kinds)
        listed = (await client.get("/episodes")).json()
        assert listed[0]["id"] == episode and listed[0]["steps"] == 4 and listed[0]["last_step"] is None
        step = (await client.get(f"/episodes/{episode}/steps/0")).json()
        assert step["index"] == 0 and step["candidates"] and step["timings_ms"]["filter_ms"] > 0
        for view in step["active_views"]:
            image = await client.get(f"/episodes/{episode}/steps/0/views/{view}.png")
            assert image.status_code == 200 and image.content.startswith(b"\x89PNG")
        layout = await client.get(f"/episodes/{episode}/steps/0/layout.png")
        assert layout.status_code == 200 and layout.headers["content-type"] == "image/png"
        missing = await client.get(
            f"/episodes/{episode}/steps/0/views/{9 if 9 not in step['active_views'] else 8}.png"
        )
        assert missing.status_code == 404 and "no image" in missing.json()["detail"]
        assert (await client.get(f"/episodes/{episode}/steps/99")).status_code == 404
        # Replay of the stored events after a given id, for a client that reconnects.
        replay = await client.get(
            f"/episodes/{episode}/events", params={"live": "false"}, headers={"Last-Event-ID": "3"}
        )
        ids = [int(line[4:]) for line in replay.text.splitlines() if line.startswith("id: ")]
        assert ids and min(ids) == 4 and "event: finished" in replay.text
        metrics = (await client.get("/metrics")).text
        assert f'ag_episodes_total{{status="{record["status"]}"}} 1.0' in metrics
        assert "ag_step_seconds_count 4.0" in metrics
        # 4 steps x (8 ranking prompts + 1 assessment)
        assert 'ag_vlm_calls_total{evaluator="oracle"} 36.0' in metrics
        # The export is a self-contained folder: the record, its events, every image the steps name.
        exported = await asyncio.to_thread(
            subprocess.run,
            [sys.executable, "-m", "services.cli", "export", episode, "--out", str(tmp_path / "out"),
             "--set", f'control.store="{tmp_path}/episodes.sqlite"'],
            capture_output=True, text=True, timeout=60, env=subprocess_env(),
        )  # fmt: skip
        assert exported.returncode == 0, exported.stderr
        folder = tmp_path / "out" / episode
        saved = json.loads((folder / "episode.json").read_text())
        assert saved["id"] == episode and len(saved["steps"]) == record["steps"]
        names = {name for s in saved["steps"] for name in s["images"].values()}
        assert names and names == {p.name for p in (folder / "images").iterdir()}
        assert len((folder / "events.jsonl").read_text().splitlines()) == len(ids) + 3
        # The same episode as a Rerun recording, exported and logged live while it ran.
        exported = await asyncio.to_thread(
            subprocess.run,
            [sys.executable, "-m", "services.cli", "export", episode, "--rerun", str(tmp_path / "out.rrd"),
             "--set", f'control.store="{tmp_path}/episodes.sqlite"'],
            capture_output=True, text=True, timeout=60, env=subprocess_env(),
        )  # fmt: skip
        assert exported.returncode == 0, exported.stderr
        _assert_recording(tmp_path / "out.rrd", 4, step["active_views"])
        live_file = tmp_path / "live" / f"{episode}.rrd"  # closed (flushed) as the episode's task ends
        await eventually(
            lambda: _assert_recording(live_file, 4, step["active_views"]) or True,
            "the live recording",
            retry=(AssertionError, ValueError, OSError),
        )


async def test_motion_endpoints_need_the_bearer_token_when_one_is_set(tmp_path, monkeypatch):
    """With a token configured, the endpoints that start or stop motion answer 401 without it. Slow: every
    service as its own process under ag up's supervisor, an episode through them."""
    monkeypatch.setenv("AG_API_TOKEN", TOKEN)
    async with running_system(tmp_path, "planner.max_steps=60") as (_, client, _):
        body = {"task": "sponge_stacking", "seed": 2}
        assert (await client.post("/episodes", json=body)).status_code == 401
        wrong = await client.post("/episodes", json=body, headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401 and "Bearer" in wrong.json()["detail"]
        auth = {"Authorization": f"Bearer {TOKEN}"}
        episode = await _start(client, headers=auth)
        assert (await client.get(f"/episodes/{episode}")).status_code == 200  # reading needs no token
        assert (await client.post(f"/episodes/{episode}/abort")).status_code == 401
        aborted = await client.post(f"/episodes/{episode}/abort", headers=auth)
        assert aborted.status_code == 200 and aborted.json()["status"] == "aborted"


def test_control_refuses_to_start_without_a_token_when_auth_is_required(tmp_path):
    """With the rtde backend enabled, control does not start without an API token. Slow: control as its own
    process, started to see it refuse."""
    env = subprocess_env(AG_TOKEN_SECRET=SECRET)
    env.pop("AG_API_TOKEN", None)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.control",
            *[a for o in system_overrides(tmp_path, 'control.auth="required"') for a in ("--set", o)],
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2 and "AG_API_TOKEN" in result.stderr


async def test_a_control_restart_mid_episode_loses_nothing_it_recorded(tmp_path):
    """Control killed mid-episode and started again: every step it recorded is there, the episode
    ``interrupted``. Slow: every service as its own process under ag up's supervisor, an episode through them,
    control killed and started again."""
    async with running_system(tmp_path) as (supervisor, client, overrides):
        episode = await _start(client)
        # Four segments the robot finished (a step count alone may include held steps, or one still executing).
        await eventually(
            lambda: _health(supervisor, "executor", "main"),
            "four executed segments",
            timeout=120.0,
            until=lambda h: h.detail["executed"] >= 4,
        )
        control = _child(supervisor, "control", "main")
        control.process.send_signal(signal.SIGKILL)
        await control.process.wait()
        executed = (await _health(supervisor, "executor", "main")).detail["executed"]
        # A new control process on the same store: the episode is interrupted, every executed step is there.
        restarted = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "services.control", *[a for o in overrides for a in ("--set", o)],
            env=subprocess_env(), stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        try:
            port = next(int(o.split("=")[1]) for o in overrides if o.startswith("control.port="))
            async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30) as fresh:
                await eventually(  # the new process serves once it is up
                    lambda: fresh.get(f"/episodes/{episode}"),
                    "the restarted control's REST API",
                    timeout=30.0,
                    retry=(httpx.TransportError,),
                )
                record = await whole_episode(fresh, episode)
                assert record["status"] == "interrupted" and "stopped" in record["reason"]
                moved = [s for s in record["steps"] if s["validation"].get("ok")]
                assert len(moved) >= executed >= 4  # nothing the robot did is missing from the record
        finally:
            restarted.send_signal(signal.SIGTERM)
            await restarted.wait()


async def test_killing_the_twin_mid_episode_fails_it_and_the_robot_stops(tmp_path):
    """The twin killed mid-episode: the episode fails naming it and the executor halts. Slow: every service as
    its own process under ag up's supervisor, an episode through them, one killed mid-episode."""
    async with running_system(tmp_path) as (supervisor, client, _):
        episode = await _start(client)
        await episode_until(client, episode, lambda r: r["steps"] >= 3)
        twin = _child(supervisor, "twin", "main")
        twin.process.send_signal(signal.SIGKILL)
        await twin.process.wait()
        record = await episode_until(client, episode, ended, timeout=90)
        assert record["status"] == "failed" and "twin" in record["reason"], record["reason"]
        executor = (await _health(supervisor, "executor", "main")).detail
        assert str(executor["halted"]).startswith("aborted")
        await asyncio.sleep(1.0)  # a negative check: a second in which the halted executor must not move
        assert (await _health(supervisor, "executor", "main")).detail["executed"] == executor["executed"]


async def test_killed_render_and_evaluator_workers_do_not_end_the_episode(tmp_path):
    """Render and evaluator workers killed mid-episode are restarted by ag up and the episode runs to its end.
    Slow: every service as its own process under ag up's supervisor, an episode through them (renders on), two
    killed and restarted, and the episode run to its end."""
    async with running_system(tmp_path) as (supervisor, client, _):
        episode = await _start(client)
        await episode_until(client, episode, lambda r: r["steps"] >= 3)
        worker = _child(supervisor, "render", "w0")
        worker.process.send_signal(signal.SIGKILL)
        await episode_until(client, episode, lambda r: r["steps"] >= 8)
        oracle = _child(supervisor, "evaluator", "oracle")
        oracle.process.send_signal(signal.SIGKILL)
        killed_at = (await client.get(f"/episodes/{episode}")).json()["steps"]
        await episode_until(client, episode, ended, timeout=200)
        record = await whole_episode(client, episode)
        assert oracle.restarts == 1 and worker.restarts == 1  # ag up brought both back
        # The episode ran to its own end: the task done, or its step limit; not a failure caused by the kills.
        assert record["status"] == "succeeded" or "step limit" in record["reason"], record["reason"]
        after = record["steps"][killed_at:]
        waited = [s for s in after if s["outcome"].startswith(("no decision", "outage"))]
        moved = [s for s in after if s["outcome"].startswith("executed")]
        assert len(waited) < 6 and len(moved) >= 5, [s["outcome"] for s in after]


async def test_a_frozen_evaluator_and_a_killed_fusion_cost_time_not_the_episode(tmp_path):
    """An evaluator that stops answering for 15 s (SIGSTOP: its token outlives it by the 4 s lease set here) and a
    fusion that dies mid-episode are outages: the robot stands still, the loop waits for them to come back (ag up
    restarts fusion; control sees its token go and does not wait out the decide deadline) and the episode goes on.
    The barren budget is 2 steps here and the freeze outlasts it (3-4 outage steps in our runs): were outage steps
    counted toward it, the episode would end.

    Slow: a whole system, an evaluator frozen past its lease, and the episode run to its end."""
    setting = ("fusion.render=false", "zenoh.lease_s=4", "planner.max_barren_steps=2")
    async with running_system(tmp_path, *setting) as (supervisor, client, _):
        episode = await _start(client)
        await episode_until(client, episode, lambda r: r["steps"] >= 2)
        oracle = _child(supervisor, "evaluator", "oracle")
        oracle.process.send_signal(signal.SIGSTOP)
        try:
            await asyncio.sleep(15.0)  # past the 4 s lease and more steps than the barren budget
        finally:
            oracle.process.send_signal(signal.SIGCONT)
        frozen_until = (await client.get(f"/episodes/{episode}")).json()["steps"]
        await episode_until(
            client, episode, lambda r: r["steps"] >= frozen_until + 2 or ended(r), timeout=120
        )
        fusion = _child(supervisor, "fusion", "main")
        # Killed while control waits for its decision: stopped first, killed once control has asked it (the
        # candidates event of a step with feasible candidates comes right before the decide request). Killed at a
        # random moment instead, ag up could have it back before control next asks, and no outage would be seen.
        stopped = time.time()
        fusion.process.send_signal(signal.SIGSTOP)
        try:
            await asyncio.wait_for(
                _event(client, episode, "candidates", stopped, lambda data: data["feasible"] > 0), timeout=120
            )
            await asyncio.sleep(0.5)  # the decide request on its way to the stopped fusion
        finally:
            killed = time.monotonic()
            fusion.process.send_signal(signal.SIGKILL)
        await episode_until(client, episode, ended, timeout=240)
        record = await whole_episode(client, episode)
        assert record["status"] == "succeeded", record["reason"]
        outages = [s for s in record["steps"] if s["outcome"].startswith("outage")]
        assert any("no evaluator answered" in s["outcome"] for s in outages), [
            s["outcome"] for s in record["steps"]
        ]
        decided = [s for s in outages if "fusion did not answer" in s["outcome"]]
        assert decided, [s["outcome"] for s in record["steps"]]
        assert fusion.restarts == 1  # ag up brought it back
        # The dead fusion was noticed by its token, not by the 180 s decide deadline.
        assert all(s["timings_ms"]["decide_ms"] < 30_000 for s in decided)
        assert time.monotonic() - killed < 180
        events = (await client.get(f"/episodes/{episode}/events", params={"live": "false"})).text
        assert "event: outage" in events and "event: outage_over" in events


async def test_secrets_never_reach_the_store(tmp_path, monkeypatch):
    """Neither the API token nor the twin/executor secret is written anywhere under the store. Slow: every
    service as its own process under ag up's supervisor, an episode through them."""
    monkeypatch.setenv("AG_API_TOKEN", TOKEN)
    async with running_system(tmp_path, "planner.max_steps=2") as (supervisor, client, _):
        episode = await _start(client, headers={"Authorization": f"Bearer {TOKEN}"})
        await episode_until(client, episode, ended)
        secrets = [TOKEN.encode(), supervisor.secret.encode()]
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert any(p.suffix == ".sqlite" for p in files)
    for path in files:
        content = path.read_bytes()
        assert not any(secret in content for secret in secrets), path


async def test_outcomes_say_who_judged_them_and_a_person_decides_what_only_the_twin_saw(tmp_path):
    """The simulated world judges its own episodes; on a dry run only the twin's simulation says the task is done,
    so the episode is ``completed`` until a person's verdict makes it succeeded or failed.

    Slow: every service as its own process under ag up's supervisor, an episode through them, on the simulated world and on a dry run."""
    async with running_system(tmp_path, "fusion.render=false") as (_, client, _):
        started = await client.post(
            "/episodes", json={"task": "sponge_stacking", "seed": 2, "backend": "dry-run"}
        )
        episode = started.json()["id"]
        record = await episode_until(client, episode, ended, timeout=240)
        assert record["status"] == "completed" and record["judged_by"] == "twin", record["reason"]
        assert "awaiting a person's verdict" in record["reason"]
        verdict = await client.post(f"/episodes/{episode}/verdict", json={"success": True, "note": "stacked"})
        assert verdict.status_code == 200 and verdict.json()["status"] == "succeeded"
        record = (await client.get(f"/episodes/{episode}")).json()
        assert record["judged_by"] == "operator" and record["verdict"]["note"] == "stacked"
        again = await client.post(f"/episodes/{episode}/verdict", json={"success": False})
        assert again.status_code == 409 and "completed" in again.json()["detail"]
        bad = await client.post(f"/episodes/{episode}/verdict", json={"success": "maybe"})
        assert bad.status_code == 422 and "success" in bad.text

        world = await client.post("/episodes", json={"task": "sponge_stacking", "seed": 2})
        record = await episode_until(client, world.json()["id"], ended, timeout=240)
        assert record["judged_by"] == "world" and record["status"] in ("succeeded", "failed")
