"""``ag demo``: ``ag up`` plus one episode through the REST API, one line per planning step; exit 0 on success.

    ag demo [--task sponge_stacking] [--seed 2] [--variant full] [--verbose] [--config FILE] [--set KEY=VALUE]

The last line says how the episode ended and what ran it: the executor backend (with the default config, the
simulated world: a simulation result) and the evaluators (with the default config, the oracle evaluator, which
scores from privileged simulator state and is not a VLM).
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import httpx

from services.cli.common import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, run, tool_parser
from services.cli.supervisor import Supervisor
from services.cli.up import add_system_args, install_stop, system_overrides
from shared import tasks
from shared.errors import AGError
from shared.logging import setup_logging
from shared.messages import VARIANTS
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.settings.project import ProjectConfig, load_project_config

# The demo's default seed. Not every seed succeeds: seed 2 finishes in a demo of reasonable length.
DEMO_SEED = 2
BACKENDS = {"sim": "simulated world", "dry-run": "dry run, nothing moves", "rtde": "UR5e over ur_rtde"}


def step_line(step: dict[str, Any]) -> str:
    """One line of a step summary (``GET /episodes/{id}/steps``)."""
    chosen = f"T{step['chosen']} S={step['chosen_score']:.2f}" if step.get("chosen") is not None else "none"
    return (
        f"step {step['index']:>2} | stage {step['stage_name']} t'={step['stage_step']} | "
        f"feasible {step['feasible']}/{step['proposed']} | chosen {chosen} | {step['total_ms'] / 1000:5.2f} s | "
        f"{step['outcome']}"
    )


def what_ran(config: ProjectConfig, record: dict[str, Any]) -> str:
    """``backend sim (simulated world), evaluators oracle (oracle, not a VLM)``: from the episode record."""
    backend = record.get("backend") or "?"
    names = []
    for name in record.get("evaluators") or []:
        try:
            spec = config.evaluator(name)
        except AGError:
            names.append(name)
            continue
        names.append(
            f"{name} (oracle, not a VLM)"
            if isinstance(spec, OracleEvaluatorConfig)
            else f"{name} ({spec.model})"
        )
    return f"backend {backend} ({BACKENDS.get(backend, backend)}), evaluators {', '.join(names) or 'none'}"


async def _demo(
    config: ProjectConfig, path: Path, overrides: list[str], body: dict[str, Any], ready_timeout: float
) -> int:
    stop = asyncio.Event()
    install_stop(stop)
    supervisor = Supervisor(config, path, overrides)
    try:
        await supervisor.start()
        await supervisor.wait_ready(ready_timeout)
        port = await supervisor.control_port()
        base = f"http://{config.control.host}:{port}"
        print(
            f"services up; starting {body['task']} (seed {body['seed']}, variant {body['variant']}) via {base}",
            flush=True,
        )
        async with httpx.AsyncClient(base_url=base, timeout=30.0) as client:
            response = await client.post("/episodes", json=body)
            if response.status_code != 201:
                raise AGError(f"POST /episodes answered {response.status_code}: {response.text}")
            episode_id = response.json()["id"]
            last = -1
            while True:
                record = (await client.get(f"/episodes/{episode_id}")).json()
                steps = (await client.get(f"/episodes/{episode_id}/steps", params={"after": last})).json()
                for step in steps:
                    print(step_line(step), flush=True)
                    last = step["index"]
                if record["status"] not in ("pending", "running") and last + 1 >= record["steps"]:
                    break
                if stop.is_set():
                    await client.post(f"/episodes/{episode_id}/abort")
                    print("interrupted: episode aborted", flush=True)
                    return EXIT_INTERRUPTED
                await asyncio.sleep(0.2)
        print(
            f"episode {episode_id} {record['status']}: {record['reason']} ({what_ran(config, record)})",
            flush=True,
        )
        return EXIT_OK if record["status"] == "succeeded" else EXIT_FAILED
    finally:
        await supervisor.stop()


def main(argv: list[str], prog: str = "ag demo") -> int:
    parser = tool_parser(prog, __doc__)
    add_system_args(parser)
    parser.add_argument("--task", default="sponge_stacking", help="a task name (ag tasks lists them)")
    parser.add_argument("--seed", type=int, default=DEMO_SEED, help=f"reset seed (default {DEMO_SEED})")
    parser.add_argument("--variant", default="full", choices=VARIANTS, help="the method or an ablation")
    parser.add_argument("--verbose", action="store_true", help="show the services' info logs")
    args = parser.parse_args(argv)

    def body() -> int:
        overrides = system_overrides(args) + ([] if args.verbose else ['log_level="warning"'])
        config, path = load_project_config(args.config, overrides)
        tasks.load_task(args.task)  # an unknown task is bad input: say so before anything starts
        setup_logging("info" if args.verbose else "warning", prefix="ag")
        request = {"task": args.task, "seed": args.seed, "variant": args.variant}
        return asyncio.run(_demo(config, path.resolve(), overrides, request, args.ready_timeout))

    return run(prog, body)
