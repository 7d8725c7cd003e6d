"""Key expressions and the contract table: which message types travel on which key.

Layout (one cell = one robot work cell)::

    ag/<cell>/<service>/<instance>/<verb>      queryables (request/reply) and publications
    ag/<cell>/alive/<service>/<instance>       liveliness tokens: which instances exist
    ag/<cell>/episode/<episode_id>/event       episode events published by control

Every service instance also serves ``health``. Evaluators use their configured name as the instance
(``ag/c0/evaluator/oracle/assess``) so that one ``get`` on ``ag/c0/evaluator/*/assess`` fans out to all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from shared import messages as m
from shared.codec import Message

Req = TypeVar("Req", bound=Message)
Rep = TypeVar("Rep", bound=Message)

SERVICES = ("twin", "render", "evaluator", "fusion", "executor", "control", "perception")


def _check_chunk(what: str, value: str) -> str:
    if not value or any(c in value for c in "/*$?#") or value != value.strip():
        raise ValueError(f"{what} {value!r} is not a valid key chunk (no '/', '*', '$', '?', '#' or spaces)")
    return value


@dataclass(frozen=True)
class Endpoint(Generic[Req, Rep]):
    """A request/reply verb of a service: ``ag/<cell>/<service>/<instance>/<verb>``."""

    service: str
    verb: str
    request: type[Req]
    reply: type[Rep]

    def key(self, cell: str, instance: str) -> str:
        return (
            f"ag/{_check_chunk('cell', cell)}/{self.service}/{_check_chunk('instance', instance)}/{self.verb}"
        )

    def any_instance(self, cell: str) -> str:
        return f"ag/{_check_chunk('cell', cell)}/{self.service}/*/{self.verb}"


@dataclass(frozen=True)
class Topic(Generic[Req]):
    """A publication: ``ag/<cell>/<service>/<instance>/<verb>`` carrying one message type."""

    service: str
    verb: str
    message: type[Req]

    def key(self, cell: str, instance: str) -> str:
        return (
            f"ag/{_check_chunk('cell', cell)}/{self.service}/{_check_chunk('instance', instance)}/{self.verb}"
        )


def alive_key(cell: str, service: str, instance: str) -> str:
    return f"ag/{_check_chunk('cell', cell)}/alive/{service}/{_check_chunk('instance', instance)}"


def alive_pattern(cell: str, service: str | None = None) -> str:
    return f"ag/{_check_chunk('cell', cell)}/alive/{service or '*'}/*"


def parse_alive_key(key: str) -> tuple[str, str]:
    """``ag/c0/alive/render/w1`` -> ``("render", "w1")``."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != "ag" or parts[2] != "alive":
        raise ValueError(f"not a liveliness key: {key!r}")
    return parts[3], parts[4]


def instance_of(key: str) -> str:
    """The instance chunk of a service key (``ag/c0/evaluator/gpt/assess`` -> ``gpt``)."""
    return key.split("/")[3]


def episode_event_key(cell: str, episode_id: str) -> str:
    return f"ag/{_check_chunk('cell', cell)}/episode/{_check_chunk('episode id', episode_id)}/event"


def health(service: str) -> Endpoint[m.HealthRequest, m.HealthReply]:
    return Endpoint(service, "health", m.HealthRequest, m.HealthReply)


# twin
TWIN_RESET = Endpoint("twin", "reset", m.ResetRequest, m.ResetReply)
TWIN_FILTER = Endpoint("twin", "filter", m.FilterRequest, m.FilterReply)
TWIN_VALIDATE = Endpoint("twin", "validate", m.ValidateRequest, m.ValidateReply)
TWIN_SCENE = Endpoint("twin", "scene", m.SceneRequest, m.SceneReply)
TWIN_ROLLBACK = Endpoint("twin", "rollback", m.RollbackRequest, m.RollbackReply)
TWIN_STATE = Topic("twin", "state", m.TwinState)
# Re-registration from observed poses, between steps only (control asks; never during a filter or a validation).
TWIN_RESYNC = Endpoint("twin", "resync", m.ResyncRequest, m.ResyncReply)
# render
RENDER_VIEWS = Endpoint("render", "views", m.RenderRequest, m.RenderReply)
# evaluators
EVAL_ASSESS = Endpoint("evaluator", "assess", m.AssessRequest, m.AssessReply)
# fusion
FUSION_DECIDE = Endpoint("fusion", "decide", m.DecideRequest, m.DecideReply)
# The completion check after a completion signal ([control] confirm_completion): fresh views, one question.
FUSION_CONFIRM = Endpoint("fusion", "confirm", m.ConfirmRequest, m.ConfirmReply)
# executor
EXEC_BEGIN = Endpoint("executor", "begin", m.BeginRequest, m.BeginReply)
EXEC_EXECUTE = Endpoint("executor", "execute", m.ExecuteRequest, m.ExecuteReply)
EXEC_ABORT = Endpoint("executor", "abort", m.AbortRequest, m.AbortReply)
EXEC_RESET = Endpoint("executor", "reset", m.ExecutorResetRequest, m.ExecutorResetReply)
EXEC_SYNC = Endpoint("executor", "sync", m.SyncRequest, m.SyncReply)
# The simulated world's truth (sim backend only): what the ``sim`` perception source sees, with its own noise.
EXEC_WORLD = Topic("executor", "world", m.WorldState)
# perception: one instance per source (``ag/<cell>/perception/<source>/poses``)
PERCEPTION_POSES = Topic("perception", "poses", m.PerceptionFrame)
# Re-registration asks every source for frames of the world at rest (``ag/<cell>/perception/*/capture``, fanned out).
PERCEPTION_CAPTURE = Endpoint("perception", "capture", m.CaptureRequest, m.CaptureReply)


def perception_pattern(cell: str) -> str:
    """Every perception source's poses: what the twin subscribes to."""
    return f"ag/{_check_chunk('cell', cell)}/perception/*/poses"
