"""How long a worker must spend on a task of each kind: the page accepts no submission sooner and the
service flags a worker whose answer came sooner (a script, or Enter held down). Thresholds sit well
below an honest worker's time (the COCO-a and LSP studies report medians of several seconds a task), so
they catch answers nobody looked at, not quick people."""
from __future__ import annotations

# Active seconds on the task (time the page was visible and touched), per kind.
MIN_SECONDS_ON_TASK: dict[str, float] = {
    "pairwise_depth": 1.0,
    "orientation": 1.5,
    "coco_a_interactions": 1.5,
    "coco_a_actions": 2.5,
    "portrait_reorder": 3.0,
    "keypoints": 4.0,
}
DEFAULT_SECONDS = 1.0  # a kind without its own threshold


def min_seconds_on_task(kind: str, setting: float | None) -> float:
    """The threshold in force: the server's `min_seconds_on_task` when set (0 turns the rule off), else
    the kind's own."""
    if setting is not None:
        return max(0.0, float(setting))
    return MIN_SECONDS_ON_TASK.get(kind, DEFAULT_SECONDS)
