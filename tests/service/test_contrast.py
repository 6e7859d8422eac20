"""WCAG AA contrast of what the stylesheets draw for focus and status: focus rings at 3:1 or more against
the surfaces they sit on (non-text contrast), badge text at 4.5:1 on its tint."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

STATIC = Path(__file__).resolve().parents[2] / "app" / "static"
ANNOTATE = (STATIC / "css" / "annotate.css").read_text()
CONSOLE = (STATIC / "admin" / "console.css").read_text()


def luminance(hex_colour: str) -> float:
    h = hex_colour.lstrip("#")
    if len(h) == 3:
        h = "".join(c * 2 for c in h)
    channels = [int(h[i:i + 2], 16) / 255 for i in (0, 2, 4)]
    linear = [c / 12.92 if c <= 0.03928 else ((c + 0.055) / 1.055) ** 2.4 for c in channels]
    return 0.2126 * linear[0] + 0.7152 * linear[1] + 0.0722 * linear[2]


def contrast(a: str, b: str) -> float:
    hi, lo = sorted((luminance(a), luminance(b)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


def variable(css: str, name: str) -> str:
    return re.search(rf"{name}:\s*(#[0-9a-fA-F]{{3,6}})", css).group(1)


def test_the_annotator_focus_ring_stands_out_on_every_surface():
    rule = re.search(r"button:focus-visible, \[tabindex\]:focus-visible[^{]*\{([^}]*)\}", ANNOTATE).group(1)
    ring = variable(ANNOTATE, "--focus") if "var(--focus)" in rule else re.search(r"solid (#\w+)", rule).group(1)
    inner = re.search(r"box-shadow: 0 0 0 2px (#\w+)", rule).group(1)
    light = [variable(ANNOTATE, n) for n in ("--bg", "--card")] + ["#ffffff", "#eef1f5"]
    dark = ["#11151c", "#222a36"]  # the stage and the reorder strip
    for surface in light:
        assert contrast(ring, surface) >= 3, (ring, surface)
    for surface in dark:  # the white inner ring carries the contrast there
        assert contrast(inner, surface) >= 3 and contrast(ring, inner) >= 3, (ring, inner, surface)
    topbar = re.search(r"\.topbar button:focus-visible \{ outline-color: var\((--[\w-]+)\)", ANNOTATE).group(1)
    assert contrast(variable(ANNOTATE, topbar), "#1f2a44") >= 3


@pytest.mark.parametrize("status", ["active", "paused", "failed"])
def test_console_status_badges_are_readable(status):
    rule = re.search(rf"\.status-{status}[^{{]*\{{([^}}]*)\}}", CONSOLE).group(1)
    background = re.search(r"background: (#\w+)", rule).group(1)
    colour = re.search(r"color: (#\w+)", rule).group(1)
    assert contrast(colour, background) >= 4.5, (status, colour, background)


def test_the_console_focus_ring_stands_out():
    rule = re.search(r"a:focus-visible[^{]*\{([^}]*)\}", CONSOLE).group(1)
    ring = re.search(r"solid (#\w+)", rule).group(1)
    for surface in ("#ffffff", variable(CONSOLE, "--bg")):
        assert contrast(ring, surface) >= 3
    topbar = re.search(r"\.topbar a:focus-visible[^{]*\{ outline-color: (#\w+)", CONSOLE).group(1)
    assert contrast(topbar, "#1d2330") >= 3


@pytest.mark.parametrize("selector", [r"\.flag ", r"\.flag-suspicious", r"\.flag-too_fast", r"\.worker-id \.esc",
                                      r"\.warning"])
def test_console_flags_escapes_and_warnings_are_readable(selector):
    rule = re.search(rf"{selector}\s*\{{([^}}]*)\}}", CONSOLE).group(1)
    background = re.search(r"background: (#\w+)", rule).group(1)
    colour = re.search(r"(?<![-\w])color: (#\w+)", rule).group(1)
    assert contrast(colour, background) >= 4.5, (selector, colour, background)
