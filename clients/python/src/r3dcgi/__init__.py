"""Python client of the r3dcgi daemon (``r3dcgi serve``): runs, their results, safety, and the
simulator's scene.

>>> import r3dcgi
>>> client = r3dcgi.Client("http://127.0.0.1:7878")          # token from R3DCGI_TOKEN
>>> run = client.start_run(r3dcgi.cartesian(32, 32), sampling_ratio=1.0, method="tv")
>>> run.wait(timeout=600).state
'succeeded'
>>> run.depth().shape
(64, 64)
"""

from ._client import DEFAULT_URL, RESULT_FILES, TOKEN_ENV, Client, Progress, Run
from ._errors import (
    AuthError,
    BusyError,
    ConflictError,
    FieldError,
    IdempotencyKeyReusedError,
    InterlockError,
    InvalidRequestError,
    LimitExceededError,
    NotFoundError,
    NotSimulatedError,
    ProblemError,
    ProtocolError,
    R3dcgiError,
    RunActiveError,
    RunFinishedError,
    RunNotFinishedError,
    ServerError,
    TransportError,
    UnavailableError,
    UnsafeLatchedError,
    WaitTimeout,
)
from ._request import (
    FINAL_STATES,
    METHODS,
    PATTERN_FAMILIES,
    RUN_REQUEST_FIELDS,
    RUN_STATES,
    RunRequest,
    cartesian,
    retina,
)
from ._sse import Event

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_URL",
    "FINAL_STATES",
    "METHODS",
    "PATTERN_FAMILIES",
    "RESULT_FILES",
    "RUN_REQUEST_FIELDS",
    "RUN_STATES",
    "TOKEN_ENV",
    "AuthError",
    "BusyError",
    "Client",
    "ConflictError",
    "Event",
    "FieldError",
    "IdempotencyKeyReusedError",
    "InterlockError",
    "InvalidRequestError",
    "LimitExceededError",
    "NotFoundError",
    "NotSimulatedError",
    "ProblemError",
    "Progress",
    "ProtocolError",
    "R3dcgiError",
    "Run",
    "RunActiveError",
    "RunFinishedError",
    "RunNotFinishedError",
    "RunRequest",
    "ServerError",
    "TransportError",
    "UnavailableError",
    "UnsafeLatchedError",
    "WaitTimeout",
    "cartesian",
    "retina",
]
