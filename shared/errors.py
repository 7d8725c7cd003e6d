"""The one error hierarchy of the project.

Every error a service raises on purpose is an ``AGError``; anything else is a bug. Errors that cross Zenoh are
sent as a ``reply_err`` carrying an ``ErrorReply`` (``code`` + ``message``) and are raised again on the caller's
side as ``RemoteError`` with the same code, so a caller can branch on ``code`` without parsing text.

    AGError
    ├── ConfigError            a config or scene file is wrong: names the file, the key and what was expected
    ├── MessageError           a payload that does not decode into the message type expected on its key
    ├── BusError               Zenoh transport problems
    │   ├── RequestTimeout     no reply before the request's deadline
    │   └── NoResponder        nobody serves the key (the service is not running)
    ├── RemoteError            the peer answered with an error (``code`` says which kind)
    ├── TaskError              unknown task, bad task definition
    ├── NotFoundError          a named thing (an episode, an image) that does not exist
    ├── StateError             an operation the object's state does not allow (no scene yet, closed, not started)
    ├── KinematicsError        no IK solution / joint limits
    ├── StaleStateError        a request names a state version the receiver does not hold
    ├── TokenError             a validation token that does not verify (forged, altered, replayed, stale)
    ├── SafetyError            the executor refuses a motion (workspace box, limits, abort)
    │   ├── MotionRefused      a segment refused before anything moved (the twin can be rolled back)
    │   └── StopFailed         a stop could not be delivered to the robot (the executor is faulted)
    ├── ProviderError          a VLM provider call failed (HTTP status, connection, deadline, malformed body)
    │   └── CacheMiss          replay mode: the response cache holds no answer for this request
    └── PolicyError            a VLA policy server gave no usable action (connection, deadline, server error
                               frame, NaN, wrong shape): the policy's step fails with the reason
"""

from __future__ import annotations


class AGError(Exception):
    """Base of every deliberate error. ``code`` is the stable machine-readable kind sent over Zenoh.

    ``exit_code`` is what an ``ag`` command exits with when the error stops it: 2 for bad input (a bad config or
    flag, an unknown task or episode: the user can fix the command), 1 for a run that failed.
    """

    code = "internal"
    exit_code = 1

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return self.message


class ConfigError(AGError):
    code = "bad_config"
    exit_code = 2


class MessageError(AGError):
    code = "bad_request"
    exit_code = 2


class BusError(AGError):
    code = "unavailable"


class RequestTimeout(BusError):
    code = "timeout"


class NoResponder(BusError):
    code = "unavailable"


class RemoteError(AGError):
    """The peer that served ``key`` replied with an error."""

    def __init__(self, key: str, code: str, message: str) -> None:
        super().__init__(f"{key}: {code}: {message}", code=code)
        self.key = key
        self.remote_message = message


class TaskError(AGError):
    code = "bad_task"
    exit_code = 2


class NotFoundError(AGError):
    code = "not_found"
    exit_code = 2


class StateError(AGError):
    """An operation the object's current state does not allow: a bug in the caller, or a request out of order."""

    code = "bad_state"


class KinematicsError(AGError):
    code = "unreachable"


class StaleStateError(AGError):
    code = "stale_version"


class TokenError(AGError):
    code = "bad_token"


class SafetyError(AGError):
    code = "unsafe"


class MotionRefused(SafetyError):
    """The executor refused a segment before anything moved (a limit, the workspace box, the robot's own checks):
    the robot is where it was, so the twin can return to the state before that segment."""

    code = "refused"


class StopFailed(SafetyError):
    """A stop could not be delivered (a broken link to the robot's driver, a driver that did not act on it)."""

    code = "stop_failed"


class ProviderError(AGError):
    """A model provider did not answer usably; ``code`` is ``provider_error`` or ``timeout`` (deadline passed)."""

    code = "provider_error"


class CacheMiss(ProviderError):
    code = "cache_miss"


class PolicyError(AGError):
    """A policy server (openpi websocket, OpenVLA ``POST /act``) gave no usable action chunk; ``code`` is
    ``policy_error`` or ``timeout``. The message names the policy, the server and what was wrong."""

    code = "policy_error"
