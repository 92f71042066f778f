"""Under mpiexec -n 4: the zoom-in path over a flat slab with static and dynamic
balancing (samples cost); rank 0 prints the last static imbalance, the best
dynamic imbalance within 5 frames of the zoom stopping, and the largest
difference from the one-process images."""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import diaphane  # noqa: E402
from conftest import smooth_field  # noqa: E402
from diaphane.drivers import open_driver  # noqa: E402
from diaphane.model.paths import ZOOM_MOVING, camera_path  # noqa: E402
from diaphane.parallel.comm import world  # noqa: E402


def main() -> None:
    comm = world()
    vol = diaphane.Volume(smooth_field((128, 128, 12)))
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "ramp", 0.2)
    scenes = [diaphane.Scene(c, tf, 96, 96, early_termination=None)
              for c in camera_path("zoom-in", vol, diaphane.Camera.fit(vol, 30, 80))]
    result = {}
    err = 0.0
    for balance in ("static", "dynamic"):
        with open_driver(comm, vol, "sort-last", balance=balance, balance_cost="samples") as d:
            images = d.frames(scenes)
            imb = [r["imbalance_samples"] for r in d.records]
        result[balance] = imb
        if comm.rank == 0:
            for s, img in zip(scenes[::3], images[::3]):
                err = max(err, float(np.abs(img.rgba - diaphane.render(vol, scene=s).rgba).max()))
    if comm.rank == 0:
        print(f"static_last={result['static'][-1]:.3f} "
              f"dynamic_after={min(result['dynamic'][ZOOM_MOVING:ZOOM_MOVING + 5]):.3f} max_error={err:.3g}")


if __name__ == "__main__":
    main()
