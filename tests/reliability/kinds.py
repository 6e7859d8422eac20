"""One valid task of every kind, a valid answer, and answers each kind must refuse (for the hostile tests)."""
from __future__ import annotations

IMAGE = {"url": "/media/a.png", "width": 640, "height": 480}

VALID = {
    "pairwise_depth": (
        {"image": IMAGE, "keypoints": [[10, 20], [30, 40], [50, 60]], "keypoint_names": ["nose", "l", "r"],
         "pair": [1, 2]},
        {"closer": 1},
    ),
    "orientation": ({"image": IMAGE, "bbox": [10, 10, 100, 200]}, {"angle_deg": 359.5}),
    "portrait_reorder": (
        {"subject_id": "s1", "portraits": [{"portrait_id": f"p{i}", "url": f"/media/p{i}.jpg"} for i in range(7)]},
        {"order": [f"p{i}" for i in (3, 0, 6, 1, 5, 2, 4)]},
    ),
    "coco_a_interactions": (
        {"image": IMAGE, "subject": {"ann_id": 1, "bbox": [10, 10, 100, 200]},
         "candidates": [{"ann_id": 101, "category": "cup", "bbox": [50, 50, 20, 20]},
                        {"ann_id": 102, "category": "person", "bbox": [200, 40, 90, 300]}]},
        {"occluded": False, "interactions": [102]},
    ),
    "coco_a_actions": (
        {"image": IMAGE, "subject": {"ann_id": 1, "bbox": [10, 10, 100, 200]}, "object": None},
        {"visual_actions": [92], "adverbs": [1]},
    ),
}

P7 = [f"p{i}" for i in range(7)]

INVALID = {
    "pairwise_depth": [
        {"closer": 2}, {"closer": -1}, {"closer": 0.5}, {"closer": None}, {"closer": [0]}, {"closer": "left"},
        {}, {"closer": 1, "sure": True}, [], "0", 1,
    ],
    "orientation": [
        {"angle_deg": 360}, {"angle_deg": 360.0001}, {"angle_deg": -0.001}, {"angle_deg": 720},
        {"angle_deg": -90}, {"angle_deg": 1e308}, {"angle_deg": "north"}, {"angle_deg": None}, {},
        {"angle_deg": [90]}, {"angle_deg": 90, "confidence": 1},
    ],
    "portrait_reorder": [
        {"order": P7[:-1]},  # one missing
        {"order": P7 + ["p7"]},  # one extra, not in the task
        {"order": P7[:-1] + ["p0"]},  # duplicate
        {"order": P7[:-1] + ["zz"]},  # unknown id
        {"order": []}, {"order": [0, 1, 2, 3, 4, 5, 6]}, {"order": "p0,p1"}, {"order": None}, {},
        {"order": P7 * 2},
    ],
    "coco_a_interactions": [
        {"occluded": False, "interactions": [999]},  # not among the candidates
        {"occluded": False, "interactions": [101, 101]},  # duplicate
        {"occluded": False, "interactions": [1]},  # the subject itself
        {"occluded": True, "interactions": [101]},  # occluded needs an empty list
        {"occluded": "maybe", "interactions": []}, {"occluded": False, "interactions": ["cup"]},
        {"occluded": False, "interactions": 101}, {"interactions": [101], "why": "x"},
    ],
    "coco_a_actions": [
        {"visual_actions": [99999], "adverbs": [1]},  # not a Visual VerbNet id
        {"visual_actions": [92, 92], "adverbs": [1]},  # duplicate
        {"visual_actions": [24], "adverbs": [1]},  # a pair-only action for a subject alone
        {"visual_actions": [92], "adverbs": []},  # the emotion adverb is missing
        {"visual_actions": [92], "adverbs": [1, 2]},  # two emotions
        {"visual_actions": [92], "adverbs": [1, 8]},  # a location adverb for a subject alone
        {"visual_actions": ["run"], "adverbs": [1]}, {"visual_actions": 92, "adverbs": [1]},
        {"visual_actions": [92], "adverbs": [1], "object": 3},
    ],
}
