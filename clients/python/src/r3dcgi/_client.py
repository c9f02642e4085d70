"""The client of ``r3dcgi serve``'s REST API (v1) and its runs."""

from __future__ import annotations

import io
import json
import os
import sys
import time
import urllib.parse
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, cast

import httpx
import numpy as np
import numpy.typing as npt

from ._errors import (
    NotFoundError,
    ProblemError,
    ProtocolError,
    TransportError,
    WaitTimeout,
    problem_error,
)
from ._request import FINAL_STATES, RUN_STATES, Layout, Method, build_run_request
from ._sse import Event, parse_events

#: Where ``r3dcgi serve`` listens by default.
DEFAULT_URL = "http://127.0.0.1:7878"
#: The environment variable the daemon and this client both read the token from.
TOKEN_ENV = "R3DCGI_TOKEN"

#: Files of a finished run (the daemon's ``ResultFile`` list), in the order ``download`` writes.
RESULT_FILES: tuple[str, ...] = (
    "spec.json",
    "summary.json",
    "patterns.npy",
    "histograms.npy",
    "saturated.npy",
    "depth.npy",
    "depth.png",
    "pointcloud.ply",
)
#: What ``r3dcgi reconstruct DIR`` needs; the rest of a run folder it recomputes.
RECONSTRUCT_INPUTS: frozenset[str] = frozenset({"spec.json", "patterns.npy", "histograms.npy"})

# The daemon sends a keep-alive comment every 15 s on an event stream; three missed in a row
# means the connection is gone even if no error reached this side.
_SSE_READ_TIMEOUT_S = 45.0


@dataclass(frozen=True)
class Progress:
    """How far a run is."""

    done: int
    """Patterns whose histograms are stored."""
    total: int
    """Patterns planned."""
    eta_s: float | None = None
    """Estimated seconds to completion (None before the first pattern and once ended)."""

    @property
    def fraction(self) -> float:
        """``done / total`` (0 for a run that plans no pattern)."""
        return self.done / self.total if self.total else 0.0

    @classmethod
    def of(cls, value: Any) -> Progress:
        """From the API's ``Progress`` object (missing members count as 0)."""
        if not isinstance(value, Mapping):
            return cls(0, 0, None)
        eta = value.get("eta_s")
        return cls(
            int(value.get("done") or 0),
            int(value.get("total") or 0),
            float(eta) if isinstance(eta, (int, float)) else None,
        )


class Client:
    """A connection to one daemon.

    ``Client("http://127.0.0.1:7878")`` takes the token from ``R3DCGI_TOKEN`` unless one is
    given. Every request has a deadline (``timeout`` seconds, per request); every error answer
    raises a :class:`~r3dcgi.ProblemError` (or the subclass of its kind).
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        token: str | None = None,
        *,
        timeout: float = 30.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        if token is None:
            token = os.environ.get(TOKEN_ENV) or None
        self.url = url.rstrip("/")
        headers = {"User-Agent": "r3dcgi-python"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.timeout = timeout
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=timeout, transport=transport
        )

    # -- plumbing ---------------------------------------------------------------------------

    def close(self) -> None:
        """Closes the connection pool."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"

    def request(
        self,
        method: str,
        path: str,
        *,
        json_body: Any = None,
        params: Mapping[str, Any] | None = None,
        headers: Mapping[str, str] | None = None,
        ok: tuple[int, ...] = (200,),
        timeout: float | None = None,
    ) -> httpx.Response:
        """One request; raises for a problem answer or a status outside ``ok``."""
        kwargs: dict[str, Any] = {}
        if json_body is not None:
            kwargs["content"] = json.dumps(json_body).encode()
            kwargs["headers"] = {"Content-Type": "application/json", **(headers or {})}
        elif headers:
            kwargs["headers"] = dict(headers)
        if params:
            kwargs["params"] = {k: v for k, v in params.items() if v is not None}
        if timeout is not None:
            kwargs["timeout"] = timeout
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as e:
            raise WaitTimeout(f"{method} {self.url}{path}: no answer in time ({e})") from e
        except httpx.HTTPError as e:
            raise TransportError(f"{method} {self.url}{path}: {e}") from e
        if response.status_code not in ok or _is_problem(response):
            raise _error_of(response, method)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        response = self.request(method, path, **kwargs)
        try:
            return response.json()
        except ValueError as e:
            raise ProtocolError(f"{method} {path}: the answer is not JSON") from e

    # -- the daemon -------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """``GET /v1/health``: ``status``, ``version``, ``uptime_s`` (needs no token)."""
        return dict(self._json("GET", "/v1/health"))

    def ready(self) -> dict[str, Any]:
        """``GET /v1/ready``: ``ready`` and each check with its reason.

        A daemon that is not ready answers 503 with the same document; that is returned, not
        raised, since it says why.
        """
        return dict(self._json("GET", "/v1/ready", ok=(200, 503)))

    def devices(self) -> dict[str, Any]:
        """``GET /v1/devices``: the backend, its devices and the hardware found."""
        return dict(self._json("GET", "/v1/devices"))

    def openapi(self) -> dict[str, Any]:
        """The daemon's OpenAPI document."""
        return dict(self._json("GET", "/v1/openapi.json"))

    def metrics(self) -> str:
        """``GET /metrics`` in the Prometheus text format."""
        return self.request("GET", "/metrics").text

    # -- runs -------------------------------------------------------------------------------

    def start_run(
        self,
        layout: Layout | Mapping[str, Any],
        *,
        sampling_ratio: float | None = None,
        method: Method | None = None,
        pulses_per_pattern: int | None = None,
        seed: int | None = None,
        idempotency_key: str | None = None,
        **more: Any,
    ) -> Run:
        """``POST /v1/runs``: starts a run and returns it (``queued`` at first).

        ``more`` takes the other fields of the request (``patterns``, ``bins``,
        ``bin_width_ps``, ``image_size``, ...); a name the daemon does not take raises
        ``TypeError`` before anything is sent. ``None`` leaves a field to the daemon's default.
        With ``idempotency_key``, repeating the call returns the run the first one created.
        """
        body = build_run_request(
            layout,
            {
                "sampling_ratio": sampling_ratio,
                "method": method,
                "pulses_per_pattern": pulses_per_pattern,
                "seed": seed,
                **more,
            },
        )
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key is not None else None
        created = self._json("POST", "/v1/runs", json_body=body, headers=headers, ok=(202,))
        run_id = created.get("id") if isinstance(created, Mapping) else None
        if not isinstance(run_id, str):
            raise ProtocolError("POST /v1/runs answered without a run id")
        return self.run(run_id)

    def run(self, run_id: str) -> Run:
        """``GET /v1/runs/{id}``: the run as it is now."""
        return Run(self, self._view(run_id))

    def _view(self, run_id: str) -> dict[str, Any]:
        return dict(self._json("GET", f"/v1/runs/{_segment(run_id)}"))

    def runs(self, state: str | None = None, limit: int | None = None) -> list[Run]:
        """``GET /v1/runs``: runs newest first, optionally only those in ``state``, at most
        ``limit`` (the daemon's default: 100)."""
        if state is not None and state not in RUN_STATES:
            raise ValueError(f"state must be one of {', '.join(RUN_STATES)}, not {state!r}")
        listing = self._json("GET", "/v1/runs", params={"state": state, "limit": limit})
        return [Run(self, dict(v)) for v in listing.get("runs", [])]

    def cancel_run(self, run_id: str) -> dict[str, Any]:
        """``POST /v1/runs/{id}/cancel``: the run's view once stopped (or still stopping).

        A run that has already ended raises :class:`~r3dcgi.RunFinishedError`.
        """
        return dict(self._json("POST", f"/v1/runs/{_segment(run_id)}/cancel", ok=(200, 202)))

    def delete_run(self, run_id: str) -> None:
        """``DELETE /v1/runs/{id}``: removes an ended run's folder and catalogue row."""
        self.request("DELETE", f"/v1/runs/{_segment(run_id)}", ok=(204,))

    def keep(self, run_id: str, kept: bool = True) -> dict[str, Any]:
        """``PATCH /v1/runs/{id}``: marks a run kept (retention never deletes it) or not."""
        return dict(
            self._json("PATCH", f"/v1/runs/{_segment(run_id)}", json_body={"kept": bool(kept)})
        )

    def events(
        self,
        run_id: str,
        *,
        last_event_id: str | None = None,
        max_reconnects: int = 5,
        timeout: float | None = None,
    ) -> Iterator[Event]:
        """``GET /v1/runs/{id}/events``: the run's Server-Sent Events until it ends.

        A dropped connection is resumed with ``Last-Event-ID``, so no event is lost or repeated
        (the daemon keeps the last 512; a follower further behind gets a fresh ``snapshot``). It
        gives up after ``max_reconnects`` failed attempts in a row, and the whole stream after
        ``timeout`` seconds if given; a silent connection counts as dropped after 45 s (the
        daemon sends a keep-alive every 15 s).
        """
        path = f"/v1/runs/{_segment(run_id)}/events"
        deadline = None if timeout is None else time.monotonic() + timeout
        failures = 0
        while True:
            headers = {"Accept": "text/event-stream"}
            if last_event_id is not None:
                headers["Last-Event-ID"] = last_event_id
            read_timeout = _SSE_READ_TIMEOUT_S
            if deadline is not None:
                read_timeout = max(0.001, min(read_timeout, deadline - time.monotonic()))
            stream_timeout = httpx.Timeout(self.timeout, read=read_timeout)
            try:
                with self._http.stream(
                    "GET", path, headers=headers, timeout=stream_timeout
                ) as response:
                    if response.status_code != 200 or _is_problem(response):
                        response.read()
                        raise _error_of(response, "GET")
                    for event in parse_events(response.iter_lines()):
                        failures = 0
                        if event.id is not None:
                            last_event_id = event.id
                        yield event
                        if _is_last_event(event):
                            return
                        if deadline is not None and time.monotonic() >= deadline:
                            raise WaitTimeout(
                                f"the events of run {run_id} did not end in {timeout} s"
                            )
            except ProblemError:
                raise
            except httpx.HTTPError as e:
                failures += 1
                if failures > max_reconnects:
                    raise TransportError(
                        f"GET {self.url}{path}: the event stream broke {failures} times in a row "
                        f"({e})"
                    ) from e
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(f"the events of run {run_id} did not end in {timeout} s")
            # The stream closed (or broke) before the run's final state: resume after what came.
            time.sleep(min(0.1 * 2**failures, 2.0))

    # -- safety -----------------------------------------------------------------------------

    def safety_stop(self) -> dict[str, Any]:
        """``POST /v1/safety/stop``: stops the active run and makes the rig safe, at once.

        The report says whether the laser is disarmed (``laser_disarmed``) and whether the
        daemon latched unsafe (``unsafe_latched``).
        """
        return dict(self._json("POST", "/v1/safety/stop"))

    def safety_acknowledge(self) -> dict[str, Any]:
        """``POST /v1/safety/acknowledge``: after an operator has checked the rig, makes it safe
        again and clears the unsafe latch if the pulser confirms the laser disarmed."""
        return dict(self._json("POST", "/v1/safety/acknowledge"))

    # -- the simulator ----------------------------------------------------------------------

    def get_scene(self) -> dict[str, Any]:
        """``GET /v1/sim/scene``: ``name`` and ``scene`` (the scene-file format)."""
        return dict(self._json("GET", "/v1/sim/scene"))

    def put_scene(self, scene: str | Mapping[str, Any]) -> dict[str, Any]:
        """``PUT /v1/sim/scene``: a built-in name (``"pentagram"``) or a scene object."""
        body: Any = scene if isinstance(scene, str) else dict(scene)
        return dict(self._json("PUT", "/v1/sim/scene", json_body=body))


class Run:
    """One run of the daemon, as last read (:meth:`refresh` reads it again)."""

    def __init__(self, client: Client, view: dict[str, Any]) -> None:
        self.client = client
        self.view = view
        self.id: str = str(view["id"])

    def __repr__(self) -> str:
        return f"Run({self.id!r}, state={self.state!r})"

    # -- what the view says -----------------------------------------------------------------

    def refresh(self) -> Run:
        """Reads the run again; returns itself."""
        self.view = self.client._view(self.id)
        return self

    @property
    def state(self) -> str:
        """``queued``, ``running``, ``succeeded``, ``failed``, ``cancelled`` or ``interrupted``."""
        return str(self.view.get("state", ""))

    @property
    def ended(self) -> bool:
        """Whether the run is in a final state."""
        return self.state in FINAL_STATES

    @property
    def progress(self) -> Progress:
        """Patterns done, planned, and the estimate to completion."""
        return Progress.of(self.view.get("progress"))

    @property
    def error(self) -> dict[str, Any] | None:
        """Why it failed, if it did (device, operation, kind, message, pattern)."""
        value = self.view.get("error")
        return dict(value) if isinstance(value, Mapping) else None

    @property
    def request(self) -> dict[str, Any]:
        """The request as the daemon normalised it."""
        return dict(self.view.get("request") or {})

    @property
    def kept(self) -> bool:
        """Whether retention leaves it alone."""
        return bool(self.view.get("kept"))

    @property
    def summary(self) -> dict[str, Any] | None:
        """The summary ``r3dcgi simulate`` writes, once the run has ended (else None)."""
        value = self.view.get("summary")
        if isinstance(value, Mapping):
            return dict(value)
        if self.ended:
            try:
                return dict(json.loads(self.file("summary.json")))
            except ProblemError:
                return None
        return None

    # -- driving it -------------------------------------------------------------------------

    def wait(
        self,
        timeout: float | None = None,
        progress: bool = True,
        *,
        stall_timeout: float = 300.0,
        poll_interval: float = 0.25,
    ) -> Run:
        """Waits until the run ends; returns itself (look at :attr:`state`).

        ``timeout`` bounds the whole wait; without one, the wait still ends with
        :class:`~r3dcgi.WaitTimeout` when the run shows no change for ``stall_timeout`` s.
        ``progress`` draws a tqdm bar when tqdm is installed and stderr is a terminal.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        bar = _progress_bar(self) if progress else None
        last_seen = (self.state, self.progress.done)
        last_change = time.monotonic()
        try:
            while True:
                self.refresh()
                now = time.monotonic()
                seen = (self.state, self.progress.done)
                if seen != last_seen:
                    last_seen, last_change = seen, now
                if bar is not None:
                    bar.update(self.progress)
                if self.ended:
                    return self
                if deadline is not None and now >= deadline:
                    raise WaitTimeout(
                        f"run {self.id} still {self.state} after {timeout} s "
                        f"({self.progress.done}/{self.progress.total} patterns)"
                    )
                if now - last_change >= stall_timeout:
                    raise WaitTimeout(
                        f"run {self.id} has not moved for {stall_timeout} s "
                        f"({self.state}, {self.progress.done}/{self.progress.total} patterns)"
                    )
                pause = poll_interval
                if deadline is not None:
                    pause = min(pause, max(0.0, deadline - now))
                time.sleep(pause)
        finally:
            if bar is not None:
                bar.close()

    def events(self, **kwargs: Any) -> Iterator[Event]:
        """The run's Server-Sent Events until it ends (see :meth:`Client.events`)."""
        return self.client.events(self.id, **kwargs)

    def cancel(self) -> Run:
        """Cancels the run (what was measured is kept); returns itself, updated."""
        self.view = self.client.cancel_run(self.id)
        return self

    def delete(self) -> None:
        """Deletes the ended run from the daemon."""
        self.client.delete_run(self.id)

    def keep(self, kept: bool = True) -> Run:
        """Marks the run kept (or not); returns itself, updated."""
        self.view = self.client.keep(self.id, kept)
        return self

    # -- results ----------------------------------------------------------------------------

    def file(self, name: str) -> bytes:
        """One result file's bytes (``summary.json``, ``depth.png``, ...; see RESULT_FILES)."""
        return self.client.request("GET", f"/v1/runs/{_segment(self.id)}/{name}").content

    def spec(self) -> dict[str, Any]:
        """``spec.json``: everything needed to repeat or reconstruct the run."""
        return dict(json.loads(self.file("spec.json")))

    def slice(self, k: int) -> npt.NDArray[np.float32]:
        """Slice ``k`` (near to far) as an ``N x N`` float32 reflectivity image."""
        name = f"slices/{int(k)}.npy"
        return _npy(self.file(name), np.float32, name)

    def slice_png(self, k: int) -> bytes:
        """Slice ``k`` as a PNG."""
        return self.file(f"slices/{int(k)}.png")

    def logpolar(self, k: int) -> npt.NDArray[np.float32]:
        """Slice ``k`` of a retina run as ``rings x sectors`` float32 (404 on Cartesian)."""
        name = f"slices/{int(k)}/logpolar.npy"
        return _npy(self.file(name), np.float32, name)

    def depth(self) -> npt.NDArray[np.float32]:
        """The ``N x N`` depth map in metres (0 where no slice returns)."""
        name = "depth.npy"
        return _npy(self.file(name), np.float32, name)

    def depth_png(self) -> bytes:
        """The depth map as a colour PNG."""
        return self.file("depth.png")

    def histograms(self) -> npt.NDArray[np.uint32]:
        """``M x bins`` photon counts, row ``m`` from pattern ``m``."""
        name = "histograms.npy"
        return _npy(self.file(name), np.uint32, name)

    def patterns(self) -> npt.NDArray[np.uint8]:
        """``M x cells`` 0/1 patterns, columns in cell order."""
        name = "patterns.npy"
        return _npy(self.file(name), np.uint8, name)

    def saturated(self) -> npt.NDArray[np.uint8]:
        """``M`` flags: 1 where the detector saturated on pattern ``m``."""
        name = "saturated.npy"
        return _npy(self.file(name), np.uint8, name)

    def pointcloud(self) -> str:
        """The ASCII PLY point cloud."""
        return self.file("pointcloud.ply").decode()

    def preview_png(self) -> bytes:
        """The live preview (also while the run is going)."""
        return self.file("preview.png")

    def download(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Writes the run folder as ``r3dcgi simulate`` writes it, so that
        ``r3dcgi reconstruct PATH`` works on it; returns the folder.

        Files: RESULT_FILES, then ``slice_<k>.npy`` and ``slice_<k>.png`` for every slice of
        the summary (and ``slice_<k>_logpolar.npy`` on retina layouts). Each file is written
        under a temporary name and renamed, so an interrupted download leaves no half file
        under a real name. An existing non-empty folder is refused unless ``overwrite``.
        """
        folder = Path(path)
        if folder.exists() and any(folder.iterdir()) and not overwrite:
            raise FileExistsError(f"{folder} exists and is not empty (pass overwrite=True)")
        folder.mkdir(parents=True, exist_ok=True)
        for name in RESULT_FILES:
            self._save(name, folder / name, required=name in RECONSTRUCT_INPUTS)
        summary = json.loads((folder / "summary.json").read_bytes())
        retina = (summary.get("layout") or {}).get("kind") == "retina"
        for entry in summary.get("slices") or []:
            k = int(entry["index"])
            self._save(f"slices/{k}.npy", folder / f"slice_{k}.npy", required=True)
            self._save(f"slices/{k}.png", folder / f"slice_{k}.png", required=True)
            if retina:
                self._save(
                    f"slices/{k}/logpolar.npy", folder / f"slice_{k}_logpolar.npy", required=False
                )
        return folder

    def _save(self, name: str, target: Path, *, required: bool) -> None:
        url = f"/v1/runs/{_segment(self.id)}/{name}"
        partial = target.with_name(target.name + ".part")
        try:
            with self.client._http.stream("GET", url) as response:
                if response.status_code != 200 or _is_problem(response):
                    response.read()
                    raise _error_of(response, "GET")
                with open(partial, "wb") as out:
                    for chunk in response.iter_bytes():
                        out.write(chunk)
        except NotFoundError:
            partial.unlink(missing_ok=True)
            if required:
                raise
            return
        except httpx.HTTPError as e:
            partial.unlink(missing_ok=True)
            raise TransportError(f"GET {self.client.url}{url}: {e}") from e
        os.replace(partial, target)


class _Bar:
    """A tqdm bar over a run's patterns."""

    def __init__(self, tqdm_cls: Any, run: Run) -> None:
        self._bar = tqdm_cls(total=run.progress.total or None, unit="pattern", desc=run.id)

    def update(self, progress: Progress) -> None:
        if progress.total and self._bar.total != progress.total:
            self._bar.total = progress.total
        self._bar.n = progress.done
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


def _progress_bar(run: Run) -> _Bar | None:
    # A bar only where a person watches: logs of scripts and CI stay clean.
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return _Bar(tqdm, run)


def _is_last_event(event: Event) -> bool:
    # The stream ends after the run's final `state`; a `snapshot` of an ended run (or of none)
    # is the last thing a follower gets.
    if event.event == "state":
        return event.state in FINAL_STATES
    if event.event == "snapshot":
        return event.data is None or event.state in FINAL_STATES
    return False


def _is_problem(response: httpx.Response) -> bool:
    content_type = str(response.headers.get("content-type", ""))
    return content_type.startswith("application/problem+json")


def _error_of(response: httpx.Response, method: str) -> ProblemError:
    try:
        body = response.json()
    except ValueError:
        body = None
    if not isinstance(body, Mapping) or "status" not in body:
        body = {
            "type": "about:blank",
            "title": response.reason_phrase,
            "status": response.status_code,
            "detail": response.text[:500] or response.reason_phrase,
        }
    return problem_error(body, method=method, url=str(response.url))


def _segment(run_id: str) -> str:
    # Ids are `r-...` letters, digits and dashes; anything else is quoted so it cannot change
    # the path, and the daemon answers it 400 invalid-run-id.
    return urllib.parse.quote(run_id, safe="")


_Scalar = TypeVar("_Scalar", bound=np.generic)


def _npy(data: bytes, dtype: type[_Scalar], what: str) -> npt.NDArray[_Scalar]:
    # The run folder's dtypes are documented; another one means client and daemon disagree.
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as e:
        raise ProtocolError(f"{what} is not a NumPy .npy file: {e}") from e
    if not isinstance(array, np.ndarray) or array.dtype != np.dtype(dtype):
        found = getattr(array, "dtype", type(array).__name__)
        raise ProtocolError(f"{what} holds {found}, expected {np.dtype(dtype)}")
    return cast("npt.NDArray[_Scalar]", array)
