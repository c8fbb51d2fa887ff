import numpy as np
import pytest
import scipy.sparse as sp

from mfdiag.pipeline.topology import Topology


def test_paper_topology_is_65():
    t = Topology.paper()
    assert t.laplacian_pinned.toarray().tolist() == [[3, -1, -1], [-1, 2, -1], [-1, -1, 2]]
    assert t.pinning.tolist() == [1, 0, 0]
    assert np.allclose(t.laplacian.toarray().sum(axis=1), 0)


def test_from_laplacian_round_trip():
    lb = [[3, -1, -1], [-1, 2, -1], [-1, -1, 2]]
    t = Topology.from_laplacian(lb)
    assert t.laplacian_pinned.toarray().tolist() == lb
    assert t.pinning.tolist() == [1, 0, 0]


def test_distributed_error_is_16():
    t = Topology.paper()
    y = np.array([0.1, -0.4, 0.7])
    od = 0.5
    expected = [
        sum(t.adjacency.toarray()[i, j] * (y[j] - y[i]) for j in range(3))
        + t.pinning[i] * (od - y[i])
        for i in range(3)
    ]
    assert t.distributed_error(y, od) == pytest.approx(expected)


def test_no_spanning_tree_is_refused():
    # agent 2 hears nobody
    a = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=float)
    with pytest.raises(ValueError, match=r"no spanning tree.*agent\(s\) 2"):
        Topology(a, [1, 0, 0])


def test_direction_matters():
    # 0 -> 1 -> 2 information flow (a_ij: i hears j); pinning 0 works, pinning 2 does not
    a = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    Topology(a, [1, 0, 0])
    with pytest.raises(ValueError, match="no spanning tree"):
        Topology(a, [0, 0, 1])


@pytest.mark.parametrize(
    ("adjacency", "pinning", "message"),
    [
        (np.ones((2, 3)), [1, 0], "square"),
        (np.zeros((2, 2)), [0, 0], "no agent is pinned"),
        (np.array([[0, -1], [1, 0.0]]), [1, 0], "non-negative"),
        (np.array([[1, 1], [1, 0.0]]), [1, 0], "zero diagonal"),
        (np.zeros((2, 2)), [1, 0, 0], "pinning must have shape"),
    ],
)
def test_bad_topologies(adjacency, pinning, message):
    with pytest.raises(ValueError, match=message):
        Topology(adjacency, pinning)


def test_large_sparse_ring():
    t = Topology.ring(10_000)
    assert sp.issparse(t.laplacian_pinned)
    assert t.laplacian_pinned.nnz == 3 * 10_000
    y = np.zeros(10_000)
    assert t.distributed_error(y, 1.0)[0] == 1.0
