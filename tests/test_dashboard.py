"""The dashboard in headless Chromium (Debian's chromium driven by Playwright): the page loads, starts an episode
through its form, and shows the episode's active views and its view x criterion x candidate heatmap, live."""

from __future__ import annotations

import asyncio
import shutil

import pytest
from playwright.async_api import TimeoutError as PlaywrightTimeout
from playwright.async_api import async_playwright

from .conftest import ended, episode_until, eventually, running_system

pytestmark = pytest.mark.slow
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# Without the background-networking flags Chromium keeps trying hosts this closed network refuses.
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


async def test_the_dashboard_starts_an_episode_and_shows_its_views_and_heatmap(tmp_path):
    """The dashboard in headless Chromium starts an episode and shows its views, heatmap and timeline. Slow: a
    browser (headless Chromium) and a whole system under ag up."""
    assert CHROMIUM, "Debian's chromium is needed for this test: deploy/install.sh --test installs it"
    async with (
        running_system(tmp_path, "planner.max_steps=6") as (_, client, _),
        async_playwright() as playwright,
    ):
        browser = await playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = await browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda error: errors.append(str(error)))
            await page.goto(str(client.base_url) + "/")
            await page.wait_for_selector("#task option[value=sponge_stacking]", state="attached")
            await page.fill("#seed", "2")
            await page.select_option("#variant", "full")
            await page.click("#start-button")
            await page.wait_for_selector("#views img", timeout=60_000)
            await page.wait_for_selector("#heatmap-table td.cell", timeout=60_000)
            images = page.locator("#views img")
            assert await images.count() == 3
            await page.wait_for_function(
                "[...document.querySelectorAll('#views img')].every(i => i.complete && i.naturalWidth > 0)"
            )
            rows = await page.locator("#heatmap-table tr").count()
            assert rows == 1 + 3 * 4  # header + 4 criteria for each of the 3 active views
            values = await page.locator("#heatmap-table td.cell").evaluate_all(
                "cells => cells.map(c => parseFloat(c.dataset.value))"
            )
            assert values and all(1 <= v <= 10 for v in values)
            assert (await page.locator("#chosen").inner_text()).startswith("T")
            # The page follows the episode to its end through the event stream.
            await page.wait_for_function(
                "document.querySelector('#episode-status')?.textContent !== 'running'", timeout=90_000
            )
            status = await page.locator("#episode-status").inner_text()
            assert status in ("succeeded", "failed")
            assert await page.locator("#judged-by").inner_text() == "world"  # the simulated world judged it
            variants = await page.locator("#variant option").all_inner_texts()
            assert variants == [
                "full",
                "svt",
                "mvecw",
                "vgtg",
                "rcrm",
                "pivot",
            ]  # from shared.messages.VARIANTS
            assert await page.locator("#timeline-svg rect").count() >= 1
            assert not errors, errors
        finally:
            await browser.close()


async def test_the_dashboard_follows_an_episode_started_elsewhere_and_links_open_one(tmp_path):
    """Opened while an episode runs (started through the API, as with curl), the page shows that episode without a
    click, to its end even when an older answer arrives after a newer one; ``/#/episodes/<id>`` opens a given one.

    Every overview that says "running" reaches the page 2 s late, as on a loaded machine: an update started on a
    step's event then ends after the one started on ``finished``, and must not paint the episode running again (the
    page once stayed "running" forever after the episode ended).

    Slow: a browser (headless Chromium) and a whole system under ag up."""
    async with (
        running_system(tmp_path, "planner.max_steps=6") as (_, client, _),
        async_playwright() as playwright,
    ):
        first = (await client.post("/episodes", json={"task": "sponge_stacking", "seed": 2})).json()["id"]
        browser = await playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = await browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda error: errors.append(str(error)))

            async def late_while_running(route) -> None:
                response = await route.fetch()
                if (await response.json()).get("status") == "running":
                    await asyncio.sleep(2.0)
                await route.fulfill(response=response)

            await page.route(f"**/episodes/{first}", late_while_running)
            await page.goto(str(client.base_url) + "/")
            await page.wait_for_selector("#views img", timeout=60_000)  # no click: it opened the running one
            assert first in await page.locator("#title").inner_text()
            record = await episode_until(client, first, ended, timeout=150)
            try:
                await page.wait_for_function(
                    "document.querySelector('#episode-status')?.textContent !== 'running'", timeout=20_000
                )
            except PlaywrightTimeout:
                shown = await page.locator("#episode-status").inner_text()
                raise AssertionError(
                    f"the episode ended {record['status']}; the page still shows {shown}"
                ) from None
            await page.unroute_all(behavior="wait")
            # A second episode started elsewhere: the page moves on to it by itself.
            second = (await client.post("/episodes", json={"task": "sponge_stacking", "seed": 3})).json()[
                "id"
            ]
            await page.wait_for_function(
                f"document.querySelector('#title').textContent.includes('{second}')", timeout=30_000
            )
            # A link opens the first one again, and it stays there.
            await page.goto(str(client.base_url) + f"/#/episodes/{first}")
            await page.wait_for_function(
                f"document.querySelector('#title').textContent.includes('{first}')", timeout=30_000
            )
            assert int(await page.locator("#step-count").inner_text()) >= 1
            assert not errors, errors
        finally:
            await browser.close()


async def test_an_executor_fault_is_shown_until_a_person_resets_it(tmp_path):
    """A stop that does not take within ``stop_timeout_s`` faults the executor: here 10 ms, while the simulated
    robot, stopped on a slow segment that is surely moving, settles for 5000 physics steps first; the page says so
    above everything and resets it once a person gives their name.

    Slow: a browser (headless Chromium) and a whole system under ag up."""
    slow = ("executor.sim.realtime=true", "executor.max_tool_speed=0.02", "fusion.render=false")
    stubborn = ("executor.sim.settle_steps=5000", "executor.stop_timeout_s=0.01")
    async with (
        running_system(tmp_path, *slow, *stubborn) as (_, client, _),
        async_playwright() as playwright,
    ):
        episode = (await client.post("/episodes", json={"task": "sponge_stacking", "seed": 2})).json()["id"]

        async def moving() -> bool:
            instances = (await client.get("/health")).json()["instances"]
            return any(i["service"] == "executor" and i["detail"].get("moving") for i in instances)

        await eventually(moving, "a segment in motion", timeout=60)
        await client.post(f"/episodes/{episode}/abort")
        record = await episode_until(client, episode, ended)
        assert "faulted" in record["reason"], record["reason"]
        browser = await playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = await browser.new_page(viewport={"width": 1400, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda error: errors.append(str(error)))
            await page.goto(str(client.base_url) + "/")
            await page.wait_for_selector("#fault", state="visible", timeout=30_000)
            assert "after the stop" in await page.locator("#fault-reason").inner_text()
            await page.click("#fault-reset")  # without a name: refused on the page
            assert "who checked" in await page.locator("#fault-error").inner_text()
            await page.fill("#fault-operator", "ana")
            await page.click("#fault-reset")
            await page.wait_for_selector("#fault", state="hidden", timeout=30_000)
            health = (await client.get("/health")).json()
            executor = next(i for i in health["instances"] if i["service"] == "executor")
            assert executor["detail"]["faulted"] is None
            assert not errors, errors
        finally:
            await browser.close()
