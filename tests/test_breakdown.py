"""Where a step's time goes (``services/cli/breakdown.py``): every stage of an oracle step is measured where it
happens and lands in the step records, and the breakdown of ``ag bench tasks``' results is made from them.

One short planned-ahead episode on real services (twin, executor on the simulated world, the sim perception source,
the oracle, fusion without renders, as the oracle study runs) through control's own loop. What is checked is that
each stage is there and consistent (a round trip holds its server's time; the hops are what is left), never how fast
anything is: speed lives in the benchmarks.
"""

from __future__ import annotations

from pathlib import Path

from services.cli import breakdown, report
from services.control.store import EpisodeStore
from services.evaluator.service import EvaluatorService
from services.executor.service import ExecutorService
from services.fusion.service import FusionService
from services.perception.service import PerceptionService
from services.twin.service import TwinService
from tests.conftest import episode_in_process, make_config


async def test_every_stage_of_a_step_is_measured_and_the_report_breaks_the_steps_down(
    start_service, client_bus, tmp_path: Path, endpoint: str
):
    project = make_config(tmp_path, endpoint, "fusion.render=false", "planner.max_steps=4")
    for service, instance in (
        (TwinService, "main"),
        (ExecutorService, "main"),
        (PerceptionService, "sim"),
        (EvaluatorService, "oracle"),
        (FusionService, "main"),
    ):
        await start_service(service, instance, project)
    with EpisodeStore(tmp_path / "episodes.sqlite") as store:
        await episode_in_process(client_bus, project, store)
        records = [store.require(r.id) for r in store.list()]
    executed = [s for s in records[0].steps if s.execution.get("ok")]
    assert executed, [s.outcome for s in records[0].steps]
    for step in executed:
        t = step.timings_ms
        # Each round trip holds the time its server reports; what is left is the hop.
        for round_trip, server in (
            ("filter_ms", "filter.twin_ms"),
            ("decide_ms", "decide.total_ms"),
            ("validate_ms", "validate.twin_ms"),
            ("execute_ms", "execute.executor_ms"),
        ):
            assert t[round_trip] >= t[server] > 0, (round_trip, t)
        assert t["propose_ms"] > 0 and t["store_ms"] > 0
        assert all(float(a["latency_ms"]) >= 0 for a in step.assessments) and step.assessments
    resynced = [s.resync for s in records[0].steps if s.resync]
    assert resynced and all(r["round_trip_ms"] >= r["twin_ms"] >= r["waited_ms"] >= 0 for r in resynced)

    table = breakdown.breakdown(records)
    for stage in ("propose", "filter", "rank", "assess", "fuse", "oracle", "validate", "execute"):
        assert table[stage]["steps"] >= len(executed) and table[stage]["median_ms"] > 0, (stage, table)
    for stage in ("resync_wait", "resync", "store", "hops", "total"):
        assert stage in table, (stage, table)
    counted = [s for s in records[0].steps if not s.outcome.startswith("discarded")]
    assert table["total"]["steps"] == len(counted)
    document = report.write(records, tmp_path / "report")
    assert document["step_breakdown"] == table
    task = document["time_by_task"][records[0].task]
    assert task["episodes"] == 1 and task["steps"] == len(counted)
    assert task["step_s"] == round(sum(s.timings_ms["total_ms"] for s in counted) / 1000, 2)
    assert (
        task["execute_s"]
        == round(sum(s.timings_ms.get("execute.executor_ms", 0) for s in counted) / 1000, 2)
        > 0
    )
    assert task["validate_s"] > 0
    text = (tmp_path / "report" / "report.md").read_text()
    assert "## Where a step's time goes" in text and "| oracle |" in text and "| hops |" in text
