"""Every problem answer raises the exception of its kind, carrying the whole problem."""

from __future__ import annotations

from pathlib import Path

import pytest

import r3dcgi
from conftest import RUN_DEADLINE_S, Daemon, start_daemon, stop_daemon, wait_until_running

SMALL = r3dcgi.cartesian(16, 16)
PREFIX = "urn:r3dcgi:problem:"


def test_wrong_token_is_auth_error(daemon: Daemon) -> None:
    with daemon.client(token="not-the-token-0123456789-X") as c:
        with pytest.raises(r3dcgi.AuthError) as e:
            c.runs()
    err = e.value
    assert isinstance(err, r3dcgi.ProblemError) and isinstance(err, r3dcgi.R3dcgiError)
    assert err.status == 401
    assert err.type == PREFIX + "unauthorized"
    assert err.kind == "unauthorized"
    assert err.title and err.detail
    assert "401 unauthorized" in str(err)


def test_invalid_fields_are_named(client: r3dcgi.Client) -> None:
    with pytest.raises(r3dcgi.InvalidRequestError) as e:
        client.start_run(r3dcgi.cartesian(0, 16), pulses_per_pattern=0)
    err = e.value
    assert err.status == 422 and err.kind == "invalid-request"
    fields = {f.field for f in err.errors}
    assert "layout.cols" in fields and "pulses_per_pattern" in fields, err.errors
    assert all(f.message for f in err.errors)
    assert "layout.cols" in str(err)


def test_a_bound_of_the_config_is_an_invalid_field(client: r3dcgi.Client) -> None:
    # The fixture's config allows at most 1000 pulses per pattern.
    with pytest.raises(r3dcgi.InvalidRequestError) as e:
        client.start_run(SMALL, pulses_per_pattern=1001)
    assert [f.field for f in e.value.errors] == ["pulses_per_pattern"]


def test_limit_exceeded(client: r3dcgi.Client) -> None:
    # 256 cells x 1000 patterns per cell is more than the fixture's 200000 patterns per run.
    with pytest.raises(r3dcgi.LimitExceededError) as e:
        client.start_run(SMALL, sampling_ratio=1000.0)
    err = e.value
    assert err.status == 422 and err.kind == "limit-exceeded"
    assert err.limit == "limits.max_patterns_per_run"
    assert err.requested == 256_000 and err.allowed == 200_000


def test_not_found_and_bad_ids(client: r3dcgi.Client) -> None:
    with pytest.raises(r3dcgi.NotFoundError) as e:
        client.run("r-20000101T000000Z-000000")
    assert e.value.status == 404 and e.value.kind == "run-not-found"
    with pytest.raises(r3dcgi.InvalidRequestError) as bad:
        client.run("../../etc/passwd")
    assert bad.value.status == 400 and bad.value.kind == "invalid-run-id"
    run = client.start_run(SMALL, sampling_ratio=0.5).wait(timeout=RUN_DEADLINE_S, progress=False)
    with pytest.raises(r3dcgi.NotFoundError) as missing:
        run.slice(99)
    assert missing.value.kind == "result-not-found"
    with pytest.raises(r3dcgi.NotFoundError):
        run.file("secrets.txt")


def test_run_state_conflicts(slow_client: r3dcgi.Client) -> None:
    long = slow_client.start_run(r3dcgi.cartesian(8, 8), sampling_ratio=50.0, pulses_per_pattern=10)
    with pytest.raises(r3dcgi.BusyError) as busy:
        slow_client.start_run(r3dcgi.cartesian(8, 8))
    assert busy.value.status == 409 and busy.value.active_run == long.id
    with pytest.raises(r3dcgi.RunActiveError):
        long.delete()
    with pytest.raises(r3dcgi.RunNotFinishedError) as unfinished:
        long.depth()
    assert unfinished.value.kind == "run-not-finished"
    assert long.cancel().state in ("cancelled", "running", "queued")
    assert long.wait(timeout=RUN_DEADLINE_S, progress=False).state == "cancelled"
    assert 0 <= long.progress.done < long.progress.total
    with pytest.raises(r3dcgi.RunFinishedError) as finished:
        long.cancel()
    assert finished.value.state == "cancelled"
    # What was measured before the cancel is kept and readable.
    assert long.histograms().shape[0] == long.progress.done


def test_safety_stop_ends_the_active_run(slow_client: r3dcgi.Client) -> None:
    run = slow_client.start_run(r3dcgi.cartesian(8, 8), sampling_ratio=50.0, pulses_per_pattern=10)
    wait_until_running(run)
    report = slow_client.safety_stop()
    assert report["laser_disarmed"] is True
    assert report["stopped_run"] == run.id
    # The daemon records a safety-stopped run as failed.
    assert run.wait(timeout=RUN_DEADLINE_S, progress=False).state == "failed"
    assert slow_client.ready()["ready"] is True


def test_unsafe_latch_refuses_runs_until_acknowledged(tmp_path: Path) -> None:
    # A latch file the daemon cannot read latches it unsafe at start (it cannot know the laser
    # was confirmed disarmed), which is the state a failed make-safe leaves.
    d = start_daemon(tmp_path, "fast", {"safety-latch.json": b"{not json"})
    try:
        with d.client() as c:
            ready = c.ready()  # 503 with the document: returned, not raised
            assert ready["ready"] is False and ready["safety"]["ok"] is False
            with pytest.raises(r3dcgi.UnsafeLatchedError) as e:
                c.start_run(SMALL)
            assert e.value.status == 409 and e.value.kind == "unsafe-latched"
            assert isinstance(e.value, r3dcgi.ConflictError)
            ack = c.safety_acknowledge()
            assert ack["laser_disarmed"] is True
            assert ack["cleared"]["source"] == "unreadable-latch-file"
            assert c.ready()["ready"] is True
            run = c.start_run(SMALL, sampling_ratio=0.5).wait(
                timeout=RUN_DEADLINE_S, progress=False
            )
            assert run.state == "succeeded"
    finally:
        stop_daemon(d)


def test_unreachable_daemon_is_transport_error() -> None:
    from conftest import free_port

    with r3dcgi.Client(f"http://127.0.0.1:{free_port()}", token="x", timeout=2.0) as c:
        with pytest.raises(r3dcgi.TransportError):
            c.health()


def test_wait_has_a_deadline(slow_client: r3dcgi.Client) -> None:
    run = slow_client.start_run(r3dcgi.cartesian(8, 8), sampling_ratio=50.0, pulses_per_pattern=10)
    with pytest.raises(r3dcgi.WaitTimeout) as e:
        run.wait(timeout=0.5, progress=False)
    assert isinstance(e.value, TimeoutError)
    assert run.id in str(e.value)
    run.cancel()
