"""Build media are stored under content-addressed names: a build that fails leaves nothing a later build
could show, and a build shows exactly its own bytes whatever id it gets."""
from __future__ import annotations

from pathlib import Path

from simulator.people import write_pose_set


def _images_of(builder, build: dict) -> dict[str, bytes]:
    pid = build["stages"][0]["project_id"]
    tasks = builder.admin.get(f"/api/v1/projects/{pid}/tasks").json()
    items = tasks["tasks"]
    urls = {t["payload"]["image"]["url"] for t in items}
    return {u: builder.anon.get(u).content for u in urls}


def test_failed_build_leaves_no_media_and_ids_never_share_content(builder, tmp_path):
    root = Path(builder.settings.sources_root)
    write_pose_set(root / "a", 2, seed=1)
    write_pose_set(root / "b", 2, seed=2)
    # A build that fails after its images are copied (its gold file names unknown tasks).
    (root / "a" / "gold.json").write_text('{"no-such-task": {"angle_deg": 1.0}}')
    bad = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "a/keypoints.json",
                                                     "params": {"gold": "gold.json"}})
    assert bad.status_code == 422
    sets = builder.media_root / "sets"
    leftovers = [p for p in sets.iterdir() if p.name.startswith(".")] if sets.exists() else []
    assert leftovers == []
    first = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "b/keypoints.json"})
    assert first.status_code == 201, first.text
    shown = _images_of(builder, first.json())
    source_bytes = {p.read_bytes() for p in (root / "b" / "images").iterdir()}
    assert set(shown.values()) == source_bytes  # b's bytes, never a's
    for url in shown:
        assert "/media/sets/" in url and f"/builds/{first.json()['id']}/" not in url
    # The same source again: the same stored set; another source: another set.
    again = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "b/keypoints.json"})
    assert set(_images_of(builder, again.json())) == set(shown)
    other = builder.admin.post("/api/v1/builds", json={"recipe": "lsp-orientation", "source": "a/keypoints.json"})
    assert set(_images_of(builder, other.json())).isdisjoint(shown)
