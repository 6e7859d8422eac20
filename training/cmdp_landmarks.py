"""The 55-landmark CMDP layout and its anatomical groups: the one place that defines them.

Index ranges (0-based, in the order the landmarks appear in `cmdp.json`):

| group          | indices | count | points                                                           |
|----------------|---------|-------|------------------------------------------------------------------|
| `head_contour` | 0–11    | 12    | top of the head and hair line, temples, ears (outer head outline) |
| `face_contour` | 12–26   | 15    | jaw line from one ear lobe over the chin to the other             |
| `eyes`         | 27–38   | 12    | six per eye (corners, upper and lower lids)                       |
| `nose`         | 39–46   | 8     | bridge, tip, alae, nostrils                                       |
| `mouth`        | 47–54   | 8     | corners, upper and lower lip outer and inner midpoints            |

Exporters that write CMDP landmarks in another order must permute them into this one; the
ablation of `cmdp-distance` reads the groups from `LANDMARK_GROUPS` and nowhere else.
"""
from __future__ import annotations

N_LANDMARKS = 55

LANDMARK_GROUPS: dict[str, tuple[int, ...]] = {
    "head_contour": tuple(range(0, 12)),
    "face_contour": tuple(range(12, 27)),
    "eyes": tuple(range(27, 39)),
    "nose": tuple(range(39, 47)),
    "mouth": tuple(range(47, 55)),
}

assert sorted(i for g in LANDMARK_GROUPS.values() for i in g) == list(range(N_LANDMARKS))
