"""Every client call against a real daemon."""

from __future__ import annotations

import json

import numpy as np
import pytest

import r3dcgi
from conftest import RUN_DEADLINE_S, Daemon

SMALL = r3dcgi.cartesian(16, 16)


def test_health_needs_no_token(daemon: Daemon) -> None:
    with r3dcgi.Client(daemon.url, token="") as anonymous:
        health = anonymous.health()
    assert health["status"] == "ok"
    assert isinstance(health["version"], str) and health["version"]
    assert health["uptime_s"] >= 0


def test_token_comes_from_the_environment(daemon: Daemon, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("R3DCGI_TOKEN", daemon.token)
    with r3dcgi.Client(daemon.url) as c:
        assert c.devices()["backend"] == "sim"
    monkeypatch.delenv("R3DCGI_TOKEN")
    with r3dcgi.Client(daemon.url) as c, pytest.raises(r3dcgi.AuthError):
        c.devices()


def test_ready_and_devices(client: r3dcgi.Client) -> None:
    ready = client.ready()
    assert ready["ready"] is True
    for check in ("storage", "backend", "safety"):
        assert ready[check]["ok"] is True, ready[check]
    assert ready["interlock"]["emission_permitted"] is True
    devices = client.devices()
    assert devices["backend"] == "sim"
    assert sorted(d["role"] for d in devices["devices"]) == ["detector", "dmd", "pulser"]


def test_a_run_from_start_to_results(client: r3dcgi.Client) -> None:
    run = client.start_run(SMALL, sampling_ratio=2.0, method="dgi", pulses_per_pattern=4, seed=7)
    assert run.id.startswith("r-")
    assert run.state in r3dcgi.RUN_STATES
    assert run.wait(timeout=RUN_DEADLINE_S, progress=False) is run
    assert run.state == "succeeded"
    assert run.ended
    cells = 16 * 16
    assert run.progress.done == run.progress.total == 2 * cells
    assert run.progress.fraction == 1.0
    assert run.request["method"] == "dgi"
    assert run.request["pulses_per_pattern"] == 4
    assert run.request["seed"] == 7

    summary = run.summary
    assert summary is not None
    assert summary["status"] == "succeeded"
    assert summary["method"] == "dgi"
    assert summary["patterns_completed"] == 2 * cells
    slices = summary["slices"]
    assert slices, "the paper scene has targets, so at least one slice"

    depth = run.depth()
    assert depth.dtype == np.float32 and depth.shape == (64, 64)
    # The depth map is in metres and the paper scene's targets are 6 to 9 m away.
    known = depth[depth > 0]
    assert known.size > 0 and 5.0 < float(known.min()) and float(known.max()) < 10.0
    first = run.slice(slices[0]["index"])
    assert first.dtype == np.float32 and first.shape == (64, 64)
    histograms = run.histograms()
    assert histograms.dtype == np.uint32
    assert histograms.shape == (2 * cells, run.spec()["bins"]["bins"])
    patterns = run.patterns()
    assert patterns.dtype == np.uint8 and patterns.shape == (2 * cells, cells)
    assert set(np.unique(patterns)) <= {0, 1}
    assert run.saturated().shape == (2 * cells,)
    assert run.pointcloud().startswith("ply\nformat ascii 1.0")
    assert run.depth_png().startswith(b"\x89PNG")
    assert run.slice_png(slices[0]["index"]).startswith(b"\x89PNG")
    assert run.preview_png().startswith(b"\x89PNG")
    assert json.loads(run.file("summary.json"))["patterns"] == 2 * cells
    with pytest.raises(r3dcgi.NotFoundError):
        run.logpolar(0)  # Cartesian layouts have none


def test_retina_run_has_logpolar_slices(client: r3dcgi.Client) -> None:
    layout = r3dcgi.retina(rings=4, sectors=12, max_radius_mm=25)
    run = client.start_run(layout, sampling_ratio=1.0).wait(timeout=RUN_DEADLINE_S, progress=False)
    assert run.state == "succeeded"
    k = run.summary["slices"][0]["index"]  # type: ignore[index]
    assert run.logpolar(k).shape == (4, 12)


def test_runs_lists_newest_first_and_filters(client: r3dcgi.Client) -> None:
    a = client.start_run(SMALL, sampling_ratio=0.5).wait(timeout=RUN_DEADLINE_S, progress=False)
    b = client.start_run(SMALL, sampling_ratio=0.5).wait(timeout=RUN_DEADLINE_S, progress=False)
    newest = client.runs(limit=2)
    assert [r.id for r in newest] == [b.id, a.id]
    assert all(r.state == "succeeded" for r in client.runs(state="succeeded"))
    assert client.runs(state="queued") == []
    with pytest.raises(ValueError):
        client.runs(state="FAILED")
    with pytest.raises(r3dcgi.InvalidRequestError) as e:
        client.runs(limit=0)
    assert e.value.status == 400
    assert e.value.kind == "invalid-query"
    assert e.value.errors[0].field == "limit"


def test_idempotency_key_returns_the_same_run(client: r3dcgi.Client) -> None:
    key = "pyclient-idem-" + client.health()["version"] + "-" + str(id(client))
    first = client.start_run(SMALL, sampling_ratio=0.5, idempotency_key=key)
    again = client.start_run(SMALL, sampling_ratio=0.5, idempotency_key=key)
    assert again.id == first.id
    first.wait(timeout=RUN_DEADLINE_S, progress=False)
    with pytest.raises(r3dcgi.IdempotencyKeyReusedError) as e:
        client.start_run(SMALL, sampling_ratio=0.75, idempotency_key=key)
    assert e.value.status == 422


def test_keep_and_delete(client: r3dcgi.Client) -> None:
    run = client.start_run(SMALL, sampling_ratio=0.5).wait(timeout=RUN_DEADLINE_S, progress=False)
    assert run.kept is False
    assert run.keep().kept is True
    assert client.run(run.id).kept is True
    assert run.keep(False).kept is False
    run.delete()
    with pytest.raises(r3dcgi.NotFoundError) as e:
        run.refresh()
    assert e.value.status == 404 and e.value.kind == "run-not-found"


def test_scene_get_and_put(client: r3dcgi.Client) -> None:
    assert client.get_scene()["name"] == "paper"
    try:
        put = client.put_scene("pentagram")
        assert put["name"] == "pentagram"
        assert client.get_scene()["scene"] == put["scene"]
        # A scene object in the scene-file format is taken as well: the one just read back.
        again = client.put_scene(put["scene"])
        assert again["scene"] == put["scene"]
        with pytest.raises(r3dcgi.InvalidRequestError) as e:
            client.put_scene("no-such-scene")
        assert e.value.status == 422
    finally:
        client.put_scene("paper")
    assert client.get_scene()["name"] == "paper"


def test_safety_stop_when_idle_and_acknowledge(client: r3dcgi.Client) -> None:
    report = client.safety_stop()
    assert report["laser_disarmed"] is True
    assert report["stopped_run"] is None
    assert report["scope"] == "nothing-open"
    ack = client.safety_acknowledge()
    assert ack["laser_disarmed"] is True
    assert ack["cleared"] is None  # nothing was latched
    assert client.ready()["ready"] is True


def test_openapi_and_metrics(client: r3dcgi.Client) -> None:
    doc = client.openapi()
    assert doc["openapi"].startswith("3.1")
    assert "RunRequest" in doc["components"]["schemas"]
    assert "# TYPE" in client.metrics()


def test_unknown_run_field_is_refused_before_sending(client: r3dcgi.Client) -> None:
    with pytest.raises(TypeError, match="sampling_ration"):
        client.start_run(SMALL, sampling_ration=2.0)
    with pytest.raises(TypeError, match="layout"):
        client.start_run({"cols": 4, "rows": 4})
    with pytest.raises(TypeError, match="colls"):
        r3dcgi.cartesian(4, 4, colls=5)


def test_wait_draws_a_bar_only_in_a_terminal(
    client: r3dcgi.Client, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("tqdm")
    run = client.start_run(SMALL, sampling_ratio=0.5)
    run.wait(timeout=RUN_DEADLINE_S)
    assert capsys.readouterr().err == ""  # not a terminal: no bar in logs
    monkeypatch.setattr("sys.stderr.isatty", lambda: True)
    run = client.start_run(SMALL, sampling_ratio=0.5)
    run.wait(timeout=RUN_DEADLINE_S)
    assert f"{run.id}" in capsys.readouterr().err and run.state == "succeeded"


def test_a_failed_run_says_why(client: r3dcgi.Client) -> None:
    run = client.start_run(SMALL, sampling_ratio=1.0, inject=["engine-panic@5"])
    run.wait(timeout=RUN_DEADLINE_S, progress=False)
    assert run.state == "failed"
    assert run.error is not None and run.error.get("message")
    assert run.request["inject"] == ["engine-panic@5"]
    events = list(run.events(timeout=RUN_DEADLINE_S))
    assert events[-1].state == "failed"
