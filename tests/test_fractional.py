import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mfdiag.pipeline.fractional import GLDifference, gl_difference, gl_weights


def test_weights_alpha_014_known_values():
    # PAPER_NOTES: w_m = w_{m-1}(1 - (α+1)/m), the (-1)^m binom(α, m) of (11)-(12)
    assert gl_weights(0.14, 5) == pytest.approx([1, -0.14, -0.0602, -0.037324, -0.02668666])


def test_weights_alpha_05_match_gamma_form():
    m = np.arange(8)
    expected = (-1.0) ** m * np.array(
        [math.gamma(1.5) / (math.gamma(k + 1) * math.gamma(1.5 - k)) for k in m]
    )
    assert gl_weights(0.5, 8) == pytest.approx(expected, rel=1e-12)
    assert gl_weights(0.5, 4) == pytest.approx([1, -0.5, -0.125, -0.0625])


@pytest.mark.parametrize("alpha", [0.14, 0.5, 0.9])
def test_weight_partial_sums_closed_form(alpha):
    n = 50
    partial = np.cumsum(gl_weights(alpha, n + 1))
    closed = [
        math.gamma(j + 1 - alpha) / (math.gamma(1 - alpha) * math.gamma(j + 1))
        for j in range(n + 1)
    ]
    assert partial == pytest.approx(closed, rel=1e-10)


def test_half_derivative_of_t_at_1():
    h = 1e-4
    t = np.arange(0, 1 + h / 2, h)
    d = gl_difference(t, 0.5, d=h)
    assert d[-1] == pytest.approx(2 / math.sqrt(math.pi), abs=1e-3)


def test_half_derivative_of_sqrt_t_at_1():
    h = 1e-4
    t = np.arange(0, 1 + h / 2, h)
    assert gl_difference(np.sqrt(t), 0.5, d=h)[-1] == pytest.approx(
        math.sqrt(math.pi) / 2, abs=2e-3
    )


def test_order_one_and_minus_one():
    x = np.array([3.0, -1.0, 4.0, 1.5, 9.0])
    assert gl_difference(x, 1.0) == pytest.approx(np.diff(x, prepend=0.0))
    assert gl_difference(x, -1.0) == pytest.approx(np.cumsum(x))


def test_short_memory_error_shrinks_with_memory():
    t = np.linspace(0, 1, 2001)
    x = np.sin(3 * t) + t
    full = gl_difference(x, 0.14)
    errors = [np.abs(gl_difference(x, 0.14, memory=L) - full).max() for L in (10, 50, 200, 1000)]
    assert all(a > b for a, b in itertools.pairwise(errors))
    assert errors[-1] < 0.1 * errors[0]


@given(
    alpha=st.floats(0.01, 1.0),
    memory=st.integers(1, 40),
    data=st.lists(st.floats(-10, 10), min_size=1, max_size=80),
)
def test_streaming_equals_array_function(alpha, memory, data):
    x = np.array(data)[:, None] * np.array([1.0, -2.0])
    op = GLDifference(alpha, memory, n_agents=2)
    streamed = np.array([op.step(row) for row in x])
    np.testing.assert_allclose(streamed, gl_difference(x, alpha, memory=memory), atol=1e-9)


def test_bad_arguments():
    with pytest.raises(ValueError, match="memory"):
        gl_difference([1.0], 0.5, memory=0)
    with pytest.raises(ValueError, match="d must"):
        gl_difference([1.0], 0.5, d=0.0)
    with pytest.raises(ValueError, match="alpha"):
        gl_weights(float("nan"), 3)
