"""mfdiag._arrow: arrays built from buffers equal pyarrow's own conversions (that the dataset
jobs import no pandas: tests/test_diagnose_dataset.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mfdiag import _arrow


@pytest.mark.parametrize(
    "x",
    [
        np.array([0.5, -1e300, np.nan, np.inf]),
        np.arange(-3, 4, dtype=np.int64),
        np.arange(5, dtype=np.int32),
        np.array([True, False, True] * 5),
        np.zeros(0),
        np.arange(12.0)[::3],  # not contiguous
    ],
)
def test_array_equals_pa_array(x: np.ndarray) -> None:
    got, want = _arrow.array(x), pa.array(x)
    assert got.type == want.type and got.null_count == 0
    assert got.buffers()[1].to_pybytes() == want.buffers()[1].to_pybytes()  # NaN != NaN
    np.testing.assert_array_equal(_arrow.numpy(got), x)
    for a, b in ((1, 4), (3, len(x))):  # slices: a buffer read from an offset
        if b > a:
            np.testing.assert_array_equal(_arrow.numpy(got.slice(a, b - a)), x[a:b])


def test_nulls_text_and_repeats() -> None:
    valid = np.array([True, False, True])
    assert _arrow.array(np.array([1.0, 0.0, 3.0]), valid).equals(pa.array([1.0, None, 3.0]))
    for values in (["a", "ßé", ""], ["x", None], []):
        assert _arrow.text(values).equals(pa.array(values, pa.string()))
    for value in ("bias", 0.01, 3, True, 0.0):
        got, want = _arrow.repeat(value, 7), pa.repeat(pa.scalar(value), 7)
        assert got.equals(want) and got.type == want.type
    for text in (pa.array(["robot10", "robot9", ""]), pa.array(["a", "b"], pa.large_string())):
        got = _arrow.numpy(text.slice(1))
        assert got.dtype == object and got.tolist() == text.slice(1).to_numpy(False).tolist()
    for counts in (3, [2, 0, 1]):  # a dictionary column in the names' order
        got = _arrow.labels(["b", "a", "c"], counts)
        names = np.repeat(["b", "a", "c"], counts).tolist()
        assert got.to_pylist() == names and got.dictionary.to_pylist() == ["b", "a", "c"]
    chunked = pa.chunked_array([pa.array([1.0, 2.0]), pa.array([3.0])])
    np.testing.assert_array_equal(_arrow.numpy(chunked), [1.0, 2.0, 3.0])
    assert _arrow.numpy(pa.array([1.0, None])).tolist()[0] == 1.0  # nulls: pyarrow's path


def test_table_of_rows_equals_from_pylist(tmp_path: Path) -> None:
    rows = [
        {"id": "a", "n": 1, "x": 0.5, "ok": True, "none": None, "mixed": 1, "obj": [1]},
        {"id": "b", "n": None, "x": None, "ok": False, "none": None, "mixed": 2.5},
        {"id": None, "n": 3, "x": 2.0, "ok": None, "none": None, "mixed": None, "extra": 1},
    ]
    got, want = _arrow.table_of_rows(rows), pa.Table.from_pylist(rows)
    assert got.schema == want.schema and got.equals(want)
    pq.write_table(got, tmp_path / "a.parquet")
    pq.write_table(want, tmp_path / "b.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
    assert _arrow.table_of_rows([]).num_columns == 0
    schema = pa.schema([pa.field("k", pa.int64()), pa.field("v", pa.float64())])
    t = _arrow.table({"k": np.arange(3, dtype=np.int32), "v": np.ones(3)}, schema)
    assert t.schema == schema  # cast to the schema's type where numpy's differs


_VALUE = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=False),
    st.text(max_size=4),
)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(st.lists(st.dictionaries(st.sampled_from("abc"), _VALUE, min_size=1), max_size=6))
def test_table_of_rows_is_from_pylist_or_refuses_as_it_does(rows: list[dict]) -> None:
    """Any rows of None, bool, int (beyond int64 too), float and str: the same table as
    from_pylist, or the same refusal (text beside numbers, bool beside int)."""
    try:
        want = pa.Table.from_pylist(rows)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError) as exc:
        with pytest.raises(type(exc)):
            _arrow.table_of_rows(rows)
        return
    got = _arrow.table_of_rows(rows)
    assert got.schema == want.schema and got.equals(want)
