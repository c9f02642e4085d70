#!/usr/bin/env python3
"""Independent numpy implementation of r3dcgi's `gi`, `dgi` and least-squares estimates.

Usage:
    python3 bench/peers/reference.py RUN_DIR [--method gi|dgi|lsq|all] [--check]
                                             [--json] [--repeats N] [--tolerance T]

RUN_DIR is an r3dcgi run folder (written by `r3dcgi simulate` or `r3dcgi reconstruct --out`).
The reference reads only what a folder holds:

- `patterns.npy`: M x cells, u8 0/1 (row m is pattern m, columns in cell order);
- `histograms.npy`: M x bins, u32 counts;
- `saturated.npy` (optional): M, u8, 1 where the detector flagged pattern m as saturated;
- `summary.json`: per slice k its window `[first_bin, end_bin)`, `floor_per_bin`, `scale`
  (pulses per pattern times the fraction of the return inside the window) and
  `saturation_counts`;
- `flat_<k>.npy`: the flat field per cell of slice k.

The slice windows, the flat fields and the scales are taken from r3dcgi on purpose: they come
from slice detection and the instrument's physics, which are not what this checks. What is
checked is everything after them: which patterns a slice uses, the buckets, and each estimate.

Per slice, with the used patterns x_m (0/1 per cell; a pattern is used unless flagged saturated
or some bin of the window is >= saturation_counts), buckets b_m = counts summed over the window,
M used patterns, centred buckets d_m = b_m - mean(b), lit fraction a_c = mean_m x_mc,
var_c = a_c (1 - a_c), flat field f_c and scale k:

- gi:  rho_c = (1/M) sum_m d_m x_mc / (var_c f_c k)
- dgi: with power s_m = sum_c x_mc f_c and its centred form e_m,
       ratio = max(mean(b) - floor_per_bin * window_bins, 0) / mean(s) (0 when mean(s) <= 0),
       rho_c = (1/M) sum_m (d_m - ratio e_m) x_mc / (var_c f_c k) + ratio / k
- lsq: the least-squares fit of b_m = sum_c x_mc k f_c rho_c + beta over rho and a free offset
       beta, solved exactly (numpy.linalg.lstsq, SVD) on the column-centred matrix (which
       eliminates beta) with each column scaled to unit norm. It is r3dcgi's `cgls` run to
       convergence (`r3dcgi reconstruct DIR --method cgls --cgls-stop converged`). When the
       slice has no more used patterns than modulated cells the problem is rank-deficient and
       both give the minimum-norm solution in unit-column coordinates, but the comparison is
       only meant for full-rank slices (sampling ratio >= 1, e.g. 2).

Cells with var_c = 0 (lit in all or none of the used patterns) or f_c <= 0 get 0. A slice with
fewer than 2 used patterns, a bucket that does not vary (its standard deviation <= 1e-13 times
its mean) or no modulated cell is empty: all zeros.

--check compares with r3dcgi's `cells_<k>.npy` of RUN_DIR; the method is the folder's own
(`summary.json`'s `method`, `cgls` only with `cgls_stop` `converged`). The error of slice k is

    max_c |reference_c - r3dcgi_c| / max_c |r3dcgi_c|

(0 when both are all zeros, infinite when only r3dcgi's is), and the check fails (exit 1) when
any slice's error exceeds the tolerance (default 1e-9) or a slice uses a different number of
patterns than r3dcgi says it used.

Times are the median over --repeats of the whole reconstruction of every slice from the arrays
in memory: reading the files and turning the 0/1 patterns into float64 once are not timed.

Exit codes: 0 success, 1 check failed, 2 bad input (folder, flags), 3 numpy missing.
"""

import argparse
import json
import os
import statistics
import sys
import time

try:
    import numpy as np
except ImportError:  # The test harness tells this apart from a failed check.
    sys.stderr.write("error: the peer reference needs numpy (python3 -m pip install numpy)\n")
    sys.exit(3)

METHODS = ("gi", "dgi", "lsq")
DEFAULT_TOLERANCE = 1e-9
SLICE_FIELDS = ("index", "empty", "first_bin", "end_bin", "floor_per_bin", "scale",
                "saturation_counts", "patterns_used")


class FolderError(Exception):
    """The run folder is missing something or holds something inconsistent."""


def load_npy(path, what):
    if not os.path.isfile(path):
        raise FolderError(f"{path}: not found ({what})")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise FolderError(f"{path}: not a readable .npy file ({what}): {e}") from e


def load_json(path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError as e:
        raise FolderError(f"{path}: not found") from e
    except (OSError, ValueError) as e:
        raise FolderError(f"{path}: unreadable: {e}") from e


def load_folder(run_dir):
    """Reads a run folder into arrays; checks shapes and the summary fields it relies on."""
    summary = load_json(os.path.join(run_dir, "summary.json"))
    patterns = load_npy(os.path.join(run_dir, "patterns.npy"), "M x cells u8 patterns")
    histograms = load_npy(os.path.join(run_dir, "histograms.npy"), "M x bins u32 counts")
    if patterns.ndim != 2 or histograms.ndim != 2:
        raise FolderError(f"{run_dir}: patterns.npy and histograms.npy must be 2-D, got "
                          f"{patterns.shape} and {histograms.shape}")
    if patterns.shape[0] != histograms.shape[0]:
        raise FolderError(f"{run_dir}: patterns.npy has {patterns.shape[0]} rows but "
                          f"histograms.npy has {histograms.shape[0]}")
    if patterns.size and (patterns.max() > 1):
        raise FolderError(f"{run_dir}/patterns.npy: entries must be 0 or 1")
    sat_path = os.path.join(run_dir, "saturated.npy")
    if os.path.isfile(sat_path):
        flagged = load_npy(sat_path, "M u8 saturation flags").astype(bool)
        if flagged.shape != (patterns.shape[0],):
            raise FolderError(f"{sat_path}: has shape {flagged.shape} for "
                              f"{patterns.shape[0]} histograms")
    else:
        flagged = np.zeros(patterns.shape[0], dtype=bool)
    cells = patterns.shape[1]
    bins = histograms.shape[1]
    slices = []
    for s in summary.get("slices", []):
        missing = [f for f in SLICE_FIELDS if f not in s]
        if missing:
            raise FolderError(
                f"{run_dir}/summary.json: slice {s.get('index', '?')} lacks "
                f"{', '.join(missing)} (written by an r3dcgi without the peer check's fields; "
                f"run `r3dcgi reconstruct {run_dir}` again)")
        k = s["index"]
        if not (0 <= s["first_bin"] < s["end_bin"] <= bins):
            raise FolderError(f"{run_dir}/summary.json: slice {k} window "
                              f"[{s['first_bin']}, {s['end_bin']}) is outside 0..{bins}")
        flat = load_npy(os.path.join(run_dir, f"flat_{k}.npy"),
                        f"flat field of slice {k}; older r3dcgi folders lack it: run "
                        f"`r3dcgi reconstruct {run_dir}` again")
        if flat.shape != (cells,):
            raise FolderError(f"{run_dir}/flat_{k}.npy: has shape {flat.shape} for {cells} cells")
        slices.append({**s, "flat": flat.astype(np.float64)})
    return {
        "summary": summary,
        # Once, untimed: r3dcgi likewise packs its patterns once when it reads them.
        "x": patterns.astype(np.float64),
        "histograms": histograms,
        "flagged": flagged,
        "slices": slices,
    }


def slice_data(data, s):
    """The used patterns of slice s (a boolean mask) and their buckets."""
    window = data["histograms"][:, s["first_bin"]:s["end_bin"]]
    cap = s["saturation_counts"]
    used = ~data["flagged"]
    if cap is not None:
        used &= ~(window >= cap).any(axis=1)
    # Integer sums are exact; converting afterwards matches r3dcgi's f64 buckets bit for bit.
    bucket = window[used].sum(axis=1, dtype=np.uint64).astype(np.float64)
    return used, bucket


def estimate(data, s, method):
    """One slice's per-cell estimate and facts about it (used patterns, emptiness, rank)."""
    x_all = data["x"]
    n = x_all.shape[1]
    used, b = slice_data(data, s)
    m = int(used.sum())
    info = {"patterns_used": m, "empty": True, "rank": None, "modulated": 0}
    out = np.zeros(n)
    if m < 2:
        return out, info
    x = x_all if m == x_all.shape[0] else x_all[used]
    mean_b = b.mean()
    d = b - mean_b
    var_b = d @ d / m
    if not (var_b > 0.0) or np.sqrt(var_b) <= 1e-13 * abs(mean_b):
        return out, info
    lit = x.sum(axis=0)
    modulated = (lit > 0) & (lit < m)
    info["modulated"] = int(modulated.sum())
    if not modulated.any():
        return out, info
    info["empty"] = False
    flat = s["flat"]
    k = s["scale"]
    a = lit / m
    var_c = a * (1.0 - a)
    if method in ("gi", "dgi"):
        ok = (var_c > 0.0) & (flat > 0.0)
        g = d @ x
        if method == "gi":
            out[ok] = g[ok] / m / (var_c[ok] * flat[ok] * k)
        else:
            power = x @ flat
            mean_s = power.mean()
            cov_s = (power - mean_s) @ x
            window_bins = s["end_bin"] - s["first_bin"]
            signal = max(mean_b - s["floor_per_bin"] * window_bins, 0.0)
            ratio = signal / mean_s if mean_s > 0.0 else 0.0
            out[ok] = (g[ok] - ratio * cov_s[ok]) / m / (var_c[ok] * flat[ok] * k) + ratio / k
        return out, info
    gain = k * flat
    with np.errstate(invalid="ignore"):
        active = modulated & np.isfinite(gain) & (gain > 0.0)
    norm = np.sqrt(m * var_c[active])
    # Centring the columns eliminates the free offset exactly; unit columns fix which
    # least-squares solution a rank-deficient slice gets.
    a_c = (x[:, active] - a[active]) / norm
    u, _, rank, _ = np.linalg.lstsq(a_c, d, rcond=None)
    info["rank"] = int(rank)
    out[active] = u / norm / gain[active]
    return out, info


def reconstruct(data, method):
    return [estimate(data, s, method) for s in data["slices"]]


def timed(data, method, repeats):
    """Results of the last repeat and the median wall time of one reconstruction."""
    times = []
    results = None
    for _ in range(repeats):
        t = time.perf_counter()
        results = reconstruct(data, method)
        times.append(time.perf_counter() - t)
    return results, statistics.median(times)


def folder_method(summary):
    method = summary.get("method")
    if method in ("gi", "dgi"):
        return method
    if method == "cgls":
        if summary.get("cgls_stop") == "converged":
            return "lsq"
        raise FolderError(
            "the folder's cgls estimate stopped early (cgls_stop "
            f"{summary.get('cgls_stop')!r}); the least-squares check needs "
            "`r3dcgi reconstruct DIR --method cgls --cgls-stop converged --out DIR2`")
    raise FolderError(f"summary.json: method {method!r} has no reference (gi, dgi, converged cgls)")


def relative_error(ours, theirs):
    scale = np.max(np.abs(theirs)) if theirs.size else 0.0
    diff = np.max(np.abs(ours - theirs)) if theirs.size else 0.0
    if scale > 0.0:
        return float(diff / scale)
    return 0.0 if diff == 0.0 else float("inf")


def check(run_dir, data, results, tolerance):
    """Per-slice comparison with r3dcgi's cells_<k>.npy."""
    rows = []
    n = data["x"].shape[1]
    for s, (ours, info) in zip(data["slices"], results):
        k = s["index"]
        theirs = load_npy(os.path.join(run_dir, f"cells_{k}.npy"), f"r3dcgi's cells of slice {k}")
        if theirs.shape != (n,):
            raise FolderError(f"{run_dir}/cells_{k}.npy: has shape {theirs.shape} for {n} cells")
        err = relative_error(ours, theirs.astype(np.float64))
        problems = []
        if info["patterns_used"] != s["patterns_used"]:
            problems.append(f"uses {info['patterns_used']} patterns, r3dcgi {s['patterns_used']}")
        if info["empty"] != s["empty"]:
            problems.append(f"empty {info['empty']}, r3dcgi {s['empty']}")
        if not err <= tolerance:
            problems.append(f"relative error {err:.3e} > {tolerance:g}")
        rows.append({"index": k, "max_relative_error": err, "patterns_used": info["patterns_used"],
                     "empty": info["empty"], "rank": info["rank"],
                     "modulated_cells": info["modulated"], "ok": not problems,
                     "problems": problems})
    return rows


def finite_or_null(value):
    """JSON has no infinity: an infinite error (r3dcgi all zeros, the reference not) is null."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite_or_null(v) for v in value]
    return value


def main(argv=None):
    parser = argparse.ArgumentParser(
        description="numpy reference of r3dcgi's gi, dgi and least squares on a run folder")
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("--method", choices=METHODS + ("all",),
                        help="estimate to compute (default: all; with --check: the folder's)")
    parser.add_argument("--check", action="store_true",
                        help="compare with the folder's cells_<k>.npy; exit 1 beyond --tolerance")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=1,
                        help="timed repeats (the median is reported; default 1)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE,
                        help=f"largest relative error --check accepts (default {DEFAULT_TOLERANCE:g})")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if not (args.tolerance >= 0.0):
        parser.error("--tolerance must be a number >= 0")
    try:
        data = load_folder(args.run_dir)
        if args.check:
            own = folder_method(data["summary"])
            if args.method not in (None, own):
                raise FolderError(f"--check compares with the folder's own estimate, {own}; "
                                  f"--method {args.method} would compare different things")
            methods = [own]
        else:
            methods = list(METHODS) if args.method in (None, "all") else [args.method]
        report = {"run_dir": args.run_dir, "numpy": np.__version__, "repeats": args.repeats,
                  "tolerance": args.tolerance if args.check else None,
                  "cells": int(data["x"].shape[1]), "patterns": int(data["x"].shape[0]),
                  "methods": []}
        ok = True
        for method in methods:
            results, seconds = timed(data, method, args.repeats)
            entry = {"method": method, "seconds": seconds}
            if args.check:
                rows = check(args.run_dir, data, results, args.tolerance)
                entry["slices"] = rows
                entry["max_relative_error"] = max((r["max_relative_error"] for r in rows),
                                                  default=0.0)
                entry["ok"] = all(r["ok"] for r in rows)
                ok &= entry["ok"]
            else:
                entry["slices"] = [{"index": s["index"], "patterns_used": info["patterns_used"],
                                    "empty": info["empty"], "rank": info["rank"]}
                                   for s, (_, info) in zip(data["slices"], results)]
            report["methods"].append(entry)
        report["ok"] = ok
    except FolderError as e:
        sys.stderr.write(f"error: {e}\n")
        return 2
    except (MemoryError, np.linalg.LinAlgError) as e:
        sys.stderr.write(f"error: {args.run_dir}: the reconstruction failed: {e}\n")
        return 2
    if args.json:
        print(json.dumps(finite_or_null(report), indent=2, allow_nan=False))
    else:
        print(f"{args.run_dir}: {report['patterns']} patterns x {report['cells']} cells, "
              f"numpy {report['numpy']}")
        for entry in report["methods"]:
            print(f"  {entry['method']}: {entry['seconds'] * 1e3:.3f} ms "
                  f"(median of {args.repeats})")
            for r in entry["slices"]:
                line = f"    slice {r['index']}: {r['patterns_used']} patterns"
                if r["empty"]:
                    line += ", empty"
                if r.get("rank") is not None:
                    line += f", rank {r['rank']}"
                if "max_relative_error" in r:
                    line += f", max relative error {r['max_relative_error']:.3e}"
                    line += "" if r["ok"] else "  FAIL: " + "; ".join(r["problems"])
                print(line)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
