"""Three acquisitions with Bluesky's ``count`` and the r3dcgi detector.

    r3dcgi serve --backend sim &                 # with R3DCGI_TOKEN set, in another shell
    python examples/python/bluesky_count.py

Prints, per acquisition, the run and the depth of every slice it found. Needs
``pip install "./clients/python[bluesky]"``.
"""

from __future__ import annotations

import argparse

import numpy as np
from bluesky import RunEngine
from bluesky.plans import count
from ophyd_async.core import init_devices

from r3dcgi.bluesky import R3dcgiDetector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:7878")
    parser.add_argument("--num", type=int, default=3)
    args = parser.parse_args()

    RE = RunEngine()
    with init_devices():
        det = R3dcgiDetector(
            args.url,
            layout={"kind": "cartesian", "cols": 32, "rows": 32},
            sampling_ratio=1.0,
            method="tv",
            pulses_per_pattern=10,
        )

    def show(name: str, doc: dict) -> None:
        if name == "event":
            data = doc["data"]
            n = data["det-slices"]
            depths = ", ".join(f"{d:.2f}" for d in np.asarray(data["det-slice_depth"])[:n])
            print(
                f"{data['det-run_id']}: {n} slices at {depths} m, "
                f"{data['det-patterns']} patterns in {data['det-acquisition_time']:.2f} s"
            )

    RE(count([det], num=args.num), show)


if __name__ == "__main__":
    main()
