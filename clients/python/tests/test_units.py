"""Parts that need no daemon: the SSE reader, the problem mapping, the package's typing."""

from __future__ import annotations

import importlib.resources
import subprocess
import sys

import pytest

import r3dcgi
from r3dcgi._errors import problem_error
from r3dcgi._sse import parse_events


def test_sse_reader_dispatches_at_blank_lines() -> None:
    lines = [
        ": keep-alive",
        "",
        "event: progress",
        "id: 7",
        'data: {"done": 3,',
        'data:  "total": 9}',
        "",
        "data: not json",
        "",
        "event: state",
        'data: {"state": "succeeded"}',
        # cut off here: no blank line, so this half event is not yielded
    ]
    events = list(parse_events(lines))
    assert [(e.event, e.id) for e in events] == [("progress", "7"), ("message", None)]
    assert events[0].data == {"done": 3, "total": 9}
    assert events[1].data == "not json"
    assert events[0].state is None


def test_problem_kinds_map_to_their_classes() -> None:
    def err(kind: str, status: int, **more: object) -> r3dcgi.ProblemError:
        return problem_error(
            {
                "type": f"urn:r3dcgi:problem:{kind}",
                "title": "t",
                "status": status,
                "detail": "d",
                **more,
            }
        )

    assert type(err("instrument-busy", 409, active_run="r-1")) is r3dcgi.BusyError
    assert err("instrument-busy", 409, active_run="r-1").active_run == "r-1"  # type: ignore[attr-defined]
    assert type(err("unsafe-latched", 409)) is r3dcgi.UnsafeLatchedError
    assert type(err("limit-exceeded", 422)) is r3dcgi.LimitExceededError
    assert type(err("run-not-found", 404)) is r3dcgi.NotFoundError
    assert type(err("unauthorized", 401)) is r3dcgi.AuthError
    assert type(err("invalid-request", 422)) is r3dcgi.InvalidRequestError
    # A kind newer than the client lands in the family of its status.
    assert type(err("run-melted", 409)) is r3dcgi.ConflictError
    assert type(err("insufficient-storage", 507)) is r3dcgi.ServerError
    assert type(err("whatever", 400)) is r3dcgi.InvalidRequestError
    e = err("invalid-request", 422, errors=[{"field": "bins", "message": "too many"}])
    assert e.errors == [r3dcgi.FieldError("bins", "too many")]
    assert "bins: too many" in str(e)


def test_the_package_is_typed() -> None:
    assert importlib.resources.files("r3dcgi").joinpath("py.typed").is_file()


def test_mypy_strict_passes() -> None:
    pytest.importorskip("mypy")
    # As a package (-p), so mypy checks it where it is installed, the way a user's mypy sees it.
    done = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--ignore-missing-imports", "-p", "r3dcgi"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
