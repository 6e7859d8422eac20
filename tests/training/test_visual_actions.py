import json

import numpy as np
import pytest

from training.readers import load_cocoa
from training.synthetic import power_law_counts, write_cocoa_export
from training.visual_actions import (
    combination_counts,
    count_statistics,
    loglog_histogram_slope,
    power_law_exponent,
    query,
)


@pytest.mark.parametrize("alpha", [2.5, 3.0, 3.5])
def test_planted_power_law_exponent_is_recovered(alpha):
    counts = power_law_counts(145, alpha, 10)
    fit = power_law_exponent(counts, x_min=10)
    assert abs(fit["alpha"] - alpha) < 0.25
    assert abs(loglog_histogram_slope(power_law_counts(2000, alpha, 10))["slope"] + alpha) < 0.4


def _export(tmp_path, vvn, records, interactions=None):
    (tmp_path / "cocoa.json").write_text(json.dumps({"annotations": records}))
    (tmp_path / "visual_verbnet.json").write_text(json.dumps(vvn))
    if interactions is not None:
        (tmp_path / "interactions.json").write_text(json.dumps(interactions))
    return load_cocoa(tmp_path)


def _ids(vvn, *names):
    by = {a["name"]: a["id"] for a in vvn["visual_actions"] + vvn["visual_adverbs"]}
    return [by[n] for n in names]


def test_counts_per_action_category_object_and_level(tmp_path, vvn_vocabulary):
    ride, hold, happy, above, full = _ids(vvn_vocabulary, "ride", "hold", "happiness", "above", "full_contact")
    rec = lambda i, subj, obj, acts, advs: {"id": i, "image_id": 1, "subject_id": subj, "object_id": obj,  # noqa
                                            "visual_actions": acts, "visual_adverbs": advs}
    level1 = [rec(1, 10, -1, [], [happy]), rec(2, 10, 77, [ride, hold], [above, full]), rec(3, 11, 78, [hold], [])]
    level2 = [rec(2, 10, 77, [ride], [above])]
    data = _export(tmp_path, vvn_vocabulary, {"1": level1, "2": level2, "3": []},
                   {"subjects": [{"subject_id": 10, "objects": [{"object_id": 77, "category": "horse"}]}]})
    from training.visual_actions import object_categories
    cats = object_categories(data, None)
    assert cats == {77: "horse"}
    stats = count_statistics(data, cats, level=1)
    assert stats["per_action"]["ride"] == 1 and stats["per_action"]["hold"] == 2
    assert sum(stats["per_action"].values()) == 3
    category_of = {a["name"]: a["category"] for a in vvn_vocabulary["visual_actions"]}
    assert stats["per_action_category"][category_of["hold"]] >= 2
    assert stats["per_object_category"] == {"(none: subject alone)": 1, "horse": 1, "(unknown category)": 1}
    assert stats["per_agreement_level"]["2"]["records"] == 1 and stats["per_agreement_level"]["3"]["records"] == 0
    assert stats["per_adverb"]["happiness"] == 1

    # query joins the subject's emotion onto its interactions
    found = query(data, actions=["ride"], emotion=["happiness"], location=["above"], distance=["full_contact"])
    assert [r["id"] for r in found] == [2] and found[0]["subject_emotions"] == [happy]
    assert query(data, actions=["hold"], emotion=["happiness"]) == found
    assert [r["id"] for r in query(data, actions=["hold"])] == [2, 3]
    assert query(data, actions=["ride"], level=2, emotion=["happiness"]) == []  # no solo record at level 2
    combos = combination_counts(data)
    assert combos[("ride", "happiness", "above", "full_contact")] == 1
    assert combos[("hold", None, None, None)] == 1
    with pytest.raises(ValueError, match="unknown action 'teleport'"):
        query(data, actions=["teleport"])
    with pytest.raises(ValueError, match="not emotion"):
        query(data, emotion=["above"])


@pytest.mark.slow  # trains a model: ~2.5 s of CPU
def test_object_categories_from_a_coco_file(tmp_path, vvn_vocabulary, run_hook):
    export = write_cocoa_export(tmp_path / "e", vvn_vocabulary, seed=1)
    records = load_cocoa(export).levels[1]
    objects = sorted({r["object_id"] for r in records if r["object_id"] != -1})
    coco = {"categories": [{"id": 1, "name": "person"}, {"id": 37, "name": "sports ball"}],
            "annotations": [{"id": o, "category_id": 37 if o % 2 else 1} for o in objects]}
    (tmp_path / "instances.json").write_text(json.dumps(coco))
    code, metrics = run_hook(["visual-actions", "--export", str(export), "--out", str(tmp_path / "out"),
                              "--coco", str(tmp_path / "instances.json"), "--query-actions", "hold"])
    assert code == 0
    per_object = metrics["counts"]["per_object_category"]
    assert per_object["sports ball"] == sum(1 for r in records if r["object_id"] != -1 and r["object_id"] % 2)
    assert "(unknown category)" not in per_object
    matches = json.loads((tmp_path / "out" / "query.json").read_text())
    hold = [a["id"] for a in vvn_vocabulary["visual_actions"] if a["name"] == "hold"][0]
    assert len(matches) == metrics["query"]["n_matches"] == sum(hold in r["visual_actions"] for r in records)


@pytest.mark.slow  # trains and plots: ~3 s of CPU
def test_cli_on_a_planted_heavy_tail(tmp_path, vvn_vocabulary, run_hook):
    export = write_cocoa_export(tmp_path / "e", vvn_vocabulary, alpha=3.0, x_min=10)
    code, metrics = run_hook(["visual-actions", "--export", str(export), "--out", str(tmp_path / "out"),
                              "--x-min", "10"])
    assert code == 0
    assert abs(metrics["heavy_tail"]["mle"]["alpha"] - 3.0) < 0.3
    counts = np.array(list(metrics["counts"]["per_action"].values()))
    assert metrics["heavy_tail"]["n_actions_over_100"] == int((counts > 100).sum())
    levels = metrics["counts"]["per_agreement_level"]
    assert levels["1"]["records"] >= levels["2"]["records"] >= levels["3"]["records"]
    assert {"heavy_tail.png", "action_counts.png"} <= set(metrics["plots"])
