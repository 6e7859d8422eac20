"""Helpers shared by test modules (importable because tests/ is on the pytest pythonpath)."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


# A valid pairwise_depth payload for service tests.
def depth_payload(i: int = 0) -> dict:
    return {
        "image": {"url": f"/media/im{i:04d}.png", "width": 100, "height": 200},
        "keypoints": [[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]],
        "keypoint_names": ["nose", "left_wrist", "right_wrist"],
        "pair": [1, 2],
    }


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
