"""``ag refine``: offline prompt refinement from the execution logs (paper Appendix C). Never changes what runs.

    ag refine [--store PATH] [--episodes ID,...] [--meta-evaluator NAME] [--template structured-v4] [--out DIR]

Only executed trajectories supply outcomes: every step whose segment was validated and executed contributes the
criterion scores of the candidate it executed (averaged over the active views and evaluators that answered) and its
observed outcome, whether its episode achieved the task. Criterion weights w (non-negative, summing to 1) are fitted
so that the fused score w·s predicts those outcomes better (logistic fit, log-loss compared with the weights in use),
and the prediction-outcome mismatches are listed. With ``--meta-evaluator`` naming a configured VLM, it is shown
the current question wording and the mismatches and asked for revised wording, which becomes a new template version.

It writes ``<out>/weights-<stamp>.toml`` (and ``<out>/<template>-refined-<stamp>.toml``); the active prompt and
weights change only when the user selects them (``--set fusion.weights=[...]``, ``templates.structured``).
"""

from __future__ import annotations

import asyncio
import json
import os
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.cli.common import (
    EXIT_OK,
    add_config_args,
    add_store_arg,
    load_config,
    read_store,
    run,
    tool_parser,
)
from services.control.records import EpisodeRecord
from services.evaluator.chat import ChatClient, Message
from services.evaluator.prompts import load_template
from shared.config import PROJECT_ROOT, resolve_path
from shared.errors import AGError, ConfigError
from shared.messages import CRITERIA
from shared.settings.evaluator import OpenAIEvaluatorConfig


@dataclass(frozen=True)
class Sample:
    episode: str
    step: int
    scores: np.ndarray  # (4,) the executed candidate's criterion scores
    outcome: float  # 1: its episode achieved the task


def samples(records: list[EpisodeRecord]) -> list[Sample]:
    out = []
    for record in records:
        if record.status not in ("succeeded", "failed"):
            continue  # an aborted or interrupted episode has no outcome
        for step in record.steps:
            if step.chosen is None or not step.execution.get("ok"):
                continue  # not executed: no outcome (the paper's rule)
            vectors = [
                [s[k] for k in CRITERIA]
                for answer in step.assessments
                if answer.get("kind") == "assess"
                for view in answer["views"]
                if view.get("valid") and view["view"] in step.active_views
                for s in view["scores"]
                if s["id"] == step.chosen
            ]
            if vectors:
                out.append(
                    Sample(
                        record.id, step.index, np.mean(vectors, axis=0), float(record.status == "succeeded")
                    )
                )
    return out


def _loss(weights: np.ndarray, scale: float, bias: float, x: np.ndarray, y: np.ndarray) -> float:
    p = 1 / (1 + np.exp(-(scale * (x @ weights) + bias)))
    p = np.clip(p, 1e-9, 1 - 1e-9)
    return float(-np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)))


def fit(
    x: np.ndarray, y: np.ndarray, start: np.ndarray, free_weights: bool, iterations: int = 3000
) -> tuple[np.ndarray, float, float]:
    """Logistic fit of y on scale·(w·x)+bias; w = softmax(theta) stays on the simplex. Gradient descent (Adam)."""
    theta = np.log(np.clip(start, 1e-6, None))
    scale = 0.5
    bias = -scale * float(x.mean(axis=0) @ start)
    params = np.concatenate([theta, [scale, bias]])
    m, v = np.zeros_like(params), np.zeros_like(params)
    rate, b1, b2 = 0.05, 0.9, 0.999
    for t in range(1, iterations + 1):
        theta, scale, bias = params[:4], params[4], params[5]
        w = np.exp(theta - theta.max())
        w /= w.sum()
        z = scale * (x @ w) + bias
        p = 1 / (1 + np.exp(-z))
        error = p - y  # d loss / dz
        grad_w = scale * (x.T @ error) / len(y)
        jacobian = np.diag(w) - np.outer(w, w)  # d softmax / d theta
        grad = np.concatenate(
            [jacobian @ grad_w if free_weights else np.zeros(4), [np.mean(error * (x @ w)), np.mean(error)]]
        )
        m = b1 * m + (1 - b1) * grad
        v = b2 * v + (1 - b2) * grad**2
        params = params - rate * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + 1e-8)
    theta, scale, bias = params[:4], params[4], params[5]
    w = np.exp(theta - theta.max())
    return w / w.sum(), float(scale), float(bias)


def refine_weights(data: list[Sample], current: np.ndarray) -> dict[str, Any]:
    if len(data) < 8 or len({s.outcome for s in data}) < 2:
        raise AGError(
            f"refinement needs executed steps from both successful and failed episodes: have {len(data)} steps, "
            f"outcomes {sorted({s.outcome for s in data})}"
        )
    x = np.array([s.scores for s in data])
    y = np.array([s.outcome for s in data])
    base_w, base_scale, base_bias = fit(x, y, current, free_weights=False)
    new_w, new_scale, new_bias = fit(x, y, current, free_weights=True)
    before = _loss(base_w, base_scale, base_bias, x, y)
    after = _loss(new_w, new_scale, new_bias, x, y)
    if after > before:  # never propose weights that predict worse than the ones in use
        new_w, new_scale, new_bias, after = base_w, base_scale, base_bias, before
    predicted = 1 / (1 + np.exp(-(new_scale * (x @ new_w) + new_bias)))
    mismatches = sorted(
        (
            {"episode": s.episode, "step": s.step, "predicted": round(float(p), 3), "outcome": int(s.outcome),
             "scores": dict(zip(CRITERIA, np.round(s.scores, 2).tolist(), strict=True))}
            for s, p in zip(data, predicted, strict=True)
            if abs(p - s.outcome) > 0.5
        ),
        key=lambda m: -abs(m["predicted"] - m["outcome"]),
    )  # fmt: skip
    return {
        "samples": len(data),
        "episodes": len({s.episode for s in data}),
        "current_weights": [round(float(w), 4) for w in current],
        "weights": [round(float(w), 4) for w in new_w],
        "log_loss_current": round(before, 4),
        "log_loss_refined": round(after, 4),
        "mismatches": mismatches,
    }


async def revise_wording(
    spec: OpenAIEvaluatorConfig, template: dict[str, Any], fitted: dict[str, Any]
) -> dict[str, Any]:
    """Ask the meta-evaluator for revised question wording; returns the template's fields with new text."""
    key = os.environ.get(spec.api_key_env or "", "") or None
    client = ChatClient(spec, key, None)
    try:
        instruction = (
            "You improve the wording of a robot-planning evaluation prompt. Below are the prompt's current texts "
            "('system' and 'view' and 'assess', with $placeholders that must stay as they are), the criterion "
            "weights fitted to execution outcomes, and steps where the predicted quality disagreed with what "
            "happened. Rewrite the criterion definitions and questions so that a vision-language model's scores "
            "would better predict the outcomes. Keep every $placeholder, the answer format and the JSON-only "
            'rule. Answer with one JSON object {"system": ..., "view": ..., "assess": ..., "rationale": ...}.'
        )
        payload = {
            "current": {k: template[k] for k in ("system", "view", "assess")},
            "fitted_weights": dict(zip(CRITERIA, fitted["weights"], strict=True)),
            "mismatches": fitted["mismatches"][:20],
        }
        loop = asyncio.get_running_loop()
        result = await client.complete(
            [Message.text("system", instruction), Message.text("user", json.dumps(payload))],
            max_tokens=4096,
            schema=None,
            schema_name="prompt_revision",
            template_version=f"refine:{template['version']}",
            deadline=loop.time() + spec.timeout_s,
        )
    finally:
        await client.close()
    text = result.content[result.content.find("{") : result.content.rfind("}") + 1]
    try:
        revised = json.loads(text)
    except json.JSONDecodeError as exc:
        raise AGError(f"meta-evaluator {spec.name} did not answer with JSON: {exc}") from None
    missing = [k for k in ("system", "view", "assess") if not isinstance(revised.get(k), str)]
    if missing:
        raise AGError(f"meta-evaluator {spec.name}: the revision lacks {missing}")
    for field in ("view", "assess"):
        lost = [
            p for p in ("$candidates", "$format", "$ids") if p in template[field] and p not in revised[field]
        ]
        if lost:
            raise AGError(
                f"meta-evaluator {spec.name}: the revised '{field}' text dropped the placeholders {lost}"
            )
    return {
        **template,
        **{k: revised[k] for k in ("system", "view", "assess")},
        "rationale": str(revised.get("rationale", "")),
    }


def _toml_string(value: str) -> str:
    return '"""\n' + value.replace("\\", "\\\\").replace('"""', '\\"\\"\\"') + '\n"""'


def write_outputs(
    out: Path, fitted: dict[str, Any], stamp: str, template: dict[str, Any] | None
) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = []
    weights = out / f"weights-{stamp}.toml"
    weights.write_text(
        "# Criterion weights fitted by `ag refine` to executed steps' outcomes (safety, task alignment, efficiency,\n"
        "# physical plausibility). Not active: select them with --set 'fusion.weights=[...]' or in [fusion].\n"
        f"weights = {fitted['weights']}\n"
        f"current_weights = {fitted['current_weights']}\n"
        f"log_loss_current = {fitted['log_loss_current']}\n"
        f"log_loss_refined = {fitted['log_loss_refined']}\n"
        f"samples = {fitted['samples']}\n"
        f"episodes = {fitted['episodes']}\n"
    )
    written.append(weights)
    if template is not None:
        version = f"{template['version']}-refined-{stamp}"
        rationale = " ".join(str(template.get("rationale", "")).split())
        lines = [
            "# Revised by `ag refine` with a meta-evaluator. Not active: select it with the evaluator's",
            f'# templates.structured = "{version}".',
            *[f"# rationale: {rationale[k : k + 100]}" for k in range(0, len(rationale), 100)],
            f'version = "{version}"',
            f'prompt = "{template["prompt"]}"',
            f'description = "{template.get("description", "")} (refined)"',
        ]
        for key in ("system", "view", "assess", "reask"):
            lines.append(f"{key} = {_toml_string(template[key])}")
        path = out / f"{version}.toml"
        path.write_text("\n".join(lines) + "\n")
        # What we wrote must load as a template file, exactly as the evaluator will load it.
        load_template(out, version, template["prompt"])
        written.append(path)
    return written


def main(argv: list[str], prog: str = "ag refine") -> int:
    parser = tool_parser(prog, __doc__)
    add_store_arg(parser)
    parser.add_argument(
        "--episodes", help="comma-separated episode ids (default: every episode in the store)"
    )
    parser.add_argument(
        "--meta-evaluator", help="a configured OpenAI-compatible evaluator asked for revised wording"
    )
    parser.add_argument("--template", default="structured-v4", help="the prompt template to revise")
    parser.add_argument(
        "--out", default=str(PROJECT_ROOT / "configs" / "refined"), help="where the new files go"
    )
    parser.add_argument("--json", action="store_true", help="print the fit as JSON on stdout")
    add_config_args(parser)
    args = parser.parse_args(argv)

    def body() -> int:
        config, _ = load_config(args)
        with read_store(args, config) as store:
            wanted = [e.strip() for e in args.episodes.split(",")] if args.episodes else None
            ids = wanted or [r.id for r in store.list(limit=10**6)]
            records = [store.require(i) for i in ids]
        fitted = refine_weights(samples(records), np.array(config.fusion.weights))
        template = None
        if args.meta_evaluator:
            spec = config.evaluator(args.meta_evaluator)
            if not isinstance(spec, OpenAIEvaluatorConfig):
                raise ConfigError(f"--meta-evaluator: {spec.name} is not a VLM (provider {spec.provider})")
            path = resolve_path(spec.templates.dir) / f"{args.template}.toml"
            if not path.is_file():
                raise ConfigError(f"--template: no prompt template {path}")
            template = asyncio.run(revise_wording(spec, tomllib.loads(path.read_text()), fitted))
        written = write_outputs(Path(args.out), fitted, time.strftime("%Y%m%d-%H%M%S"), template)
        fitted["written"] = [str(p) for p in written]
        if args.json:
            print(json.dumps(fitted))
            return EXIT_OK
        print(
            f"{fitted['samples']} executed steps from {fitted['episodes']} episodes: log-loss "
            f"{fitted['log_loss_current']} with weights {fitted['current_weights']} -> {fitted['log_loss_refined']} "
            f"with {fitted['weights']}; {len(fitted['mismatches'])} mismatches"
        )
        for path in written:
            print(f"wrote {path} (not active until you select it)")
        return EXIT_OK

    return run(prog, body)
