"""A stand-in for rclpy-generated message classes (no ROS install here).

Generated from the Jazzy field definitions of rosbags, with the checks that
rosidl_generator_py's property setters make: every field optional in ``__init__``;
``float`` fields need a float, integer fields a (non-bool) int, ``byte`` a 1-length bytes;
fixed numeric arrays are numpy arrays of the exact dtype and size; unbounded numeric
sequences are ``array.array`` (a numpy array is rejected: it is not a ``Sequence``);
nested messages must be instances of the nested class.  Used to prove that the adapters
and builders work on rclpy-shaped classes.
"""
from __future__ import annotations

import array
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype

from msg_adapters.typesys import jazzy_typestore

_INT = {"int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64", "char", "octet"}
_FLOAT = {"float32", "float64"}
_CODE = {"float64": "d", "float32": "f", "uint8": "B", "int8": "b", "int16": "h", "uint16": "H",
         "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q"}
_NP = {"float64": np.float64, "float32": np.float32, "uint8": np.uint8, "int8": np.int8, "int16": np.int16,
       "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64}


class FakeRclpyTypes(Mapping[str, Any]):
    """Message type name -> rclpy-like class, built on demand."""

    def __init__(self) -> None:
        self._classes: dict[str, type] = {}

    def __getitem__(self, name: str) -> type:
        if name not in self._classes:
            fielddefs = jazzy_typestore().fielddefs
            if name not in fielddefs:
                raise KeyError(name)
            self._classes[name] = _make_class(name, fielddefs[name][1], self)
        return self._classes[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._classes)

    def __len__(self) -> int:
        return len(self._classes)


def _check_base(typ: str, value: Any, field: str) -> Any:
    if typ in _FLOAT:
        assert isinstance(value, float), f"The '{field}' field must be of type 'float'"
    elif typ in _INT:
        assert isinstance(value, int) and not isinstance(value, bool), f"The '{field}' field must be of type 'int'"
    elif typ == "bool":
        assert isinstance(value, bool), f"The '{field}' field must be of type 'bool'"
    elif typ == "string":
        assert isinstance(value, str), f"The '{field}' field must be of type 'str'"
    elif typ == "byte":
        assert isinstance(value, bytes) and len(value) == 1, f"The '{field}' field must be of type 'bytes'"
    return value


def _default(desc: Any, types: FakeRclpyTypes) -> Any:
    node, sub = desc
    if node == Nodetype.BASE:
        typ = sub[0]
        defaults = {"bool": False, "string": "", "byte": b"\x00"}
        return 0.0 if typ in _FLOAT else defaults.get(typ, 0)
    if node == Nodetype.NAME:
        return types[sub]()
    (inner, length) = sub
    if node == Nodetype.ARRAY and inner[0] == Nodetype.BASE and inner[1][0] in _NP:
        return np.zeros(length, dtype=_NP[inner[1][0]])
    if node == Nodetype.SEQUENCE and inner[0] == Nodetype.BASE and inner[1][0] in _CODE:
        return array.array(_CODE[inner[1][0]])
    return []


def _check(desc: Any, value: Any, field: str, types: FakeRclpyTypes) -> Any:
    node, sub = desc
    if node == Nodetype.BASE:
        return _check_base(sub[0], value, field)
    if node == Nodetype.NAME:
        assert isinstance(value, types[sub]), f"The '{field}' field must be a sub message of type '{sub}'"
        return value
    (inner, length) = sub
    if inner[0] == Nodetype.BASE and inner[1][0] in _NP:
        typ = inner[1][0]
        if node == Nodetype.ARRAY:
            if isinstance(value, np.ndarray):
                assert value.dtype == _NP[typ] and value.size == length, f"The '{field}' numpy array is wrong"
                return value
            assert isinstance(value, Sequence) and len(value) == length
            return np.array(value, dtype=_NP[typ])
        if isinstance(value, array.array):
            assert value.typecode == _CODE[typ], (
                f"The '{field}' array.array() must have the type code of '{_CODE[typ]}'"
            )
            return value
        assert isinstance(value, Sequence) and not isinstance(value, str), (
            f"The '{field}' field must be a set or sequence of '{typ}' values"
        )
        for v in value:
            _check_base(typ, v, field)
        return array.array(_CODE[typ], value)
    assert isinstance(value, Sequence) and not isinstance(value, str), f"The '{field}' field must be a sequence"
    for v in value:
        _check(inner, v, field, types)
    return list(value)


def _make_class(name: str, fields: list[tuple[str, Any]], types: FakeRclpyTypes) -> type:
    names = [f for f, _ in fields]
    descs = dict(fields)

    def __init__(self: Any, **kwargs: Any) -> None:
        unknown = set(kwargs) - set(names)
        assert not unknown, f"Invalid arguments passed to constructor: {', '.join(sorted(unknown))}"
        for f in names:
            setattr(self, f, kwargs[f] if f in kwargs else _default(descs[f], types))

    ns: dict[str, Any] = {"__slots__": tuple("_" + f for f in names), "__init__": __init__}
    for f in names:
        def getter(self: Any, _f: str = f) -> Any:
            return getattr(self, "_" + _f)

        def setter(self: Any, value: Any, _f: str = f) -> None:
            setattr(self, "_" + _f, _check(descs[_f], value, _f, types))

        ns[f] = property(getter, setter)
    return type(name.split("/")[-1], (), ns)
