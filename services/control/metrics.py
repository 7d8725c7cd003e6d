"""Prometheus metrics of the control service (``GET /metrics``): episodes, steps, stage latencies, VLM use.

Each control service has its own registry (not the process-global one), so tests and several instances in one
process never share counters.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

from services.control.records import StepRecord

LATENCY_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0)
STAGES = {"filter": "filter_ms", "decide": "decide_ms", "validate": "validate_ms", "execute": "execute_ms"}


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.episodes = Counter(
            "ag_episodes", "Episodes that ended, by status", ["status"], registry=self.registry
        )
        self.started = Counter("ag_episodes_started", "Episodes started", registry=self.registry)
        self.steps = Counter(
            "ag_steps", "Planning steps, by what they led to", ["outcome"], registry=self.registry
        )
        self.step_seconds = Histogram(
            "ag_step_seconds",
            "Wall time of one planning step",
            registry=self.registry,
            buckets=LATENCY_BUCKETS,
        )
        self.stage_seconds = Histogram(
            "ag_stage_seconds",
            "Wall time of each stage of a step",
            ["stage"],
            registry=self.registry,
            buckets=LATENCY_BUCKETS,
        )
        self.vlm_calls = Counter("ag_vlm_calls", "Evaluator calls", ["evaluator"], registry=self.registry)
        self.vlm_tokens = Counter(
            "ag_vlm_tokens", "Evaluator tokens", ["evaluator", "kind"], registry=self.registry
        )
        self.vlm_cost = Counter(
            "ag_vlm_cost_usd", "Evaluator cost in USD", ["evaluator"], registry=self.registry
        )
        self.evaluator_failures = Counter(
            "ag_evaluator_failures", "Evaluators left out of a step", ["evaluator"], registry=self.registry
        )

    def record_step(self, step: StepRecord) -> None:
        kind = step.outcome.split(" ")[0] if step.outcome else "unknown"
        self.steps.labels(outcome=kind).inc()
        self.step_seconds.observe(step.timings_ms.get("total_ms", 0.0) / 1000)
        for stage, key in STAGES.items():
            if key in step.timings_ms:
                self.stage_seconds.labels(stage=stage).observe(step.timings_ms[key] / 1000)
        for outcome in step.evaluators:
            name = str(outcome.get("evaluator"))
            self.vlm_calls.labels(evaluator=name).inc(int(outcome.get("calls", 0)))
            self.vlm_tokens.labels(evaluator=name, kind="prompt").inc(int(outcome.get("prompt_tokens", 0)))
            self.vlm_tokens.labels(evaluator=name, kind="completion").inc(
                int(outcome.get("completion_tokens", 0))
            )
            self.vlm_cost.labels(evaluator=name).inc(float(outcome.get("cost_usd", 0.0)))
            if not outcome.get("ok", True):
                self.evaluator_failures.labels(evaluator=name).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
