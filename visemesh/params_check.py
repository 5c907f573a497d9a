"""Checks for the stages' Params: one `check_params` call in each Params' ``__post_init__``.

A value a stage cannot use (a count of 0 iterations, a negative radius, a share above 1, NaN, a
method its registry lacks, a string where a number goes) is refused when the Params is made,
with a ValueError naming the field, what it must be and what was given:
``neighbours must be an integer >= 1, got 0``. `pipeline.params.make_params` turns it into a
one-line ParamsError (exit 2) before anything runs.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Collection, Iterable, Mapping
from typing import Any

import numpy as np

# A field's annotation (a string, under `from __future__ import annotations`) -> the test its
# value must pass and how a message says it.
_TYPES = {
    "bool": (lambda v: isinstance(v, (bool, np.bool_)), "true or false"),
    "int": (
        lambda v: isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)),
        "an integer",
    ),
    "float": (
        lambda v: isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)),
        "a number",
    ),
    "str": (lambda v: isinstance(v, str), "text"),
    "tuple": (lambda v: isinstance(v, (tuple, list)), "a list"),
}


def check_params(
    params: Any,
    *,
    counts: Iterable[str] = (),
    non_negative: Iterable[str] = (),
    positive: Iterable[str] = (),
    fractions: Iterable[str] = (),
    ranges: Mapping[str, tuple[float, float]] | None = None,
    choices: Mapping[str, Collection[str]] | None = None,
) -> None:
    """Raise ValueError for the first field of ``params`` (a Params dataclass) it cannot hold.

    Every field must have its annotated type (bool, int, float, str, tuple) and every number in
    it must be finite. Then, by field name:

    counts       : integers >= 1 (iterations, neighbours, sizes).
    non_negative : numbers >= 0 (a 0 that means "off").
    positive     : numbers > 0 (lengths, tolerances).
    fractions    : numbers in [0, 1] (shares, probabilities).
    ranges       : name -> (low, high), inclusive.
    choices      : name -> the registry its value must be a key of (or a tuple of names).

    A rule on a tuple field (a schedule) applies to each of its numbers, and the tuple must not
    be empty.
    """
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        test = _TYPES.get(kind)
        if test and not test[0](value):
            raise ValueError(f"{f.name} must be {test[1]}, got {value!r}")
        items = value if isinstance(value, (tuple, list)) else (value,)
        for item in items:
            if isinstance(item, numbers.Real) and not math.isfinite(item):
                raise ValueError(f"{f.name} must be finite, got {value!r}")
    rules = (
        [
            (name, "an integer >= 1", lambda v: isinstance(v, numbers.Integral) and v >= 1)
            for name in counts
        ]
        + [(name, ">= 0", lambda v: v >= 0) for name in non_negative]
        + [(name, "> 0", lambda v: v > 0) for name in positive]
        + [(name, "in [0, 1]", lambda v: 0 <= v <= 1) for name in fractions]
        + [
            (name, f"in [{lo:g}, {hi:g}]", lambda v, lo=lo, hi=hi: lo <= v <= hi)
            for name, (lo, hi) in (ranges or {}).items()
        ]
    )
    for name, what, ok in rules:
        value = getattr(params, name)
        items = value if isinstance(value, (tuple, list)) else (value,)
        if not items:
            raise ValueError(f"{name} must be a non-empty list of numbers {what}, got {value!r}")
        for item in items:
            if not (
                isinstance(item, numbers.Real)
                and not isinstance(item, (bool, np.bool_))
                and ok(item)
            ):
                raise ValueError(f"{name} must be {what}, got {value!r}")
    for name, valid in (choices or {}).items():
        value = getattr(params, name)
        if value not in valid:
            raise ValueError(f"{name} must be one of {', '.join(map(repr, valid))}, got {value!r}")
