"""Plain-JSON values from the numbers the package computes (numpy arrays and scalars, paths).

:func:`jsonable` is the one conversion used for every JSON file the package writes
(report.json, done.json, evaluation.json): numpy arrays become lists, numpy scalars Python
numbers, paths strings, and non-finite floats (NaN, +-inf) ``None``, so the text is strict JSON
(RFC 8259 has no NaN) that any reader accepts.  :func:`dumps` is ``json.dumps`` of that.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np


def jsonable(obj: Any) -> Any:
    """``obj`` with dicts, lists and tuples walked and every leaf a plain JSON value.

    numpy arrays -> (nested) lists, numpy scalars -> int / float / bool, ``os.PathLike`` -> str,
    NaN and +-inf -> None; dict keys that are not str / int / float / bool / None -> str.
    Other objects are returned as they are (``json.dumps`` then names their type).
    """
    if isinstance(obj, dict):
        return {_key(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def _key(k: Any) -> Any:
    if isinstance(k, np.generic):
        k = k.item()
    return k if k is None or isinstance(k, (str, int, float, bool)) else str(k)


def dumps(obj: Any, **kwargs: Any) -> str:
    """Strict JSON text of :func:`jsonable` (``obj``); keyword arguments go to ``json.dumps``."""
    return json.dumps(jsonable(obj), allow_nan=False, **kwargs)
