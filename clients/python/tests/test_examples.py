"""The examples in examples/python run against a real daemon."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import r3dcgi
from conftest import REPO_ROOT, Daemon

EXAMPLES = REPO_ROOT / "examples" / "python"


def run_example(daemon: Daemon, script: str, *args: str) -> str:
    env = dict(os.environ, R3DCGI_TOKEN=daemon.token)
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / script), "--url", daemon.url, *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def test_sampling_sweep(daemon: Daemon, client: r3dcgi.Client, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "sweep.png"
    text = run_example(
        daemon, "sampling_sweep.py", "--ratios", "0.5,1", "--cells", "16", "--out", str(out)
    )
    assert text.count(" dB ") == 2
    assert out.read_bytes().startswith(b"\x89PNG")


def test_bluesky_count(daemon: Daemon, client: r3dcgi.Client) -> None:
    pytest.importorskip("ophyd_async")
    text = run_example(daemon, "bluesky_count.py", "--num", "2")
    lines = [line for line in text.splitlines() if line.startswith("r-")]
    assert len(lines) == 2 and all("slices at" in line for line in lines)
