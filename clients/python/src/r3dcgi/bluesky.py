"""An ophyd-async detector for Bluesky: one trigger is one run of the daemon.

>>> from bluesky import RunEngine
>>> from bluesky.plans import count
>>> from ophyd_async.core import init_devices
>>> from r3dcgi.bluesky import R3dcgiDetector
>>> RE = RunEngine()
>>> with init_devices():
...     det = R3dcgiDetector("http://127.0.0.1:7878")
>>> RE(count([det], num=3))

``read()`` gives, per acquisition: the depth of every slice (m), the reflectivity statistics
of every slice (mean and peak of the slice image, and the SNR where the simulator knows the
truth), the depth image (m), the number of patterns and the acquisition time. The arrays of
slices have a fixed length (``max_slices``, NaN where a run found fewer) so that ``describe()``
stays the same from event to event. Layout, sampling ratio, method, pulses per pattern and seed
are configuration signals (``det.sampling_ratio.set(2.0)``).

Stopping: ``unstage`` (the end of every plan, an abort included), ``stop`` and the RunEngine's
pause all cancel the daemon's active run of this detector, which makes the rig safe (the daemon
disarms the laser and parks the DMD at the end of every run). After a pause, ``resume`` lets the
plan repeat the interrupted acquisition from its checkpoint.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from typing import Any

import numpy as np
from bluesky.protocols import Pausable, Stoppable, Triggerable
from ophyd_async.core import (
    DEFAULT_TIMEOUT,
    Array1D,
    AsyncStatus,
    Device,
    DeviceConnector,
    NotConnectedError,
    StandardReadable,
    StandardReadableFormat,
    StrictEnum,
    soft_signal_r_and_setter,
    soft_signal_rw,
)

from ._client import Client, Run
from ._errors import R3dcgiError, RunFinishedError, WaitTimeout

#: At most this many slices a run reports (the daemon's limit).
MAX_SLICES = 16


class ReconstructionMethod(StrictEnum):
    """The daemon's reconstruction methods."""

    GI = "gi"
    DGI = "dgi"
    CGLS = "cgls"
    TV = "tv"


class AcquisitionFailed(R3dcgiError):
    """A run of the detector ended other than ``succeeded``."""


class NotReadyError(R3dcgiError):
    """The daemon cannot take runs now (``GET /v1/ready`` says why)."""


class _DaemonConnector(DeviceConnector):
    """Connects the soft signals, then makes sure the daemon answers and takes the token."""

    def __init__(self, detector: R3dcgiDetector) -> None:
        self._detector = detector

    async def connect_real(self, device: Device, timeout: float, force_reconnect: bool) -> None:
        await super().connect_real(device, timeout, force_reconnect)
        client = self._detector.client
        try:
            # `devices` needs the read token, so a wrong token fails here and not mid-plan.
            await asyncio.wait_for(asyncio.to_thread(client.devices), timeout)
        except (R3dcgiError, asyncio.TimeoutError) as e:
            raise NotConnectedError(f"r3dcgi daemon at {client.url}: {e}") from e


class R3dcgiDetector(StandardReadable, Triggerable, Stoppable, Pausable):
    """The r3dcgi rig (or its simulator) behind ``r3dcgi serve`` as a Bluesky detector."""

    def __init__(
        self,
        url: str = "http://127.0.0.1:7878",
        token: str | None = None,
        name: str = "",
        *,
        layout: dict[str, Any] | None = None,
        sampling_ratio: float = 1.0,
        method: str = "gi",
        pulses_per_pattern: int = 1,
        seed: int = 1,
        image_size: int = 64,
        max_slices: int = MAX_SLICES,
        run_timeout: float = 3600.0,
        poll_interval: float = 0.1,
    ) -> None:
        self.client = Client(url, token)
        self._active: Run | None = None
        # Runs cancelled because the RunEngine paused: their trigger ends quietly, since the
        # RunEngine replays the acquisition from its checkpoint on resume and waits on the
        # replayed trigger's group, which still holds this one.
        self._paused_runs: set[str] = set()
        self._max_slices = max_slices
        self._image_size = image_size
        self._run_timeout = run_timeout
        self._poll_interval = poll_interval
        layout = layout or {"kind": "cartesian", "cols": 32, "rows": 32}

        with self.add_children_as_readables(StandardReadableFormat.CONFIG_SIGNAL):
            self.layout = soft_signal_rw(str, json.dumps(layout, sort_keys=True))
            self.sampling_ratio = soft_signal_rw(float, float(sampling_ratio))
            self.method = soft_signal_rw(ReconstructionMethod, ReconstructionMethod(method))
            self.pulses_per_pattern = soft_signal_rw(int, int(pulses_per_pattern))
            self.seed = soft_signal_rw(int, int(seed))

        nan_slices = np.full(max_slices, np.nan)
        with self.add_children_as_readables(StandardReadableFormat.HINTED_SIGNAL):
            self.slices, self._set_slices = soft_signal_r_and_setter(int, 0)
        with self.add_children_as_readables():
            self.slice_depth, self._set_slice_depth = soft_signal_r_and_setter(
                Array1D[np.float64], nan_slices, units="m"
            )
            self.slice_mean, self._set_slice_mean = soft_signal_r_and_setter(
                Array1D[np.float64], nan_slices, units="reflectivity"
            )
            self.slice_peak, self._set_slice_peak = soft_signal_r_and_setter(
                Array1D[np.float64], nan_slices, units="reflectivity"
            )
            self.slice_snr, self._set_slice_snr = soft_signal_r_and_setter(
                Array1D[np.float64], nan_slices, units="dB"
            )
            self.depth_image, self._set_depth_image = soft_signal_r_and_setter(
                np.ndarray,
                np.zeros((image_size, image_size), dtype=np.float32),
                units="m",
            )
            self.patterns, self._set_patterns = soft_signal_r_and_setter(int, 0)
            self.acquisition_time, self._set_acquisition_time = soft_signal_r_and_setter(
                float, 0.0, units="s"
            )
            self.run_id, self._set_run_id = soft_signal_r_and_setter(str, "")
        super().__init__(name=name, connector=_DaemonConnector(self))

    # -- acquisition ------------------------------------------------------------------------

    @AsyncStatus.wrap
    async def trigger(self) -> None:
        """One run with the configuration signals' values; ends when it has ended."""
        request = await self._request()
        run = await asyncio.to_thread(self._start, request)
        self._active = run
        started = time.monotonic()
        try:
            while not run.ended:
                if time.monotonic() - started > self._run_timeout:
                    raise WaitTimeout(f"run {run.id} did not end in {self._run_timeout} s")
                await asyncio.sleep(self._poll_interval)
                await asyncio.to_thread(run.refresh)
        except asyncio.CancelledError:
            # The RunEngine gave up on this acquisition: the rig must not keep measuring.
            await self._cancel(run)
            raise
        finally:
            # A replayed trigger may already have made its own run the active one.
            if self._active is run:
                self._active = None
        if run.id in self._paused_runs:
            self._paused_runs.discard(run.id)
            return
        if run.state != "succeeded":
            raise AcquisitionFailed(f"run {run.id} ended {run.state}: {run.error}")
        await self._publish(run)

    def _start(self, request: dict[str, Any]) -> Run:
        layout = request.pop("layout")
        return self.client.start_run(layout, **request)

    async def _request(self) -> dict[str, Any]:
        layout = json.loads(await self.layout.get_value())
        method = await self.method.get_value()
        return {
            "layout": layout,
            "sampling_ratio": await self.sampling_ratio.get_value(),
            "method": method.value,
            "pulses_per_pattern": await self.pulses_per_pattern.get_value(),
            "seed": await self.seed.get_value(),
            "image_size": self._image_size,
        }

    async def _publish(self, run: Run) -> None:
        summary = run.summary or {}
        slices = [s for s in summary.get("slices") or [] if not s.get("empty")]
        slices = slices[: self._max_slices]
        depth_image = await asyncio.to_thread(run.depth)
        images = [await asyncio.to_thread(run.slice, int(s["index"])) for s in slices]

        def padded(values: list[float]) -> np.ndarray:
            out = np.full(self._max_slices, np.nan)
            out[: len(values)] = values
            return out

        def number(value: Any) -> float:
            return float(value) if isinstance(value, (int, float)) else math.nan

        self._set_slices(len(slices))
        self._set_slice_depth(padded([number(s.get("depth_m")) for s in slices]))
        self._set_slice_snr(padded([number(s.get("snr_db")) for s in slices]))
        self._set_slice_mean(padded([float(np.mean(i)) for i in images]))
        self._set_slice_peak(padded([float(np.max(i)) if i.size else math.nan for i in images]))
        self._set_depth_image(depth_image)
        self._set_patterns(int(summary.get("patterns_completed") or run.progress.done))
        timings = summary.get("timings") or {}
        self._set_acquisition_time(number(timings.get("simulate_s")))
        self._set_run_id(run.id)

    # -- stopping ---------------------------------------------------------------------------

    async def _cancel(self, run: Run | None) -> None:
        if run is None or run.ended:
            return
        try:
            await asyncio.wait_for(asyncio.to_thread(run.cancel), DEFAULT_TIMEOUT)
        except RunFinishedError:
            pass

    async def stop(self, success: bool = True) -> None:
        """Cancels the active run."""
        await self._cancel(self._active)

    async def pause(self) -> None:
        """The RunEngine pauses: cancel the active run (the daemon cannot hold a run)."""
        run = self._active
        if run is not None:
            self._paused_runs.add(run.id)
        await self._cancel(run)

    async def resume(self) -> None:
        """Nothing to restore: the plan repeats the acquisition from its checkpoint."""

    @AsyncStatus.wrap
    async def stage(self) -> None:
        """Start of the plan: refuse it at once, with the daemon's reasons, when the daemon
        cannot take runs (latched unsafe, storage, backend), rather than at the first trigger."""
        ready = await asyncio.to_thread(self.client.ready)
        if not ready.get("ready"):
            failing = [
                f"{name}: {check.get('detail')}"
                for name, check in ready.items()
                if isinstance(check, dict) and check.get("ok") is False
            ]
            raise NotReadyError(
                f"r3dcgi daemon at {self.client.url} is not ready: " + "; ".join(failing)
            )
        await super().stage()

    @AsyncStatus.wrap
    async def unstage(self) -> None:
        """End of the plan (or an abort): no run of this detector keeps going."""
        await self._cancel(self._active)
        await super().unstage()
