"""The exceptions the client raises.

Every ``application/problem+json`` answer of the daemon (RFC 9457) becomes a
:class:`ProblemError`, or the subclass of its kind, so a script can catch what it can act on
(``except BusyError``) and still see everything the daemon said (``err.detail``,
``err.errors``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: The daemon's problem types are ``urn:r3dcgi:problem:<kind>``.
PROBLEM_TYPE_PREFIX = "urn:r3dcgi:problem:"


class R3dcgiError(Exception):
    """Base of every error this package raises."""


class TransportError(R3dcgiError):
    """The daemon could not be reached, or the connection broke before an answer."""


class WaitTimeout(R3dcgiError, TimeoutError):
    """A wait reached its deadline before what it waited for happened."""


class ProtocolError(R3dcgiError):
    """The daemon answered something this client cannot read (not the documented shape)."""


@dataclass(frozen=True)
class FieldError:
    """One invalid field of a request, as the daemon names it."""

    field: str
    """The field, as a path into the body (``layout.rings``, ``pulses_per_pattern``)."""
    message: str
    """What is wrong with it."""


class ProblemError(R3dcgiError):
    """An error answer of the daemon: the problem document's members as attributes."""

    def __init__(self, problem: Mapping[str, Any], *, method: str = "", url: str = "") -> None:
        self.problem: dict[str, Any] = dict(problem)
        self.type: str = str(problem.get("type", "about:blank"))
        self.title: str = str(problem.get("title", ""))
        status = problem.get("status")
        self.status: int = status if isinstance(status, int) else 0
        self.detail: str = str(problem.get("detail", ""))
        self.instance: str | None = _optional_str(problem.get("instance"))
        self.errors: list[FieldError] = [
            FieldError(str(e.get("field", "")), str(e.get("message", "")))
            for e in (problem.get("errors") or [])
            if isinstance(e, Mapping)
        ]
        self.method = method
        self.url = url
        super().__init__(self._message())

    @property
    def kind(self) -> str:
        """The short name of the problem type (``instrument-busy``), or the whole type."""
        if self.type.startswith(PROBLEM_TYPE_PREFIX):
            return self.type[len(PROBLEM_TYPE_PREFIX) :]
        return self.type

    def _message(self) -> str:
        where = f" ({self.method} {self.url})" if self.method else ""
        text = f"{self.status} {self.kind}: {self.detail or self.title}{where}"
        for e in self.errors:
            text += f"\n  {e.field}: {e.message}"
        return text


class AuthError(ProblemError):
    """401 ``unauthorized``: no token, or one the daemon does not know."""


class InvalidRequestError(ProblemError):
    """The request itself is wrong: 422 ``invalid-request`` (see :attr:`errors`), or a 400
    (``malformed-body``, ``invalid-query``, ``invalid-run-id``, ``invalid-idempotency-key``)."""


class IdempotencyKeyReusedError(InvalidRequestError):
    """422 ``idempotency-key-reused``: the key was used before with a different request."""


class LimitExceededError(ProblemError):
    """422 ``limit-exceeded``: the run would exceed one of the daemon's ``[limits]``."""

    def __init__(self, problem: Mapping[str, Any], *, method: str = "", url: str = "") -> None:
        super().__init__(problem, method=method, url=url)
        self.limit: str | None = _optional_str(problem.get("limit"))
        self.requested: int | None = _optional_int(problem.get("requested"))
        self.allowed: int | None = _optional_int(problem.get("allowed"))


class NotFoundError(ProblemError):
    """404: no such path, run, result or calibration."""


class ConflictError(ProblemError):
    """409: the request is fine but the daemon's state does not allow it now."""

    def __init__(self, problem: Mapping[str, Any], *, method: str = "", url: str = "") -> None:
        super().__init__(problem, method=method, url=url)
        self.state: str | None = _optional_str(problem.get("state"))


class BusyError(ConflictError):
    """409 ``instrument-busy``: another run (:attr:`active_run`) or a calibration holds the rig."""

    def __init__(self, problem: Mapping[str, Any], *, method: str = "", url: str = "") -> None:
        super().__init__(problem, method=method, url=url)
        self.active_run: str | None = _optional_str(problem.get("active_run"))


class UnsafeLatchedError(ConflictError):
    """409 ``unsafe-latched``: a make-safe could not confirm the laser disarmed; runs are refused
    until an operator checks the rig and calls :meth:`Client.safety_acknowledge`."""


class InterlockError(ConflictError):
    """409 ``interlock``: the interlock does not permit emission."""


class RunNotFinishedError(ConflictError):
    """409 ``run-not-finished``: the results of a run that has not ended yet."""


class RunFinishedError(ConflictError):
    """409 ``run-finished``: cancelling a run that has already ended."""


class RunActiveError(ConflictError):
    """409 ``run-active``: deleting a run that is still queued or running."""


class NotSimulatedError(ConflictError):
    """409 ``not-simulated``: a simulator call on a daemon that drives a real rig."""


class UnavailableError(ProblemError):
    """503: the device backend is unavailable, or the daemon is shutting down."""


class ServerError(ProblemError):
    """5xx other than 503: storage, internal, calibration failures."""


_BY_KIND: dict[str, type[ProblemError]] = {
    "unauthorized": AuthError,
    "invalid-request": InvalidRequestError,
    "malformed-body": InvalidRequestError,
    "invalid-query": InvalidRequestError,
    "invalid-run-id": InvalidRequestError,
    "invalid-calibration-id": InvalidRequestError,
    "invalid-idempotency-key": InvalidRequestError,
    "idempotency-key-reused": IdempotencyKeyReusedError,
    "limit-exceeded": LimitExceededError,
    "not-found": NotFoundError,
    "run-not-found": NotFoundError,
    "result-not-found": NotFoundError,
    "calibration-not-found": NotFoundError,
    "instrument-busy": BusyError,
    "unsafe-latched": UnsafeLatchedError,
    "interlock": InterlockError,
    "run-not-finished": RunNotFinishedError,
    "run-finished": RunFinishedError,
    "run-active": RunActiveError,
    "not-simulated": NotSimulatedError,
    "device-unavailable": UnavailableError,
    "shutting-down": UnavailableError,
}


def problem_error(problem: Mapping[str, Any], *, method: str = "", url: str = "") -> ProblemError:
    """The exception for a problem document: by its kind, else by its status class."""
    kind = str(problem.get("type", ""))
    if kind.startswith(PROBLEM_TYPE_PREFIX):
        kind = kind[len(PROBLEM_TYPE_PREFIX) :]
    cls = _BY_KIND.get(kind)
    if cls is None:
        # A kind newer than this client still lands in the family its status names.
        status = problem.get("status")
        cls = _by_status(status if isinstance(status, int) else 0)
    return cls(problem, method=method, url=url)


def _by_status(status: int) -> type[ProblemError]:
    if status in (400, 422):
        return InvalidRequestError
    family: dict[int, type[ProblemError]] = {
        401: AuthError,
        404: NotFoundError,
        409: ConflictError,
        503: UnavailableError,
    }
    if status in family:
        return family[status]
    return ServerError if status >= 500 else ProblemError


def _optional_str(value: Any) -> str | None:
    return None if value is None else str(value)


def _optional_int(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None
