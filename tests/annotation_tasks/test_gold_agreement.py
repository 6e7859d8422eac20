"""Gold checks for answers that are measurements: angles within a tolerance, clicks close on the person's scale."""
from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from annotation_tasks import get_kind


@given(st.floats(0, 359.999), st.floats(-22.4, 22.4))
def test_orientation_gold_tolerates_small_errors_across_the_wrap(gold, error):
    agree = get_kind("orientation").answers_agree
    assert agree({"angle_deg": (gold + error) % 360}, {"angle_deg": gold})
    assert not agree({"angle_deg": (gold + 90) % 360}, {"angle_deg": gold})


def person(offset=0.0, absent=()):
    return {"keypoints": [[0.0, 0.0, 0] if i in absent else [100 + 10 * i + offset, 200 + 15 * i, 2]
                          for i in range(17)]}


def test_keypoints_gold_accepts_close_clicks_and_refuses_far_or_missing_ones():
    agree = get_kind("keypoints").answers_agree
    gold = person()
    assert agree(person(offset=2.0), gold)
    assert not agree(person(offset=80.0), gold)
    assert not agree(person(absent=range(12)), gold)  # most parts marked absent that gold has
    assert agree(person(absent=(3,)), person(absent=(3,)))
