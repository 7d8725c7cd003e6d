"""``ag bench prior``: how well each directional prior points, given what the evaluators answer, in a real scene.

    ag bench prior [--config configs/study.toml] [--task sponge_stacking] [--seed 0] [--steps 10] [--repeats 16]
        [--rules best_gradient,score_weighted,softmax] [--json]

The guidance loop with the world held still: from the task's reset state (its first stage), every repeat runs
``--steps`` planning steps of the project's sampler and schedule (N, R and θ at t' = 0, 1, ...; ``[planner]`` of the
config), asks the config's first oracle evaluator about the active views (``[fusion] initial_views``; its noise,
correlation length and integer answers as configured; each repeat is another evaluator seed, so another set of
errors), fuses with fusion's own function (Eq. 2-3) and forms the next prior with each rule. Nothing moves, so the
best direction is known: of 400 directions spread over the sphere, the one whose segment of length ``r_min`` has the
highest true S_j (the oracle's privileged criteria under the paper's weights). Reported per rule: the median angle
between the prior's axis and that direction after each step, and the mean true task alignment of the chosen
candidate and of the best candidate each step was shown (4: no progress; services/evaluator). Segments are straight
lines at the current orientation and nothing is filtered: this measures the estimator, not an episode.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
from typing import Any

import numpy as np

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    load_config,
    print_result,
    provenance,
    run,
    tool_parser,
)
from services.control.planner import DirectionalPrior, ProposalSampler, schedule
from services.evaluator.oracle import Oracle
from services.fusion.fuse import fuse
from shared import tasks
from shared.cameras import load_views
from shared.config import resolve_path
from shared.errors import ConfigError
from shared.messages import PAPER_WEIGHTS, AssessRequest, Proposal, SceneSpec, Segment, TwinState
from shared.settings.control import PlannerConfig
from shared.settings.evaluator import OracleEvaluatorConfig
from shared.sim.world import World

RULES = ("best_gradient", "score_weighted", "softmax")
SPACING = 0.01  # metres between a straight segment's waypoints


def straight(state: TwinState, proposal: Proposal) -> Segment:
    start, end = np.array(state.tcp.position), np.array(proposal.target)
    count = max(2, math.ceil(float(np.linalg.norm(end - start)) / SPACING) + 1)
    return Segment(
        id=proposal.id,
        waypoints=np.linspace(start, end, count),
        orientations=np.tile(np.array(state.tcp.orientation), (count, 1)),
    )


def fibonacci_sphere(count: int) -> np.ndarray:
    k = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * k / count)
    azimuth = math.pi * (1 + 5**0.5) * k
    return np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])


class Scene:
    """One task's reset state and the oracle's view of it."""

    def __init__(self, config: Any, oracle_config: OracleEvaluatorConfig, task_name: str, seed: int) -> None:
        self.task = tasks.load_task(task_name)
        self.seed = seed
        self.scene: SceneSpec = self.task.reset(seed)
        world = World(self.scene, gravity=False)
        try:
            self.state = world.snapshot("bench", 1)
        finally:
            world.close()
        self.views = load_views(resolve_path(config.render.views_file))
        self.render = config.render
        self.oracle_config = oracle_config
        self.truth_oracle = self.oracle(0)
        self.origin = np.array(self.state.tcp.position)

    def oracle(self, repeat: int) -> Oracle:
        spec = self.oracle_config.model_copy(update={"seed": self.oracle_config.seed + repeat})
        return Oracle(spec, self.views, self.render.width, self.render.height, self.render.inset.requested())

    def true_totals(self, segments: list[Segment]) -> dict[int, np.ndarray]:
        truth, _ = self.truth_oracle.true_scores(self.task, self.scene, self.state, 0, segments)
        return truth

    def best_direction(self, length: float) -> np.ndarray:
        directions = fibonacci_sphere(400)
        segments = [
            straight(self.state, Proposal(id=k + 1, target=tuple(self.origin + length * d)))
            for k, d in enumerate(directions)
        ]
        truth = self.true_totals(segments)
        totals = np.array([truth[s.id] @ np.array(PAPER_WEIGHTS) for s in segments])
        return directions[int(np.argmax(totals))]


def episode(
    scene: Scene, config: Any, rule: str, repeat: int, steps: int, best: np.ndarray
) -> list[dict[str, float]]:
    planner: PlannerConfig = config.planner.model_copy(update={"prior": rule})
    sampler = ProposalSampler(planner)
    rng = np.random.default_rng(10_000 * repeat + scene.seed)
    oracle = scene.oracle(repeat)
    views = list(config.fusion.initial_views)
    weights = np.array(config.fusion.weights)
    prior: DirectionalPrior | None = None
    rows = []
    for step in range(steps):
        plan = schedule(planner, step)
        segments = [straight(scene.state, p) for p in sampler.propose(scene.origin, plan, prior, rng)]
        segments = [s for s in segments if len(s.waypoints) >= 2]
        request = AssessRequest(
            episode_id="bench",
            step=step,
            version=scene.state.version,
            kind="assess",
            prompt="structured",
            task=scene.task.context(0, scene.scene),
            segments=segments,
            views=views,
            images=[b"\x89PNG\r\n\x1a\n"],
            seed=scene.seed,
        )
        reply = oracle.assess(request, scene.task, scene.scene, scene.state)
        ids = [s.id for s in segments]
        fused = fuse(
            ids,
            views,
            {oracle.config.name: reply},
            asked=[oracle.config.name],
            weights=weights,
            lambda_c=config.fusion.lambda_c,
            prompt="structured",
            quorum=1,
        )
        truth = scene.true_totals(segments)
        chosen = fused.chosen if fused.chosen is not None else ids[0]
        prior = DirectionalPrior.from_scores(
            scene.origin,
            [s.waypoints[-1] for s in segments],
            [fused.scores.get(i, 0.0) for i in ids],
            rule,
            temperature=planner.prior_temperature,
        )
        angle = (
            math.degrees(math.acos(float(np.clip(prior.axis @ best, -1.0, 1.0))))
            if prior is not None
            else 90.0
        )
        rows.append(
            {
                "angle_deg": angle,
                "chosen_alignment": float(truth[chosen][1]),
                "best_alignment": max(float(v[1]) for v in truth.values()),
            }
        )
    return rows


def measure(args: argparse.Namespace) -> dict[str, Any]:
    config, path = load_config(args, [])
    oracle = next((e for e in config.evaluators if isinstance(e, OracleEvaluatorConfig)), None)
    if oracle is None:
        raise ConfigError(f"{path}: the config has no oracle evaluator")
    rules = [r.strip() for r in args.rules.split(",") if r.strip()]
    unknown = [r for r in rules if r not in RULES]
    if unknown:
        raise ConfigError(f"--rules: unknown {unknown} (known: {', '.join(RULES)})")
    scene = Scene(config, oracle, args.task, args.seed)
    best = scene.best_direction(config.planner.r_min)
    results: dict[str, Any] = {}
    for rule in rules:
        runs = [episode(scene, config, rule, k, args.steps, best) for k in range(args.repeats)]
        per_step = [
            {
                "step": t,
                "angle_deg_median": round(statistics.median(r[t]["angle_deg"] for r in runs), 1),
                "chosen_alignment_mean": round(statistics.mean(r[t]["chosen_alignment"] for r in runs), 3),
                "best_alignment_mean": round(statistics.mean(r[t]["best_alignment"] for r in runs), 3),
            }
            for t in range(args.steps)
        ]
        late = [row for r in runs for row in r[args.steps // 2 :]]
        results[rule] = {
            "angle_deg_median_late": round(statistics.median(row["angle_deg"] for row in late), 1),
            "chosen_alignment_mean": round(
                statistics.mean(row["chosen_alignment"] for r in runs for row in r), 3
            ),
            "best_alignment_mean": round(
                statistics.mean(row["best_alignment"] for r in runs for row in r), 3
            ),
            "per_step": per_step,
        }
    return {
        "task": args.task,
        "seed": args.seed,
        "config": str(path),
        "oracle": oracle.model_dump(include={"noise", "correlation_m", "fresh"}),
        "steps": args.steps,
        "repeats": args.repeats,
        "best_direction": [round(float(x), 3) for x in best],
        "rules": results,
        **provenance("ag bench prior", args.argv),
        "machine": f"{os.cpu_count()} cores",
    }


def main(argv: list[str], prog: str = "ag bench prior") -> int:
    parser = tool_parser(prog, __doc__)
    add_config_args(parser)
    parser.add_argument(
        "--task", default="sponge_stacking", help="the task whose reset scene the steps plan in"
    )
    parser.add_argument("--seed", type=int, default=0, help="its reset seed")
    parser.add_argument("--steps", type=int, default=10, help="planning steps per repeat (t' = 0, 1, ...)")
    parser.add_argument(
        "--repeats", type=int, default=16, help="repeats per rule, each another evaluator seed"
    )
    parser.add_argument("--rules", default=",".join(RULES), help=f"comma-separated: {','.join(RULES)}")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    args = parser.parse_args(argv)
    args.argv = list(argv)
    if args.steps < 2 or args.repeats < 1:
        parser.error("--steps must be >= 2 and --repeats >= 1")

    def body() -> int:
        tasks.load_task(args.task)
        result = measure(args)
        if args.json:
            print_result(result, True)
        else:
            lines = [f"{args.task} seed {args.seed}, oracle {result['oracle']}, {args.repeats} repeats"]
            for rule, row in result["rules"].items():
                lines.append(
                    f"{rule:15s} axis off the best direction (median, later steps) {row['angle_deg_median_late']:5.1f}°"
                    f"  chosen true alignment {row['chosen_alignment_mean']:.2f}"
                    f"  best shown {row['best_alignment_mean']:.2f}"
                )
            print("\n".join(lines))
        return EXIT_OK

    return run(prog, body)
