"""kls_fusion.io.json_safe: numpy values to strict JSON (NaN / inf -> null)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from kls_fusion.io.json_safe import dumps, jsonable

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
arrays = hnp.arrays(np.float64, hnp.array_shapes(max_dims=2, max_side=4), elements=floats)
leaves = st.one_of(floats, st.integers(-(2**40), 2**40), st.booleans(), st.none(), st.text(max_size=5),
                   arrays, floats.map(np.float64), st.integers(-1000, 1000).map(np.int32), st.booleans().map(np.bool_))
values = st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=4), st.tuples(kids, kids),
                                                     st.dictionaries(st.text(max_size=4), kids, max_size=4)),
                      max_leaves=20)


def _expected(obj):
    """The plain value a strict JSON reader should get back for ``obj``."""
    if isinstance(obj, dict):
        return {k: _expected(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_expected(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _expected(obj.tolist())
    if isinstance(obj, np.generic):
        return _expected(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


@given(values)
def test_any_nesting_of_numpy_values_gives_strict_json_with_the_same_numbers(obj) -> None:
    text = dumps(obj)  # allow_nan=False: raises on any NaN / inf left behind
    assert json.loads(text) == _expected(obj)
    json.loads(text, parse_constant=_refuse)  # no bare NaN / Infinity token (a string "NaN" is valid JSON)


def _refuse(token: str) -> None:
    raise AssertionError(f"non-standard JSON constant {token}")


def test_leaves_become_plain_python_types() -> None:
    out = jsonable({"a": np.arange(3, dtype=np.int64), "b": np.float32(1.5), "c": np.bool_(True),
                    "d": (np.nan, -np.inf, 2.0), "e": Path("/x/y"), np.int64(3): "key"})
    assert out == {"a": [0, 1, 2], "b": 1.5, "c": True, "d": [None, None, 2.0], "e": "/x/y", 3: "key"}
    assert type(out["a"][0]) is int and type(out["b"]) is float and type(out["c"]) is bool


def test_matrix_with_nan_inside_an_array_is_nulled() -> None:
    assert json.loads(dumps({"m": np.array([[1.0, np.nan], [np.inf, 4.0]])})) == {"m": [[1.0, None], [None, 4.0]]}


def test_unknown_objects_are_reported_by_json() -> None:
    with pytest.raises(TypeError, match="object"):
        dumps({"x": object()})
