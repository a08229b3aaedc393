"""Rebuild the golden MCAP files in fixtures/mcap/ (run deliberately, then review the diff).

    python scripts/make_mcap_fixtures.py

``tiny_ros2.mcap``: 3 frames of 16x12 written by ``graspaudit.sources.mcap.write_mcap``
(rgb8, 32FC1 depth with a NaN hole, CameraInfo, a ``hand`` and an ``instances`` mask, ground
truth with one grasp rectangle and a pose). tests/test_mcap.py reads it back and compares it
with :func:`tiny_observations`, so a change that stops old recordings reading fails there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from graspaudit.observation import Intrinsics, Observation

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "mcap"
START_NS = 1_700_000_000_000_000_000
H, W = 12, 16


def tiny_observations() -> list[Observation]:
    """The frames in ``tiny_ros2.mcap``: closed-form patterns, no random numbers."""
    out = []
    rows, cols = np.mgrid[0:H, 0:W]
    for i in range(3):
        rgb = np.stack([(rows * 16 + i) % 256, (cols * 13 + 2 * i) % 256, (rows * cols + 7 * i) % 256],
                       axis=-1).astype(np.uint8)
        depth = (0.5 + 0.01 * rows + 0.001 * cols + 0.1 * i).astype(np.float32)
        depth[0, 0] = np.nan
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, 0.0, 0.6]
        rect = np.array([[2.0, 3.0], [2.0, 9.0], [6.0, 9.0], [6.0, 3.0]]) + i
        out.append(Observation(
            rgb, depth, Intrinsics(20.0, 20.5, 7.5, 5.5, W, H), pose,
            masks={"hand": (cols > 10 - i), "instances": (rows // 4 + 1).astype(np.int32)},
            ground_truth={"grasp_rectangles": [rect], "object": "cube", "frame": i},
            meta={"source": "synthetic", "frame": i}))
    return out


def main() -> None:
    from graspaudit.sources.mcap import write_mcap

    FIXTURES.mkdir(parents=True, exist_ok=True)
    summary = write_mcap(tiny_observations(), FIXTURES / "tiny_ros2.mcap", fps=30.0, start_time_ns=START_NS)
    print(f"wrote {summary['path']} ({summary['bytes']} bytes, {summary['frames']} frames)")


if __name__ == "__main__":
    main()
