"""Sweeps the sampling ratio on a running daemon and plots image quality and acquisition time.

    r3dcgi serve --backend sim &                 # with R3DCGI_TOKEN set, in another shell
    python examples/python/sampling_sweep.py --out sweep.png

Each point is one run (Cartesian 32 x 32 by default). SNR is the mean over the run's slices
that the simulator could compare with the scene's truth; acquisition time is the summary's
``timings.simulate_s`` (with ``--sim-timing fast`` that is CPU time; ``realistic`` gives the
rig's time). Needs ``pip install "./clients/python[examples]"``.
"""

from __future__ import annotations

import argparse
import math
import statistics

import matplotlib

matplotlib.use("Agg")  # a file, not a window: runs the same over ssh and in CI
import matplotlib.pyplot as plt  # noqa: E402

import r3dcgi  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default=r3dcgi.DEFAULT_URL)
    parser.add_argument("--ratios", default="0.25,0.5,1,2,4", help="comma-separated")
    parser.add_argument("--method", default="tv", choices=r3dcgi.METHODS)
    parser.add_argument("--cells", type=int, default=32, help="side of the Cartesian grid")
    parser.add_argument("--pulses", type=int, default=10, help="pulses per pattern")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    parser.add_argument("--out", default="sampling_sweep.png")
    args = parser.parse_args()

    ratios = [float(r) for r in args.ratios.split(",")]
    snr, seconds = [], []
    with r3dcgi.Client(args.url) as client:
        for ratio in ratios:
            run = client.start_run(
                r3dcgi.cartesian(args.cells, args.cells),
                sampling_ratio=ratio,
                method=args.method,
                pulses_per_pattern=args.pulses,
            )
            run.wait(timeout=args.timeout)
            if run.state != "succeeded":
                raise SystemExit(f"run {run.id} ended {run.state}: {run.error}")
            summary = run.summary or {}
            values = [s["snr_db"] for s in summary.get("slices", []) if s.get("snr_db") is not None]
            snr.append(statistics.fmean(values) if values else math.nan)
            seconds.append(float(summary.get("timings", {}).get("simulate_s", math.nan)))
            print(
                f"ratio {ratio:g}: {run.id}  snr {snr[-1]:.1f} dB  acquisition {seconds[-1]:.2f} s"
            )

    fig, left = plt.subplots(figsize=(7, 4.5))
    left.plot(ratios, snr, "o-", color="tab:blue")
    left.set_xscale("log", base=2)
    left.set_xlabel("sampling ratio (patterns per cell)")
    left.set_ylabel("mean SNR over slices (dB)", color="tab:blue")
    right = left.twinx()
    right.plot(ratios, seconds, "s--", color="tab:orange")
    right.set_ylabel("acquisition time (s)", color="tab:orange")
    left.set_title(
        f"{args.method}, {args.cells} x {args.cells} cells, {args.pulses} pulses per pattern"
    )
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
