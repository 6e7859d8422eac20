"""Hostile strings in project names, instructions and task payloads render as text: no script runs."""
from __future__ import annotations

import pytest


def attack(tag: str) -> str:
    """Under 200 characters (the longest name a project may have)."""
    return (f'<img src=x id="pwn-{tag}" onerror="window.__xss=1;alert(1)">'
            f'</script><script id="pwn-s-{tag}">window.__xss=2;alert(2)</script>'
            f'"\'><svg id="pwn-v-{tag}" onload=alert(3)>{{{{7*7}}}}')


def _payloads() -> dict[str, dict]:
    image = {"url": "javascript:alert(4)", "width": 320, "height": 240}
    return {
        "pairwise_depth": {"image": image, "keypoints": [[10, 20], [30, 40], [50, 60]],
                           "keypoint_names": ["nose", attack("kp1"), attack("kp2")], "pair": [1, 2]},
        "portrait_reorder": {"subject_id": attack("subj"),
                             "portraits": [{"portrait_id": attack(f"p{i}"), "url": f"/media/p{i}.png"}
                                           for i in range(3)]},
        "coco_a_interactions": {"image": {**image, "url": "/media/a.png"},
                                "subject": {"ann_id": 1, "bbox": [10, 10, 100, 100]},
                                "candidates": [{"ann_id": 2, "category": attack("cat"), "bbox": [50, 50, 40, 40]}]},
    }


PROBE = """() => ({
    flag: window.__xss || null,
    elements: [...document.querySelectorAll('[id^="pwn-"]')].map(e => e.id),
    inlineHandlers: [...document.querySelectorAll('*')].filter(e => [...e.attributes].some(
        a => a.name.startsWith('on'))).map(e => e.outerHTML.slice(0, 80)),
})"""



@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.parametrize("kind", sorted(_payloads()))
def test_annotate_page_autoescapes_hostile_strings(live_server, browser, kind):
    r = live_server.admin.post("/api/v1/projects", json={
        "name": attack("name"), "kind": kind, "instructions": attack("instr") + " Do the task.",
        "config": {"completion_code": attack("code")}})
    assert r.status_code == 201, r.text
    pid = r.json()["id"]
    r = live_server.admin.post(f"/api/v1/projects/{pid}/tasks", json={"tasks": [{"payload": _payloads()[kind]}]})
    assert r.status_code == 201, r.text

    context = browser.new_context()
    page = context.new_page()
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    response = page.goto(f"{live_server.url}/annotate/{pid}?worker_id=x", wait_until="load")
    assert response.status == 200
    page.wait_for_timeout(500)  # let onerror/onload handlers fire if anything was injected
    # Reveal panels that render payload text late (not "report a problem", which leaves the page).
    for button in page.locator("button:visible:not([id^=report])").all()[:6]:
        try:
            button.click(timeout=500)
        except Exception:
            pass
    page.wait_for_timeout(300)
    injected = page.evaluate(PROBE)
    text = page.inner_text("body") + page.content()
    context.close()
    assert dialogs == [], f"a script ran: {dialogs}"
    assert injected == {"flag": None, "elements": [], "inlineHandlers": []}, injected
    # The hostile strings were shown, as text (so this test would see an injection).
    assert "pwn-instr" in text and "pwn-name" in text
    assert "{{7*7}}" in text  # data is never rendered as a template


@pytest.mark.browser
def test_the_probe_sees_an_injection_when_there_is_one(browser):
    """Control: the same attack, unescaped, is caught by the dialog listener and the DOM probe."""
    page = browser.new_page()
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    page.set_content(f"<html><body>{attack('ctl')}</body></html>")
    page.wait_for_timeout(300)
    injected = page.evaluate(PROBE)
    page.close()
    assert dialogs and injected["flag"] and "pwn-ctl" in injected["elements"] and injected["inlineHandlers"]
