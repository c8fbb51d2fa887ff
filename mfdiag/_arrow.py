"""Arrow arrays to and from numpy and Python rows, built from their buffers.

pyarrow imports pandas (0.4 s) at its first conversion of any Python or numpy value
(``pa.array``, ``pa.scalar``, ``Array.to_numpy``, ``Table.from_pylist``), whether or not
the result has anything to do with pandas. The dataset jobs, the writers of logs and
diagnoses and the tidy reader convert only the plain types below, so they build the
arrays from the buffers of Arrow's columnar format (a validity bitmap, then the values;
text: int32 offsets, then the UTF-8 bytes; booleans: one bit each, least significant
first) and none of them imports pandas. The arrays are the ones ``pa.array`` makes from
the same values (tests compare them), so the files written are the same bytes; text
columns are read through ``to_pylist``. Anything else (a foreign log's timestamp column,
nulls) goes through pyarrow's own conversion.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

__all__ = ["array", "labels", "numpy", "repeat", "table", "table_of_rows", "text"]

_TYPES: dict[np.dtype[Any], pa.DataType] = {
    np.dtype(np.float64): pa.float64(),
    np.dtype(np.int64): pa.int64(),
    np.dtype(np.int32): pa.int32(),
}


def _bits(flags: NDArray[np.bool_]) -> pa.Buffer:
    return pa.py_buffer(np.packbits(flags, bitorder="little"))


def array(x: NDArray[Any], valid: NDArray[np.bool_] | None = None) -> pa.Array:
    """A 1-D float64, int64, int32 or bool array as Arrow (``valid``: False where null)."""
    x = np.ascontiguousarray(x)
    mask = None if valid is None or valid.all() else _bits(valid)
    if x.dtype == np.bool_:
        return pa.Array.from_buffers(pa.bool_(), len(x), [mask, _bits(x)])
    kind = _TYPES.get(x.dtype)
    if kind is None:
        return pa.array(x, mask=None if valid is None else ~valid)
    return pa.Array.from_buffers(kind, len(x), [mask, pa.py_buffer(x)])


def text(values: Sequence[str | None]) -> pa.Array:
    """Strings (None: null) as an Arrow ``string`` array."""
    data = [b"" if v is None else v.encode() for v in values]
    offsets = np.zeros(len(data) + 1, dtype=np.int64)
    np.cumsum([len(d) for d in data], out=offsets[1:])
    if offsets[-1] >= 2**31:
        return pa.array(values, pa.string())
    valid = np.fromiter((v is not None for v in values), bool, len(values))
    mask = None if valid.all() else _bits(valid)
    buffers = [mask, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(data))]
    return pa.Array.from_buffers(pa.string(), len(data), buffers)


def labels(names: Sequence[str], counts: Sequence[int] | int) -> pa.DictionaryArray:
    """``names[i]`` repeated ``counts[i]`` times (or each ``counts`` times), a
    dictionary-encoded text column whose dictionary is ``names`` in their order."""
    codes = np.repeat(np.arange(len(names), dtype=np.int32), counts)
    return pa.DictionaryArray.from_arrays(array(codes), text(names))


def repeat(value: Any, n: int) -> pa.Array:
    """``n`` copies of one str, bool, int or float, typed as ``pa.scalar(value)`` is."""
    if isinstance(value, str):
        b = value.encode()
        if len(b) * n >= 2**31:
            return pa.repeat(pa.scalar(value), n)
        offsets = np.arange(n + 1, dtype=np.int32) * np.int32(len(b))
        return pa.Array.from_buffers(
            pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(b * n)]
        )
    if isinstance(value, bool):
        return array(np.full(n, value))
    if isinstance(value, int) and -(2**63) <= value < 2**63:
        return array(np.full(n, value, dtype=np.int64))
    if isinstance(value, float):
        return array(np.full(n, value, dtype=np.float64))
    return pa.repeat(pa.scalar(value), n)


def numpy(a: pa.Array | pa.ChunkedArray) -> NDArray[Any]:
    """A float64, int64, int32 or bool column without nulls as numpy (a view of its buffer,
    but for booleans), a text one as an object array of str (as ``to_numpy`` gives it);
    others through ``to_numpy``."""
    if isinstance(a, pa.ChunkedArray):
        a = a.combine_chunks()
    if a.null_count == 0:
        if a.type in (pa.string(), pa.large_string()):
            return np.array(a.to_pylist(), dtype=object)
        if a.type == pa.bool_():
            raw = np.frombuffer(a.buffers()[1], dtype=np.uint8)
            return np.unpackbits(raw, count=a.offset + len(a), bitorder="little")[
                a.offset :
            ].astype(bool)
        for dtype, kind in _TYPES.items():
            if a.type == kind:
                return np.frombuffer(
                    a.buffers()[1], dtype=dtype, count=len(a), offset=a.offset * dtype.itemsize
                )
    return a.to_numpy(zero_copy_only=False)


def table(
    columns: Mapping[str, pa.Array | NDArray[Any]], schema: pa.Schema | None = None
) -> pa.Table:
    """A table of Arrow or numpy columns (``pa.table(columns, schema)`` without pandas)."""
    arrays = [c if isinstance(c, pa.Array) else array(c) for c in columns.values()]
    if schema is not None:
        arrays = [
            a if a.type == f.type else a.cast(f.type) for a, f in zip(arrays, schema, strict=True)
        ]
        return pa.Table.from_arrays(arrays, schema=schema)
    return pa.Table.from_arrays(arrays, names=list(columns))


def _column(values: list[Any]) -> pa.Array:
    """A row-table column, typed as ``pa.array`` infers None, bool, int, float and str
    (any other type, a subclass included, through ``pa.array``)."""
    kinds = set(map(type, values)) - {type(None)}
    if not kinds <= {bool, int, float, str} or (bool in kinds and len(kinds) > 1):
        return pa.array(values)
    # ints beyond int64, or beside floats beyond 2⁵³ (not exact as doubles): as pyarrow says
    top = 2**53 if float in kinds else 2**63
    if int in kinds and not all(-top <= v < top for v in values if type(v) is int):
        return pa.array(values)
    valid = np.fromiter((v is not None for v in values), bool, len(values))
    if not kinds:
        return pa.nulls(len(values))
    if kinds == {str}:
        return text(values)
    if kinds == {bool}:
        return array(np.array([bool(v) for v in values]), valid)
    if kinds == {int}:
        return array(np.array([0 if v is None else v for v in values], np.int64), valid)
    if kinds <= {int, float}:
        return array(np.array([0.0 if v is None else v for v in values], np.float64), valid)
    return pa.array(values)


def table_of_rows(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """``pa.Table.from_pylist(rows)``: the first row's keys, a missing key a null."""
    names = list(rows[0]) if rows else []
    cols = {name: _column([r.get(name) for r in rows]) for name in names}
    return pa.Table.from_arrays(list(cols.values()), names=names)
