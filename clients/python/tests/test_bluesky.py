"""The ophyd-async detector in a real RunEngine against a real daemon."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("ophyd_async")
pytest.importorskip("bluesky")

from bluesky import RunEngine  # noqa: E402
from bluesky.plans import count  # noqa: E402
from bluesky.utils import FailedStatus, RunEngineInterrupted  # noqa: E402
from ophyd_async.core import NotConnectedError, init_devices  # noqa: E402

import r3dcgi  # noqa: E402
from conftest import Daemon, free_port, start_daemon, stop_daemon, wait_until_running  # noqa: E402
from r3dcgi.bluesky import MAX_SLICES, NotReadyError, R3dcgiDetector  # noqa: E402


@pytest.fixture
def RE() -> Iterator[RunEngine]:
    engine = RunEngine(call_returns_result=True)
    yield engine
    if engine.state != "idle":
        engine.halt()


def collect(RE: RunEngine) -> dict[str, list[dict[str, Any]]]:
    docs: dict[str, list[dict[str, Any]]] = {}
    RE.subscribe(lambda name, doc: docs.setdefault(name, []).append(doc))
    return docs


def test_count_runs_three_acquisitions(
    RE: RunEngine, daemon: Daemon, client: r3dcgi.Client
) -> None:
    with init_devices():
        det = R3dcgiDetector(
            daemon.url,
            token=daemon.token,
            layout={"kind": "cartesian", "cols": 16, "rows": 16},
            sampling_ratio=1.0,
            method="dgi",
        )
    assert det.name == "det"
    docs = collect(RE)
    before = {r.id for r in client.runs()}
    RE(count([det], num=3))

    runs = [r for r in client.runs() if r.id not in before]
    assert len(runs) == 3 and all(r.state == "succeeded" for r in runs)
    assert all(r.request["method"] == "dgi" for r in runs)
    events = docs["event"]
    assert len(events) == 3
    assert {e["data"]["det-run_id"] for e in events} == {r.id for r in runs}

    keys = docs["descriptor"][0]["data_keys"]
    assert keys["det-depth_image"]["shape"] == [64, 64]
    assert keys["det-depth_image"]["units"] == "m"
    assert keys["det-slice_depth"]["shape"] == [MAX_SLICES]
    assert keys["det-slice_depth"]["units"] == "m"
    assert keys["det-slice_snr"]["units"] == "dB"
    assert keys["det-acquisition_time"]["units"] == "s"
    config = docs["descriptor"][0]["configuration"]["det"]["data"]
    assert config["det-sampling_ratio"] == 1.0 and config["det-method"] == "dgi"

    data = events[-1]["data"]
    last = client.run(data["det-run_id"])
    summary = last.summary
    assert summary is not None
    n = data["det-slices"]
    assert n == sum(not s["empty"] for s in summary["slices"]) and n > 0
    depth = np.asarray(data["det-slice_depth"])
    assert np.allclose(depth[:n], [s["depth_m"] for s in summary["slices"] if not s["empty"]])
    assert np.isnan(depth[n:]).all()
    assert np.array_equal(np.asarray(data["det-depth_image"]), last.depth())
    assert data["det-patterns"] == 256


def test_configuration_signals_change_the_run(
    RE: RunEngine, daemon: Daemon, client: r3dcgi.Client
) -> None:
    with init_devices():
        det = R3dcgiDetector(
            daemon.url, token=daemon.token, layout={"kind": "cartesian", "cols": 8, "rows": 8}
        )

    def plan() -> Any:
        from bluesky import plan_stubs as bps

        yield from bps.mv(det.sampling_ratio, 2.0, det.method, "tv", det.pulses_per_pattern, 3)
        yield from count([det], num=1)

    RE(plan())
    run = client.runs(limit=1)[0]
    assert run.request["sampling_ratio"] == 2.0
    assert run.request["method"] == "tv"
    assert run.request["pulses_per_pattern"] == 3
    assert run.progress.total == 128


def test_connect_fails_on_a_wrong_token(daemon: Daemon) -> None:
    with pytest.raises(NotConnectedError):
        with init_devices():
            det = R3dcgiDetector(daemon.url, token="wrong-token-0123456789-X")  # noqa: F841


def test_connect_fails_without_a_daemon() -> None:
    with pytest.raises(NotConnectedError):
        with init_devices(timeout=3.0):
            det = R3dcgiDetector(f"http://127.0.0.1:{free_port()}", token="x")  # noqa: F841


def test_pause_cancels_the_run_and_resume_acquires_again(
    RE: RunEngine, slow_daemon: Daemon, slow_client: r3dcgi.Client
) -> None:
    with init_devices():
        det = R3dcgiDetector(
            slow_daemon.url,
            token=slow_daemon.token,
            layout={"kind": "cartesian", "cols": 8, "rows": 8},
            sampling_ratio=6.0,
            pulses_per_pattern=10,
        )
    docs = collect(RE)
    pauser = threading.Thread(target=_pause_when_running, args=(RE, slow_client))
    pauser.start()
    with pytest.raises(RunEngineInterrupted):
        RE(count([det], num=1))
    pauser.join(timeout=60)
    assert RE.state == "paused"
    interrupted = slow_client.runs(limit=1)[0].wait(timeout=60, progress=False)
    assert interrupted.state == "cancelled"
    assert slow_client.ready()["ready"] is True
    # Resuming repeats the acquisition from the checkpoint.
    RE.resume()
    assert RE.state == "idle"
    assert len(docs["event"]) == 1
    done = slow_client.runs(limit=1)[0]
    assert done.id != interrupted.id and done.state == "succeeded"
    assert docs["event"][0]["data"]["det-run_id"] == done.id


def _pause_when_running(RE: RunEngine, client: r3dcgi.Client) -> None:
    """Asks the RunEngine to pause once the daemon has stored a pattern of the run (bounded)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        active = client.runs(state="running")
        if active:
            wait_until_running(active[0])
            RE.request_pause(defer=False)
            return
        time.sleep(0.05)


def test_abort_cancels_the_run(
    RE: RunEngine, slow_daemon: Daemon, slow_client: r3dcgi.Client
) -> None:
    with init_devices():
        det = R3dcgiDetector(
            slow_daemon.url,
            token=slow_daemon.token,
            layout={"kind": "cartesian", "cols": 8, "rows": 8},
            sampling_ratio=50.0,
            pulses_per_pattern=10,
        )
    pauser = threading.Thread(target=_pause_when_running, args=(RE, slow_client))
    pauser.start()
    with pytest.raises(RunEngineInterrupted):
        RE(count([det], num=1))
    pauser.join(timeout=60)
    assert RE.state == "paused"
    RE.abort("test")
    assert RE.state == "idle"
    last = slow_client.runs(limit=1)[0].wait(timeout=60, progress=False)
    assert last.state == "cancelled"
    assert slow_client.runs(state="running") == []
    # The daemon made the rig safe when the cancelled run ended.
    assert last.summary is not None
    assert last.summary["safety"]["laser_disarmed"] is True
    assert last.summary["safety"]["dmd_parked"] is True


def test_a_daemon_that_is_not_ready_refuses_the_plan_at_stage(
    RE: RunEngine, tmp_path: Path
) -> None:
    d = start_daemon(tmp_path, "fast", {"safety-latch.json": b"{not json"})
    try:
        with init_devices():
            det = R3dcgiDetector(d.url, token=d.token)
        with pytest.raises(FailedStatus) as e:
            RE(count([det], num=1))
        assert isinstance(e.value.__cause__, NotReadyError)
        assert "safety: latched unsafe" in str(e.value.__cause__)
        with d.client() as c:
            assert c.runs() == []
    finally:
        stop_daemon(d)
