"""The body checks' shortcuts (app/middleware.py) decide exactly as the full checks they skip."""
from __future__ import annotations

import json

from hypothesis import assume, given, settings
from hypothesis import strategies as st

from app.middleware import json_depth_exceeds, json_value_problem, parsed_value_problem

# Strings with the characters that matter: quotes, backslashes, NUL, lone surrogates, digits and e/E,
# and the words NaN / Infinity inside them.
text = st.lists(st.sampled_from(list('a"\\\x00\ud800\udfffeE019 é') + ["NaN", "Infinity"]),
                max_size=8).map("".join)
numbers = st.one_of(st.integers(-10**400, 10**400), st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([1e308, 1.7976931348623157e308, 5e-324, 1e-400]))
values = st.recursive(st.one_of(st.none(), st.booleans(), numbers, text),
                      lambda inner: st.one_of(st.lists(inner, max_size=4),
                                              st.dictionaries(text, inner, max_size=4)),
                      max_leaves=12)


def _encode(value, ensure_ascii: bool) -> bytes:
    return json.dumps(value, ensure_ascii=ensure_ascii, allow_nan=True).encode("utf-8", "surrogatepass")


@settings(max_examples=400, deadline=None)
@given(values, st.booleans())
def test_value_shortcut_agrees_with_the_full_walk(value, ensure_ascii):
    body = _encode(value, ensure_ascii)
    try:
        body.decode("utf-8")
    except UnicodeDecodeError:
        assume(False)  # refused as 400 before this check runs (raw surrogates are not UTF-8)
    assert json_value_problem(body) == parsed_value_problem(body)


@settings(max_examples=200, deadline=None)
@given(values, st.integers(1, 6))
def test_depth_shortcut_agrees_with_the_scan(value, limit):
    body = _encode(value, True)

    def depth(v) -> int:
        if isinstance(v, list):
            return 1 + max((depth(x) for x in v), default=0)
        if isinstance(v, dict):
            return 1 + max((depth(x) for x in v.values()), default=0)
        return 0

    assert json_depth_exceeds(body, limit) == (depth(value) > limit)


def test_the_problems_are_still_found():
    assert "NaN" in json_value_problem(b'{"a": NaN}')
    assert "finite" in json_value_problem(b'{"a": 1e999}')
    assert "finite" in json_value_problem(b'[' + b"9" * 400 + b'.5]')
    assert "NUL" in json_value_problem(b'{"a": "x\\u0000"}')
    assert "surrogate" in json_value_problem(b'{"a": "\\ud800"}')
    assert json_value_problem(b'{"token": "3e123NaNInfinity", "n": 1.5e10}') is None
