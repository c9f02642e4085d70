"""The body of ``POST /v1/runs``, written by hand after the daemon's OpenAPI document.

The field names and types here are the ``RunRequest`` and ``LayoutSpec`` schemas of
``openapi.json``; ``tests/test_openapi_drift.py`` fails when the two drift apart, so a field the
daemon adds or renames shows up as a failing test rather than as a silently ignored keyword.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, TypedDict, get_args

#: Reconstruction methods (the schema's ``Method`` enum).
Method = Literal["gi", "dgi", "cgls", "tv"]
#: Pattern families (the schema's ``PatternFamily`` enum).
PatternFamily = Literal["bernoulli", "complementary", "hadamard"]
#: Run states (the schema's ``RunState`` enum).
RunState = Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted"]

METHODS: tuple[str, ...] = get_args(Method)
PATTERN_FAMILIES: tuple[str, ...] = get_args(PatternFamily)
RUN_STATES: tuple[str, ...] = get_args(RunState)
#: States a run never leaves.
FINAL_STATES: frozenset[str] = frozenset({"succeeded", "failed", "cancelled", "interrupted"})


class RetinaLayout(TypedDict, total=False):
    """A retina-like layout: any three of the four sizes (the daemon derives the fourth)."""

    kind: Literal["retina"]
    rings: int | None
    sectors: int | None
    max_radius_mm: float | None
    fovea_radius_mm: float | None
    fovea_pitch_mm: float | None
    mm_per_mirror: float | None
    snap_rows_to_4: bool | None


class CartesianLayout(TypedDict, total=False):
    """A ``cols x rows`` grid over the square around the field."""

    kind: Literal["cartesian"]
    cols: int
    rows: int
    max_radius_mm: float | None
    mm_per_mirror: float | None
    snap_rows_to_4: bool | None


Layout = RetinaLayout | CartesianLayout


class RunRequest(TypedDict, total=False):
    """One run as ``POST /v1/runs`` takes it; every field but ``layout`` has a daemon default."""

    layout: Layout
    sampling_ratio: float
    method: Method
    patterns: PatternFamily
    pulses_per_pattern: int
    seed: int
    bins: int
    bin_width_ps: float
    offset_ns: float
    image_size: int
    repetition_rate_hz: float
    pulse_energy_j: float | None
    calibration: str | None
    inject: list[str]
    true_instrument: dict[str, Any] | None


#: Every field ``POST /v1/runs`` takes.
RUN_REQUEST_FIELDS: frozenset[str] = frozenset(RunRequest.__annotations__)
#: Every field of each layout kind.
LAYOUT_FIELDS: dict[str, frozenset[str]] = {
    "retina": frozenset(RetinaLayout.__annotations__),
    "cartesian": frozenset(CartesianLayout.__annotations__),
}


def retina(
    rings: int | None = None,
    sectors: int | None = None,
    max_radius_mm: float | None = None,
    fovea_radius_mm: float | None = None,
    **more: Any,
) -> RetinaLayout:
    """A retina layout, e.g. ``retina(rings=8, sectors=40, max_radius_mm=25)``."""
    given = {
        "rings": rings,
        "sectors": sectors,
        "max_radius_mm": max_radius_mm,
        "fovea_radius_mm": fovea_radius_mm,
        **more,
    }
    return _layout("retina", given)  # type: ignore[return-value]


def cartesian(cols: int, rows: int, **more: Any) -> CartesianLayout:
    """A Cartesian layout, e.g. ``cartesian(32, 32)``."""
    return _layout("cartesian", {"cols": cols, "rows": rows, **more})  # type: ignore[return-value]


def _layout(kind: str, given: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(given) - LAYOUT_FIELDS[kind])
    if unknown:
        raise TypeError(
            f"{kind} layout has no field {', '.join(unknown)}; "
            f"it takes {', '.join(sorted(LAYOUT_FIELDS[kind] - {'kind'}))}"
        )
    layout: dict[str, Any] = {"kind": kind}
    layout.update({k: v for k, v in given.items() if v is not None})
    return layout


def build_run_request(
    layout: Layout | Mapping[str, Any], fields: Mapping[str, Any]
) -> dict[str, Any]:
    """The JSON body of a run: ``None`` values are left out (the daemon's default applies),
    and a field the daemon does not take is refused here, before anything is sent."""
    unknown = sorted(set(fields) - RUN_REQUEST_FIELDS)
    if unknown:
        raise TypeError(
            f"start_run() got unknown run field(s) {', '.join(unknown)}; "
            f"the daemon takes {', '.join(sorted(RUN_REQUEST_FIELDS))}"
        )
    if not isinstance(layout, Mapping) or "kind" not in layout:
        raise TypeError(
            "layout must be a mapping with a 'kind' ('retina' or 'cartesian'), "
            "e.g. r3dcgi.cartesian(32, 32) or r3dcgi.retina(rings=8, sectors=40, max_radius_mm=25)"
        )
    body: dict[str, Any] = {"layout": dict(layout)}
    body.update({k: v for k, v in fields.items() if v is not None and k != "layout"})
    return body
