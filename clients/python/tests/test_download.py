"""A downloaded run folder is the folder ``r3dcgi simulate`` writes: ``reconstruct`` works on it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

import r3dcgi
from conftest import RUN_DEADLINE_S, daemon_binary


@pytest.mark.parametrize(
    "layout", [r3dcgi.cartesian(16, 16), r3dcgi.retina(rings=4, sectors=12, max_radius_mm=25)]
)
def test_download_then_reconstruct(client: r3dcgi.Client, tmp_path: Path, layout: dict) -> None:
    run = client.start_run(layout, sampling_ratio=2.0, method="gi", seed=3)
    run.wait(timeout=RUN_DEADLINE_S, progress=False)
    assert run.state == "succeeded"
    folder = run.download(tmp_path / "run")
    names = {p.name for p in folder.iterdir()}
    assert set(r3dcgi.RESULT_FILES) <= names
    assert not any(n.endswith(".part") for n in names)
    summary = json.loads((folder / "summary.json").read_text())
    for entry in summary["slices"]:
        k = entry["index"]
        assert {f"slice_{k}.npy", f"slice_{k}.png"} <= names
        if layout["kind"] == "retina":
            assert f"slice_{k}_logpolar.npy" in names
    assert np.array_equal(np.load(folder / "depth.npy"), run.depth())
    assert np.array_equal(np.load(folder / "histograms.npy"), run.histograms())

    # Reconstruct a copy with the command line and compare with what the daemon computed.
    out = tmp_path / "again"
    done = subprocess.run(
        [str(daemon_binary()), "reconstruct", str(folder), "--out", str(out), "--json"],
        capture_output=True,
        timeout=RUN_DEADLINE_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr.decode()
    again = json.loads(done.stdout)
    assert again["patterns_completed"] == summary["patterns_completed"]
    assert [s["index"] for s in again["slices"]] == [s["index"] for s in summary["slices"]]
    for mine, theirs in zip(again["slices"], summary["slices"], strict=True):
        assert mine["depth_m"] == pytest.approx(theirs["depth_m"], rel=1e-9)
    assert np.allclose(np.load(out / "depth.npy"), np.load(folder / "depth.npy"))

    # In place too, as the issue asks: `r3dcgi reconstruct DIR`.
    in_place = subprocess.run(
        [str(daemon_binary()), "reconstruct", str(folder)],
        capture_output=True,
        timeout=RUN_DEADLINE_S,
        check=False,
    )
    assert in_place.returncode == 0, in_place.stderr.decode()


def test_download_refuses_a_non_empty_folder(client: r3dcgi.Client, tmp_path: Path) -> None:
    run = client.start_run(r3dcgi.cartesian(8, 8), sampling_ratio=0.5).wait(
        timeout=RUN_DEADLINE_S, progress=False
    )
    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        run.download(tmp_path)
    run.download(tmp_path, overwrite=True)
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert (tmp_path / "spec.json").is_file()


def test_a_cancelled_run_downloads_what_was_measured(
    slow_client: r3dcgi.Client, tmp_path: Path
) -> None:
    from conftest import wait_until_running

    run = slow_client.start_run(r3dcgi.cartesian(8, 8), sampling_ratio=50.0, pulses_per_pattern=10)
    wait_until_running(run)
    run.cancel().wait(timeout=RUN_DEADLINE_S, progress=False)
    assert run.state == "cancelled"
    folder = run.download(tmp_path / "cancelled")
    histograms = np.load(folder / "histograms.npy")
    assert 0 < histograms.shape[0] == run.progress.done < run.progress.total
    done = subprocess.run(
        [str(daemon_binary()), "reconstruct", str(folder), "--json"],
        capture_output=True,
        timeout=RUN_DEADLINE_S,
        check=False,
    )
    assert done.returncode == 0, done.stderr.decode()
    assert json.loads(done.stdout)["patterns_completed"] == histograms.shape[0]
