"""``[[evaluators]]``: one table per evaluator worker, a union discriminated by ``provider``.

    [[evaluators]]                      # the embedded oracle (privileged simulator state, not a VLM)
    name = "oracle"
    provider = "oracle"

    [[evaluators]]                      # any OpenAI-compatible Chat Completions endpoint
    name = "gemini"
    provider = "openai"
    base_url = "https://generativelanguage.googleapis.com/v1beta/openai/"
    model = "gemini-2.5-flash"
    api_key_env = "GEMINI_API_KEY"      # the key itself is never in a file, a log, a cache entry or a reply

Server differences are data (``quirks``), not code paths: GLM-4V's raw base64 images, servers without
``response_format`` (Hunyuan), models that want ``max_completion_tokens``. ``docs/vlm-apis.md`` lists what is known.
A quirk left out is the default and the client adapts it when the server refuses what it sends (``adapt.py``); a
quirk the table sets is kept whatever the server says.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import Discriminator, Field, Tag, field_validator, model_validator

from shared.config import ConfigModel

PROVIDERS = ("oracle", "openai")
NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]*$"
ENV_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*$"


class CriterionPerception(ConfigModel):
    """How much one criterion's noise grows per unit of each geometric factor of a view (each factor is 0..1)."""

    target_hidden: float = Field(
        ge=0, le=10, description="the stage target out of frame or occluded by other bodies or the arm"
    )
    out_of_frame: float = Field(ge=0, le=10, description="the candidate's endpoint outside the image")
    foreshortening: float = Field(
        ge=0, le=10, description="the candidate's path seen end-on (1 - projected / true length)"
    )
    hidden_path: float = Field(
        ge=0, le=10, description="the share of the candidate's path behind bodies or the arm"
    )
    short_path: float = Field(
        ge=0,
        le=10,
        description="the candidate's path drawn shorter than a reader needs (1 - drawn px / 48, in the view or its "
        "detail inset, whichever draws it longer)",
    )


class PerceptionModel(ConfigModel):
    """The oracle's model of seeing (``services/evaluator/perception.py``): every parameter is about a view's
    geometry; none names a variant or a prompt. Only active with ``noise > 0`` (the relation errors too)."""

    # Clearance is judged from the path and what is near it; task alignment from where the target is; efficiency
    # from the path's true length and direction (lost end-on); plausibility from the gripper's end pose. A path drawn
    # too short to read loses its length and direction as one seen end-on does: short_path is set equal to
    # foreshortening, criterion by criterion, from that meaning (issue 32, before any study with it).
    safety: CriterionPerception = Field(
        default_factory=lambda: CriterionPerception(
            target_hidden=0.5, out_of_frame=1.0, foreshortening=0.5, hidden_path=2.0, short_path=0.5
        )
    )
    alignment: CriterionPerception = Field(
        default_factory=lambda: CriterionPerception(
            target_hidden=2.0, out_of_frame=1.0, foreshortening=1.0, hidden_path=0.5, short_path=1.0
        )
    )
    efficiency: CriterionPerception = Field(
        default_factory=lambda: CriterionPerception(
            target_hidden=0.5, out_of_frame=1.0, foreshortening=2.0, hidden_path=0.5, short_path=2.0
        )
    )
    plausibility: CriterionPerception = Field(
        default_factory=lambda: CriterionPerception(
            target_hidden=0.5, out_of_frame=1.5, foreshortening=0.5, hidden_path=1.0, short_path=0.5
        )
    )
    confusion_px: float = Field(
        12.0,
        ge=0,
        le=200,
        description="candidates whose endpoints project this close (pixels) are partly seen as each other: "
        "scores mix by 0.5 exp(-gap / confusion_px); 0: never",
    )
    relation_error: float = Field(
        0.5,
        ge=0,
        le=1,
        description="probability that an align relation is read a quarter turn off in a view that shows the "
        "axes edge-on (scaled by 1 - their visibility)",
    )
    tilt_error_deg: float = Field(
        30.0,
        ge=0,
        le=90,
        description="noise (degrees) of a tilt relation read in a view that shows it edge-on",
    )


class OracleEvaluatorConfig(ConfigModel):
    """The embedded oracle: scores from privileged twin state, answering in the VLM response schema. Not a VLM."""

    name: str = Field(pattern=NAME_PATTERN, description="key chunk: ag/<cell>/evaluator/<name>/assess")
    provider: Literal["oracle"]
    seed: int = Field(0, description="seed of the perception-noise model")
    noise: float = Field(
        0.0, ge=0, le=5, description="perception noise (score points) of a perfectly clear view"
    )
    correlation_m: float = Field(
        0.02,
        ge=0,
        le=1,
        description="temperature-0 perception: the errors are a smooth random field over the scene (a candidate's "
        "endpoint, the TCP), correlating exp(-d^2 / (2 correlation_m^2)) between points d metres apart, so the same "
        "view of the same scene gets the same answer; 0: every question draws its errors fresh (no memory). 0.02: "
        "about one label height (20 px) in the wide views, chosen before any study (services/evaluator/README.md)",
    )
    fresh: float = Field(
        0.0,
        ge=0,
        le=1,
        description="share of the error variance drawn anew at every question, as sampling at temperature > 0 "
        "would (0: a deterministic answer; 1: as correlation_m = 0)",
    )
    perception: PerceptionModel = Field(
        default_factory=lambda: PerceptionModel(),
        description="how each view's geometry scales the noise of each criterion (services/evaluator/perception.py)",
    )
    latency_s: float = Field(
        0.0,
        ge=0,
        le=120,
        description="injected latency per call, to emulate a slow VLM: a call takes this long, the oracle's own "
        "computation included (longer only when that computation takes longer)",
    )
    timeout_s: float = Field(10.0, gt=0, description="fusion's deadline for one call to this evaluator")
    progress: Literal["cost_to_go", "straight"] = Field(
        "cost_to_go",
        description="what task alignment and efficiency measure progress by: cost_to_go, the length of the "
        "shortest free path of the tool (and what it holds) to the stage goal, over or around what is in the way "
        "(services/evaluator/costmap.py); straight: the straight-line approach funnel, blind to obstacles",
    )


class Quirks(ConfigModel):
    """What one OpenAI-compatible server accepts. The defaults are OpenAI's own API (and vLLM, SGLang).

    A quirk the config leaves out may be switched by the client when the server refuses what it sends
    (``services/evaluator/adapt.py``); one it sets (``model_fields_set``: written in the file or by ``--set``, even
    to its default value) is never switched. A table validated again from a full ``model_dump()`` sets every one."""

    image_format: Literal["data_url", "raw_base64"] = Field(
        "data_url",
        description="data_url: 'data:image/png;base64,...' (OpenAI and most servers); raw_base64: the bare "
        "base64 text (GLM-4V)",
    )
    image_detail: Literal["auto", "low", "high", "omit"] = Field(
        "high", description="image_url.detail; omit: leave the field out (servers that reject it)"
    )
    response_format: Literal["json_schema", "json_object", "none"] = Field(
        "json_schema",
        description="json_schema: strict schema in the nested json_schema.schema form; json_object: JSON mode "
        "only; none: no response_format at all (Hunyuan), the prompt alone asks for JSON",
    )
    schema_bounds: bool = Field(
        True,
        description="put minimum/maximum/minItems/maxItems in the schema (off for servers that reject them)",
    )
    max_tokens_field: Literal["max_tokens", "max_completion_tokens"] = Field(
        "max_tokens",
        description="the name of the completion-length parameter (OpenAI reasoning models: "
        "max_completion_tokens)",
    )
    system_role: bool = Field(
        True, description="send the instructions as a system message; off: prepend them to the user message"
    )
    send_temperature: bool = Field(True, description="off for models that refuse a temperature parameter")
    extra_body: dict[str, Any] = Field(
        default_factory=dict,
        description="extra top-level request fields, e.g. {thinking = {type = 'disabled'}} (no secrets here)",
    )


class PriceTable(ConfigModel):
    """USD per million tokens; cost per call = prompt_tokens * prompt + completion_tokens * completion."""

    prompt_usd_per_mtok: float = Field(ge=0, description="price of a million prompt (input) tokens")
    completion_usd_per_mtok: float = Field(ge=0, description="price of a million completion (output) tokens")

    def cost(self, prompt_tokens: int, completion_tokens: int) -> float:
        return (
            prompt_tokens * self.prompt_usd_per_mtok + completion_tokens * self.completion_usd_per_mtok
        ) / 1e6


class TokensPerCall(ConfigModel):
    """What one call costs in tokens, for estimates before a run (``ag vlm probe`` measures it)."""

    prompt: float = Field(ge=0, description="prompt (input) tokens per call")
    completion: float = Field(ge=0, description="completion (output) tokens per call")


class PromptTemplates(ConfigModel):
    """Which versioned template file (``<dir>/<version>.toml``) answers each prompt kind."""

    dir: str = Field("configs/prompts", description="template directory (relative to the project root)")
    structured: str = Field("structured-v4", pattern=NAME_PATTERN, description="four-criterion assessment")
    holistic: str = Field("holistic-v4", pattern=NAME_PATTERN, description="single holistic score (AG-SVT)")
    pivot: str = Field("pivot-v4", pattern=NAME_PATTERN, description="PIVOT-style selection of the best ids")
    completion: str = Field(
        "completion-v1",
        pattern=NAME_PATTERN,
        description="the completion check ([control] confirm_completion)",
    )


class OpenAIEvaluatorConfig(ConfigModel):
    """A VLM behind an OpenAI-compatible Chat Completions endpoint (OpenAI, Gemini, vLLM, SGLang, Ollama, ...)."""

    name: str = Field(pattern=NAME_PATTERN, description="key chunk: ag/<cell>/evaluator/<name>/assess")
    provider: Literal["openai"]
    base_url: str = Field(
        description="the API root that 'chat/completions' is appended to, e.g. https://api.openai.com/v1 or "
        "Gemini's https://generativelanguage.googleapis.com/v1beta/openai/"
    )
    model: str = Field(min_length=1, description="the model name the server expects")
    api_key_env: str | None = Field(
        None,
        pattern=ENV_PATTERN,
        description="environment variable holding the API key (sent as a Bearer token); unset: no key "
        "(local servers)",
    )
    temperature: float = Field(0.0, ge=0, le=2, description="sampling temperature")
    max_tokens: int = Field(1024, ge=16, le=65536, description="completion token limit of a first ask")
    max_tokens_retry: int = Field(
        4096, ge=16, le=131072, description="the limit of the one re-ask after a reply cut off at max_tokens"
    )
    timeout_s: float = Field(
        60.0,
        gt=0,
        description="fusion's deadline for one answer; the worker fits every retry and re-ask inside it",
    )
    call_timeout_s: float = Field(
        45.0,
        gt=0,
        description="total deadline of one HTTP call, body included (httpx's read timeout is "
        "only the gap between bytes)",
    )
    connect_timeout_s: float = Field(10.0, gt=0, description="TCP/TLS connect timeout of one HTTP call")
    max_retries: int = Field(
        2, ge=0, le=10, description="retries of a call on 408/409/429/5xx, connect errors and timeouts"
    )
    max_concurrency: int = Field(8, ge=1, le=256, description="HTTP calls this worker has in flight at once")
    requests_per_minute: int | None = Field(
        None,
        ge=1,
        le=1_000_000,
        description="client-side limit of HTTP attempts (retries included) in any 60 s (the provider's RPM); "
        "unset: none",
    )
    tokens_per_minute: int | None = Field(
        None,
        ge=1,
        le=1_000_000_000,
        description="client-side limit of prompt plus completion tokens in any 60 s (the provider's TPM; an attempt "
        "reserves an estimate until the server reports its usage); unset: none",
    )
    reask: bool = Field(True, description="re-ask once with the validation errors of an unusable answer")
    cache: Literal["off", "readwrite", "replay"] = Field(
        "readwrite",
        description="response cache: off; readwrite: answer from it and record new responses; replay: answer "
        "only from it and fail on a miss",
    )
    cache_dir: str = Field("var/vlm-cache", description="cache directory (relative to the project root)")
    templates: PromptTemplates = Field(default_factory=PromptTemplates)
    quirks: Quirks = Field(default_factory=Quirks)
    price: PriceTable | None = Field(None, description="optional price table for the cost of each call")
    tokens_per_call: TokensPerCall | None = Field(
        None,
        description="tokens one call costs, for ag bench tasks --estimate (ag vlm probe prints them); unset: the "
        "mean of the calls the response cache recorded for this model",
    )

    @field_validator("base_url")
    @classmethod
    def _url(cls, value: str) -> str:
        parts = urlsplit(value)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"{value!r} is not an http(s) URL like 'https://api.openai.com/v1'")
        if parts.query or parts.fragment:
            raise ValueError("base_url takes no query or fragment (keys go in api_key_env, never in URLs)")
        return value

    @model_validator(mode="after")
    def _limits(self) -> OpenAIEvaluatorConfig:
        if self.call_timeout_s > self.timeout_s:
            raise ValueError(
                f"call_timeout_s {self.call_timeout_s} exceeds timeout_s {self.timeout_s}: one call must fit "
                "in the answer's deadline"
            )
        if self.max_tokens_retry < self.max_tokens:
            raise ValueError("max_tokens_retry must be at least max_tokens")
        return self

    @property
    def chat_url(self) -> str:
        # Gemini's compatibility root ends in '/openai/' and a relative join would drop its last segment without
        # the slash; joining on a normalised slash gives the same URL with or without it.
        return self.base_url.rstrip("/") + "/chat/completions"


class _UnknownProvider(ConfigModel):
    """Stands in for a table whose ``provider`` is missing or unknown, so the error names ``evaluators.N.provider``
    (pydantic reports a bad discriminator at the list item, without the field)."""

    @model_validator(mode="before")
    @classmethod
    def _reject(cls, data: Any) -> Any:
        got = data.get("provider") if isinstance(data, dict) else None
        expected = " or ".join(repr(p) for p in PROVIDERS)
        if got is None:
            raise ValueError(f"missing: expected {expected}")
        raise ValueError(f"expected {expected}, got {got!r}")


def _provider_tag(value: Any) -> str:
    provider = value.get("provider") if isinstance(value, dict) else getattr(value, "provider", None)
    return provider if provider in PROVIDERS else "provider"


EvaluatorConfig = Annotated[
    Annotated[OracleEvaluatorConfig, Tag("oracle")]
    | Annotated[OpenAIEvaluatorConfig, Tag("openai")]
    | Annotated[_UnknownProvider, Tag("provider")],
    Discriminator(_provider_tag),
]
"""One ``[[evaluators]]`` table. Errors inside a table read ``evaluators.<i>.<provider>.<key>``."""
