"""The compiler's flags by source size: a function expanded to scalar expressions is megabytes of
C, which GCC at -O2 takes minutes over; it is compiled at -O1, everything else at -O2."""

from __future__ import annotations

from controller_service.compiled import FLAGS, LARGE_SOURCE_BYTES, _flags


def test_large_sources_are_compiled_at_o1_and_the_rest_as_before() -> None:
    assert FLAGS[0] == "-O2"
    assert _flags(b"x" * LARGE_SOURCE_BYTES) == FLAGS
    large = _flags(b"x" * (LARGE_SOURCE_BYTES + 1))
    assert large[0] == "-O1" and large[1:] == FLAGS[1:]
