"""key_matches (a compiled pattern per key expression) against a recursive matcher."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from dispatcher.transport import key_matches

CHUNKS = st.sampled_from(["a", "b", "a.b", "x-1", "*", "**"])
CONCRETE = st.sampled_from(["a", "b", "a.b", "x-1", "aXb", "c"])


def oracle(pattern: list[str], chunks: list[str]) -> bool:
    """``*`` matches one chunk, ``**`` zero or more; anything else itself."""
    if not pattern:
        return not chunks
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        return any(oracle(rest, chunks[i:]) for i in range(len(chunks) + 1))
    return bool(chunks) and head in ("*", chunks[0]) and oracle(rest, chunks[1:])


@given(st.lists(CHUNKS, min_size=1, max_size=5), st.lists(CONCRETE, min_size=1, max_size=5))
def test_key_matches_the_recursive_rules(expr: list[str], key: list[str]) -> None:
    assert key_matches("/".join(expr), "/".join(key)) == oracle(expr, key)


def test_dots_are_literal() -> None:
    assert not key_matches("mine/a.b", "mine/aXb") and key_matches("mine/a.b", "mine/a.b")
