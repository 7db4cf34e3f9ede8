"""NamedTuples as numpy records: how named values cross into and out of compiled kernels.

numba takes NamedTuples, but it checks their type on every call (each field is inspected); a
one-element structured array is checked once as a whole, and numba reads and writes
its fields by name (``params[0].alpha``). So a kernel's options and statistics are NamedTuples on
the Python side and records at the call: :func:`record` encodes, :func:`from_record` decodes,
with the dtype derived from the NamedTuple's annotations (:func:`dtype_of`).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, TypeVar, get_type_hints

import numpy as np

T = TypeVar("T", bound=NamedTuple)

_KINDS = {float: "f8", int: "i8", bool: "?"}


@functools.cache
def dtype_of(cls: type) -> np.dtype:
    """The aligned structured dtype of a NamedTuple class whose fields are float, int or bool."""
    hints = get_type_hints(cls)
    try:
        fields = [(name, _KINDS[hints[name]]) for name in cls._fields]  # type: ignore[attr-defined]
    except KeyError as exc:
        raise TypeError(f"{cls.__name__}: only float, int and bool fields map to a record") from exc
    return np.dtype(fields, align=True)


def record(value: NamedTuple) -> np.ndarray:
    """A one-element structured array holding ``value``'s fields.

    Treat it as read-only (numba's dispatcher checks a writable array's type faster, so it is not
    marked read-only).
    """
    out = np.zeros(1, dtype=dtype_of(type(value)))
    for name, field in zip(value._fields, value, strict=True):
        out[0][name] = field
    return out


def empty_record(cls: type) -> np.ndarray:
    """A writable one-element structured array for a kernel to fill (:func:`from_record`)."""
    return np.zeros(1, dtype=dtype_of(cls))


def from_record(cls: type[T], rec: np.ndarray) -> T:
    """The NamedTuple ``cls`` with the fields of ``rec[0]`` (Python floats, ints and bools)."""
    row = rec[0]
    values: list[Any] = [row[name].item() for name in cls._fields]
    return cls(*values)
