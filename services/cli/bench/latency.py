"""``ag bench latency``: the decision step's latency, parallel pipeline against a sequential reference.

    ag bench latency --evaluators 3 --views 8 --vlm-latency 1.0 --json

Starts the services as processes (``ag up``'s supervisor) with M oracle evaluators whose answers are delayed by the
given latency, so they stand in for slow VLMs, then runs the same decision steps twice: through the fusion service
(every render and evaluator call concurrent) and through the same ``Decider`` with its render and evaluator calls
serialized by one lock here (the sequential reference: the paper's two-round protocol one request at a time, no
speculation). The critical path is the sum of the serial stages the two-round protocol cannot avoid: the filter, one
render round (the slowest worker's share of the views), the two VLM rounds (view ranking, then the assessment of the
active views) and the fusion arithmetic. With ``[fusion] speculate`` the pipeline asks the incumbent views'
assessment in the ranking round: ``rounds`` is the median number of evaluator rounds on a step's critical path and
``speculation_hit_rate`` the share of steps whose kept views were among those speculated (one round; ``--set
fusion.speculate_sets=K`` speculates K sets). Every step's decision (chosen candidate, active views, scores) is
checked against the sequential two-round reference. The oracles perceive with ``--noise`` (default 1.0) over the
default perception model so that views rank differently, as a VLM's do, or as the first oracle of
``--evaluators-from FILE`` does (e.g. ``configs/study.toml``). Each step starts from the previous step's kept views
with its ranks as ``view_prior`` (``--incumbents previous``, the default, as control does; before speculate_sets
every step started from the initial views, now ``--incumbents initial``). Medians over the steps are printed, and
with ``--json`` every step's record (``per_step``: speculation, calls, the incumbent and kept views, swaps, ranks).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    load_average,
    load_config,
    print_result,
    provenance,
    run,
    tool_parser,
)
from services.cli.supervisor import Supervisor
from services.control.planner import ProposalSampler, schedule
from services.fusion.decider import AskFn, Decider, RenderFn
from shared import keys, tasks
from shared.bus import Bus, free_tcp_port
from shared.config import PROJECT_ROOT
from shared.errors import AGError, ConfigError
from shared.messages import (
    AssessReply,
    AssessRequest,
    DecideReply,
    DecideRequest,
    FilterRequest,
    RenderRequest,
    ResetRequest,
    Segment,
    ViewImage,
)
from shared.settings.control import PlannerConfig
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.settings.project import load_project_config

TIMEOUT = 120.0


def serialized(render: RenderFn, ask: AskFn) -> tuple[RenderFn, AskFn]:
    """The sequential reference's collaborators: the decider issues a round's calls at once, one lock lets one
    through at a time, so the same decisions come from one request after another."""
    lock = asyncio.Lock()

    async def render_serially(request: DecideRequest, wanted: list[int]) -> dict[int, ViewImage]:
        async with lock:
            return await render(request, wanted)

    async def ask_serially(name: str, request: AssessRequest) -> AssessReply:
        async with lock:
            return await ask(name, request)

    return render_serially, ask_serially


def _views_file(count: int, tmp: Path) -> Path:
    """The first ``count`` views of the project's views file, as a views file of their own."""
    text = (PROJECT_ROOT / "configs" / "views.toml").read_text()
    blocks = text.split("[[views]]")
    path = tmp / "views.toml"
    path.write_text("[[views]]".join(blocks[: count + 1]))
    return path


def _inline(value: Any) -> str:
    """A TOML inline value (tables, arrays, numbers, strings, booleans): the evaluator tables go in as ``--set``."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{key} = {_inline(item)}" for key, item in value.items()) + "}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_inline(item) for item in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def oracle_settings(args: argparse.Namespace) -> dict[str, Any]:
    """What the bench's oracles perceive with: ``--noise`` over the default perception model, or the first oracle
    evaluator of ``--evaluators-from`` (its noise, perception model, correlation length, fresh share and progress
    measure; not its seed, latency or timeout, which the bench sets)."""
    if args.evaluators_from is None:
        return {"noise": 1.0 if args.noise is None else args.noise}
    if args.noise is not None:
        raise ConfigError("--noise and --evaluators-from both set the oracles' noise: give one")
    config, _ = load_project_config(args.evaluators_from)
    oracle = next((e for e in config.evaluators if isinstance(e, OracleEvaluatorConfig)), None)
    if oracle is None:
        raise ConfigError(f"--evaluators-from {args.evaluators_from}: the config has no oracle evaluator")
    return oracle.model_dump(include={"noise", "perception", "progress", "correlation_m", "fresh"})


def service_overrides(
    evaluators: int,
    latency: float,
    workers: int,
    store: Path,
    views: Path,
    count: int,
    oracle: dict[str, Any],
) -> list[str]:
    tables = ", ".join(
        _inline(
            {
                "name": f"o{k}",
                "provider": "oracle",
                "seed": k,
                **oracle,
                "latency_s": latency,
                "timeout_s": latency * 4 + 10,
            }
        )
        for k in range(1, evaluators + 1)
    )
    return [
        f"evaluators=[{tables}]",
        f'zenoh.connect=["tcp/127.0.0.1:{free_tcp_port()}"]',
        f"control.port={free_tcp_port()}",
        f'control.store="{store}"',
        f"render.workers={workers}",
        'fusion.unused_views="eager"',
        f'render.views_file="{views}"',
        f"fusion.initial_views={list(range(1, min(3, count) + 1))}",
        "fusion.canonical_view=1",
        f"fusion.active_views={min(3, count)}",
        f"fusion.timeout_s={latency * 30 + 60}",
        'log_level="warning"',
    ]


async def _run(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="ag-bench-") as tmp:
        views_file = _views_file(args.views, Path(tmp))
        overrides = service_overrides(
            args.evaluators,
            args.vlm_latency,
            args.workers,
            Path(tmp) / "episodes.sqlite",
            views_file,
            args.views,
            oracle_settings(args),
        )
        config, path = load_config(args, overrides)
        views = list(range(1, args.views + 1))
        fusion_config = config.fusion
        supervisor = Supervisor(config, path.resolve(), [*overrides, *args.set])  # the services see --set too
        await supervisor.start()
        try:
            await supervisor.wait_ready(120)
            return await _measure(supervisor.require_hub(), config, fusion_config, views, args)
        finally:
            await supervisor.stop()


async def _measure(
    bus: Bus, config: Any, fusion_config: Any, views: list[int], args: argparse.Namespace
) -> dict[str, Any]:
    cell = config.cell
    names = [e.name for e in config.evaluators]
    workers = sorted(i for s, i in await bus.alive("render"))
    task = tasks.load_task(args.task)
    reset = await bus.request(
        keys.TWIN_RESET.key(cell, config.twin.instance),
        keys.TWIN_RESET,
        ResetRequest(episode_id="bench", task=args.task, seed=args.seed),
        TIMEOUT,
    )
    state = reset.state
    sampler = ProposalSampler(PlannerConfig())
    rng = np.random.default_rng(args.seed)

    async def render_one_at_a_time(request: DecideRequest, wanted: list[int]) -> dict[int, ViewImage]:
        images: dict[int, ViewImage] = {}
        for view in wanted:
            message = RenderRequest(
                episode_id=request.episode_id,
                version=request.version,
                views=[view],
                segments=request.segments,
                width=config.render.width,
                height=config.render.height,
                marks=config.render.marks,
                inset=config.render.inset.requested(),
            )
            reply = await bus.request(
                keys.RENDER_VIEWS.key(cell, workers[0]), keys.RENDER_VIEWS, message, TIMEOUT
            )
            images.update({i.view: i for i in reply.images})
        return images

    async def ask(name: str, request: AssessRequest) -> AssessReply:
        return await bus.request(keys.EVAL_ASSESS.key(cell, name), keys.EVAL_ASSESS, request, TIMEOUT)

    two_rounds = fusion_config.model_copy(update={"speculate": False})
    sequential = Decider(two_rounds, views, *serialized(render_one_at_a_time, ask))
    rows = []
    active_views = views[: fusion_config.active_views]
    view_prior: list[tuple[int, float]] = []
    for step in range(args.steps):
        proposals = sampler.propose(np.array(state.tcp.position), schedule(PlannerConfig(), 0), None, rng)
        t = time.perf_counter()
        filtered = await bus.request(
            keys.TWIN_FILTER.key(cell, config.twin.instance),
            keys.TWIN_FILTER,
            FilterRequest(episode_id="bench", version=state.version, stage=0, proposals=proposals),
            TIMEOUT,
        )
        filter_s = time.perf_counter() - t
        segments: list[Segment] = [o.segment for o in filtered.outcomes if o.segment is not None]
        request = DecideRequest(
            episode_id="bench",
            step=step,
            version=state.version,
            task=task.context(0),
            segments=segments,
            evaluators=names,
            active_views=active_views,
            view_prior=view_prior,
            seed=args.seed,
        )
        t = time.perf_counter()
        parallel: DecideReply = await bus.request(
            keys.FUSION_DECIDE.key(cell, config.fusion.instance), keys.FUSION_DECIDE, request, TIMEOUT
        )
        parallel_s = filter_s + time.perf_counter() - t
        t = time.perf_counter()
        reference = await sequential.decide(request)
        sequential_s = filter_s + time.perf_counter() - t
        same_scores = len(reference.scores) == len(parallel.scores) and all(
            a.id == b.id and math.isclose(a.score, b.score, rel_tol=1e-9, abs_tol=1e-12)
            for a, b in zip(reference.scores, parallel.scores, strict=False)
        )
        if (reference.chosen, reference.active_views) != (
            parallel.chosen,
            parallel.active_views,
        ) or not same_scores:
            raise AGError(
                f"step {step}: the sequential reference (two rounds) chose T{reference.chosen} with views "
                f"{reference.active_views}, the pipeline T{parallel.chosen} with {parallel.active_views}"
            )
        if args.incumbents == "previous":  # as control carries them: the kept views and this step's ranks
            active_views = parallel.active_views
            view_prior = [(v.view, v.rank_score) for v in parallel.views if v.rank_score is not None]
        # One render round: the slowest worker renders its share of the views one after another.
        t = time.perf_counter()
        await render_one_at_a_time(request, [views[0]])
        one_view_s = time.perf_counter() - t
        render_round_s = one_view_s * math.ceil(len(views) / max(1, len(workers)))
        t = time.perf_counter()
        await ask(names[0], AssessRequest(
            episode_id="bench", step=step, version=state.version, kind="assess", task=task.context(0),
            segments=segments, views=parallel.active_views, images=[parallel.images[-1].png], seed=args.seed,
        ))  # fmt: skip
        vlm_call_s = time.perf_counter() - t
        critical_s = (
            filter_s + render_round_s + 2 * vlm_call_s + parallel.timings_ms.get("fuse_ms", 0.0) / 1000
        )
        calls = sum(e.calls for e in parallel.evaluators)
        rows.append(
            {
                "parallel_s": parallel_s,
                "sequential_s": sequential_s,
                "critical_path_s": critical_s,
                "calls": calls,
                "rounds": parallel.rounds,
                "speculation": parallel.speculation,
                "speculative_calls": parallel.speculative_calls,
                "speculated_sets": parallel.speculated_sets,
                "incumbent": list(request.active_views),
                "active_views": parallel.active_views,
                "swaps": [list(swap) for swap in parallel.replacements],
                "ranks": {v.view: round(v.rank_score, 3) for v in parallel.views if v.rank_score is not None},
                "rank_ms": round(parallel.timings_ms.get("rank_ms", 0.0)),
                "assess_ms": round(parallel.timings_ms.get("assess_ms", 0.0)),
                "render_ms": round(parallel.timings_ms.get("render_ms", 0.0)),
            }
        )
        print(
            f"step {step}: parallel {parallel_s:.2f} s, sequential {sequential_s:.2f} s, critical path {critical_s:.2f} s, "
            f"{calls} VLM calls, {len(segments)} candidates, speculation {parallel.speculation} "
            f"({request.active_views} -> {parallel.active_views})",
            file=sys.stderr,
            flush=True,
        )
    result = {
        key: round(statistics.median(r[key] for r in rows), 3)
        for key in ("parallel_s", "sequential_s", "critical_path_s")
    }
    result["calls"] = int(statistics.median(r["calls"] for r in rows))
    result["calls_mean"] = round(statistics.mean(r["calls"] for r in rows), 2)
    result["speculative_calls_mean"] = round(statistics.mean(r["speculative_calls"] for r in rows), 2)
    speculated = [r for r in rows if r["speculation"] != "off"]
    result.update(
        rounds=statistics.median(r["rounds"] for r in rows),
        speculation_hit_rate=round(sum(r["speculation"] == "hit" for r in speculated) / len(speculated), 3)
        if speculated
        else None,
        speculate_sets=fusion_config.speculate_sets if fusion_config.speculate else 0,
        incumbents=args.incumbents,
        oracle_noise=config.evaluators[0].noise,
        oracle_correlation_m=getattr(config.evaluators[0], "correlation_m", None),
        oracle_fresh=getattr(config.evaluators[0], "fresh", None),
        **provenance("ag bench latency", args.argv),
        same_decisions=True,  # every step checked above: chosen, active views and scores as the two-round protocol
        steps=len(rows),
        evaluators=len(names),
        views=len(views),
        render_workers=len(workers),
        vlm_latency_s=args.vlm_latency,
        parallel_over_critical=round(result["parallel_s"] / result["critical_path_s"], 3),
        speedup_over_sequential=round(result["sequential_s"] / result["parallel_s"], 2),
        machine=f"{os.cpu_count()} cores",
        loadavg=load_average(),
        per_step=rows,
    )
    return result


def main(argv: list[str], prog: str = "ag bench latency") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument("--evaluators", type=int, default=3, help="oracle evaluators standing in for VLMs")
    parser.add_argument(
        "--views", type=int, default=8, help="views ranked per step (the first N of the views file)"
    )
    parser.add_argument("--vlm-latency", type=float, default=1.0, help="seconds each evaluator call takes")
    parser.add_argument(
        "--noise",
        type=float,
        default=None,
        help="the oracles' perception noise (default 1.0) over the default perception model: views then rank "
        "differently, as a VLM's do (0: every view alike)",
    )
    parser.add_argument(
        "--evaluators-from",
        metavar="FILE",
        help="take the oracles' noise, perception model and progress measure from the first oracle evaluator of "
        "this config (e.g. configs/study.toml) instead of --noise",
    )
    parser.add_argument(
        "--incumbents",
        choices=("previous", "initial"),
        default="previous",
        help="each step's incumbent active views: previous (default, as control does: the last step's kept views, "
        "with its view ranks as view_prior) or initial (every step starts from the initial views, no prior; the "
        "bench's behaviour before speculate_sets)",
    )
    parser.add_argument("--workers", type=int, default=2, help="render workers")
    parser.add_argument("--steps", type=int, default=3, help="decision steps measured")
    parser.add_argument("--task", default="sponge_stacking", help="the task whose scene the steps plan in")
    parser.add_argument("--seed", type=int, default=0, help="its reset seed")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    args.argv = list(argv)
    if not (1 <= args.evaluators <= 8 and 1 <= args.views <= 8 and args.steps >= 1 and args.vlm_latency >= 0):
        parser.error("--evaluators and --views must be 1..8, --steps >= 1, --vlm-latency >= 0")

    def body() -> int:
        tasks.load_task(args.task)
        result = asyncio.run(_run(args))
        print_result(result, args.json)
        return EXIT_OK

    return run(prog, body)
