"""The event stream of a run: order, end, and resuming after a dropped connection."""

from __future__ import annotations

import re

import pytest

import r3dcgi
from conftest import RUN_DEADLINE_S, CuttingProxy, Daemon

SLOW = r3dcgi.cartesian(8, 8)


def test_events_from_snapshot_to_final_state(slow_client: r3dcgi.Client) -> None:
    run = slow_client.start_run(SLOW, sampling_ratio=4.0, pulses_per_pattern=10)
    events = list(run.events(timeout=RUN_DEADLINE_S))
    assert events[0].event == "snapshot"
    assert events[0].data["id"] == run.id
    assert events[-1].event == "state" and events[-1].state == "succeeded"
    ids = [int(e.id) for e in events if e.id is not None]
    assert ids == sorted(set(ids)), "ids strictly increase"
    progress = [e.data["done"] for e in events if e.event == "progress"]
    assert progress, "a run of seconds reports progress"
    assert progress == sorted(progress)
    assert progress[-1] <= 4 * 64
    assert run.refresh().state == "succeeded"


def test_events_of_an_ended_run_are_one_snapshot(client: r3dcgi.Client) -> None:
    run = client.start_run(r3dcgi.cartesian(8, 8), sampling_ratio=0.5)
    run.wait(timeout=RUN_DEADLINE_S, progress=False)
    events = list(run.events(timeout=RUN_DEADLINE_S))
    assert [e.event for e in events] == ["snapshot"]
    assert events[0].state == "succeeded"


def test_events_resume_after_a_dropped_connection(
    slow_daemon: Daemon, slow_client: r3dcgi.Client
) -> None:
    port = int(slow_daemon.url.rsplit(":", 1)[1])
    proxy = CuttingProxy(port, cut_after=3)
    try:
        with slow_daemon.client() as direct, r3dcgi.Client(proxy.url, token=slow_daemon.token) as c:
            run = direct.start_run(SLOW, sampling_ratio=4.0, pulses_per_pattern=10)
            events = list(c.events(run.id, timeout=RUN_DEADLINE_S))
    finally:
        proxy.close()
    assert len(proxy.requests) >= 2, "the proxy cut the first stream, so the client came back"
    first, second = proxy.requests[0].decode(), proxy.requests[1].decode()
    assert "last-event-id" not in first.lower()
    resumed_after = re.search(r"(?im)^last-event-id:\s*(\S+)", second)
    assert resumed_after is not None, second
    # The client resumed after the last event it got before the cut: the third one.
    assert resumed_after.group(1) == events[2].id
    # Nothing lost, nothing twice: after the snapshot, the ids follow on one by one.
    ids = [int(e.id) for e in events if e.id is not None]
    assert ids == list(range(ids[0], ids[0] + len(ids)))
    assert events[0].event == "snapshot"
    assert sum(e.event == "snapshot" for e in events) == 1
    assert events[-1].event == "state" and events[-1].state == "succeeded"


def test_events_give_up_after_repeated_failures() -> None:
    from conftest import free_port

    with r3dcgi.Client(f"http://127.0.0.1:{free_port()}", token="x", timeout=1.0) as c:
        with pytest.raises(r3dcgi.TransportError, match="broke"):
            list(c.events("r-20000101T000000Z-000000", max_reconnects=2))


def test_events_of_an_unknown_run_raise(client: r3dcgi.Client) -> None:
    with pytest.raises(r3dcgi.NotFoundError):
        list(client.events("r-20000101T000000Z-000000"))


def test_events_have_a_deadline(slow_client: r3dcgi.Client) -> None:
    run = slow_client.start_run(SLOW, sampling_ratio=50.0, pulses_per_pattern=10)
    with pytest.raises(r3dcgi.WaitTimeout):
        for _ in run.events(timeout=1.0):
            pass
    run.cancel()
