import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import breadth_first_order, connected_components

from mfdiag._config import ConfigError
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


@settings(max_examples=80, deadline=None)
@given(st.integers(2, 32), st.integers(0, 2**32 - 1))
def test_dense_and_sparse_forms_give_the_same_bits(n: int, seed: int) -> None:
    """A graph of at most DENSE_MAX agents is held dense, without scipy: every matrix,
    sum, operator, radius and error it gives has the bits of the same graph given sparse
    (non-integer weights, so that a different order of summing would show)."""
    rng = np.random.default_rng(seed)
    a = np.where(rng.random((n, n)) < 0.4, rng.uniform(0.01, 3.0, (n, n)), 0.0)
    np.fill_diagonal(a, 0.0)
    b = np.where(rng.random(n) < 0.3, rng.uniform(0.1, 2.0, n), 0.0)
    b[rng.integers(n)] = 0.7
    try:
        dense = Topology(a, b)
    except ValueError as exc:  # the same refusal, word for word
        with pytest.raises(ValueError) as sparse_exc:
            Topology(sp.csr_array(a), b)
        assert str(sparse_exc.value) == str(exc)
        return
    sparse = Topology(sp.csr_array(a), b)
    assert dense._dense is not None and sparse._dense is None
    assert dense.degree.tobytes() == sparse.degree.tobytes()
    for m in ("adjacency", "laplacian_pinned", "laplacian"):
        assert getattr(dense, m).toarray().tobytes() == getattr(sparse, m).toarray().tobytes()
    assert (
        dense.observer_matrix().toarray().tobytes() == sparse.observer_matrix().toarray().tobytes()
    )
    assert dense._lb_t.flags.c_contiguous and dense._lb_t.tobytes() == sparse._lb_t.tobytes()
    assert dense.pinned_radius == sparse.pinned_radius
    assert dense.to_dict() == sparse.to_dict()
    assert Topology.from_dict(dense.to_dict())._dense is not None
    y = rng.normal(size=(4, n))
    assert dense.distributed_error(y, 0.3).tobytes() == sparse.distributed_error(y, 0.3).tobytes()


def test_repeated_or_out_of_range_edges_take_the_sparse_form() -> None:
    """An edge list that names a pair twice is summed by scipy (in its order), and an
    index out of range is scipy's error: the dense form is only for distinct pairs."""
    twice = Topology.from_dict({"n_agents": 2, "edges": [[1, 0, 0.25], [1, 0, 0.5]],
                                "pinning": [1, 0]})  # fmt: skip
    assert twice._dense is None and twice.adjacency.toarray()[1, 0] == 0.75
    with pytest.raises(ConfigError, match="topology"):
        Topology.from_dict({"n_agents": 2, "edges": [[1, -1, 1.0]], "pinning": [1, 0]})
    assert Topology.ring(32)._dense is not None and Topology.ring(33)._dense is None


def test_large_sparse_ring():
    t = Topology.ring(10_000)
    assert sp.issparse(t.laplacian_pinned)
    assert t.laplacian_pinned.nnz == 3 * 10_000
    y = np.zeros(10_000)
    assert t.distributed_error(y, 1.0)[0] == 1.0


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(["ring", "line", "star", "random"]),
    n=st.integers(3, 40),
    seed=st.integers(0, 10_000),
    p=st.floats(0.0, 0.5),
)
def test_named_topologies_are_connected_and_pinned(name, n, seed, p):
    t = Topology.named(name, n, pinned=(0,), p=p, seed=seed)
    a = t.adjacency
    assert t.n_agents == n and t.pinning.tolist() == [1.0] + [0.0] * (n - 1)
    assert (a != a.T).nnz == 0, "undirected"
    assert np.allclose(t.laplacian.sum(axis=1), 0), "Laplacian rows sum to zero"
    assert connected_components(a, directed=False)[0] == 1
    # every agent is reached from the pinned agent along edges a_ij (i hears j)
    reached = breadth_first_order(a.T.tocsr(), 0, directed=True, return_predecessors=False)
    assert len(reached) == n


def test_named_topology_shapes():
    assert Topology.line(4).adjacency.toarray().tolist() == [
        [0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0],
    ]  # fmt: skip
    assert Topology.star(4).degree.tolist() == [3, 1, 1, 1]
    assert Topology.ring(5).degree.tolist() == [2] * 5
    r1, r2 = Topology.random(12, 0.2, seed=3), Topology.random(12, 0.2, seed=3)
    assert (r1.adjacency != r2.adjacency).nnz == 0, "same seed, same graph"
    assert (r1.adjacency != Topology.random(12, 0.2, seed=4).adjacency).nnz > 0
    assert Topology.random(12, 0.0, seed=1).adjacency.nnz == 2 * 11, "p = 0 is a tree"
    with pytest.raises(ValueError, match="3 agents"):
        Topology.named("paper", 4)
    with pytest.raises(ValueError, match="unknown topology"):
        Topology.named("torus", 4)
    assert Topology.from_dict({"preset": "star", "n": 5, "pinned": [2]}).pinning[2] == 1.0


def test_sizes_are_checked_before_allocating() -> None:
    """A table declaring 10⁹ agents, or a random graph of 200,000, is refused before
    anything of its size is allocated (it would take GiB)."""
    for table in ({"preset": "ring", "n": 10**9},
                  {"n_agents": 10**9, "edges": [[0, 1, 1.0]], "pinning": [1.0]},
                  {"preset": "random", "n": 200_000}):  # fmt: skip
        with pytest.raises(ConfigError, match="agents"):
            Topology.from_dict(table)


def test_pinned_radius_dense_and_sparse_agree() -> None:
    """ρ(D⁻¹ L_B) of D14: the dense path (≤ 400 agents) and ARPACK's (symmetric and
    directed) give the same value; at most 2, near 2 on a bipartite graph."""
    import scipy.sparse as sp

    from mfdiag.pipeline import topology as tp

    for t in (Topology.ring(600), Topology.line(500), Topology.random(450, 0.02, 3)):
        sparse = t.pinned_radius
        dense = float(np.abs(np.linalg.eigvals(t.laplacian_pinned.toarray()
                                               / t.diagonal_pinned[:, None])).max())  # fmt: skip
        assert sparse == pytest.approx(dense, rel=1e-6) and sparse <= 2.0 + 1e-12
    for seed in range(4):  # directed rings (i hears i-1) with random chords
        rng = np.random.default_rng(seed)
        a = np.roll(np.eye(450), -1, axis=1) + (rng.random((450, 450)) < 0.01)
        np.fill_diagonal(a, 0.0)
        directed = Topology(sp.csr_array(a), np.eye(450)[0])
        ref = np.abs(np.linalg.eigvals(directed.laplacian_pinned.toarray()
                                       / directed.diagonal_pinned[:, None])).max()  # fmt: skip
        got = tp._pinned_radius(directed)
        assert got == pytest.approx(ref, rel=1e-6)
        assert tp._pinned_radius(directed) == got  # a fixed start: the same ρ each time
    assert Topology.ring(10).pinned_radius > 1.97 and Topology.paper().pinned_radius == (
        pytest.approx(1.5)
    )


@pytest.mark.parametrize("name", ["ring", "line", "star", "random"])
@pytest.mark.parametrize("n", [10, 100])
def test_default_reach_keeps_mf_dsmc_bounded(name: str, n: int) -> None:
    """D14: at its default reach MF-DSMC stays bounded on every preset graph; at q = 1 the
    bipartite ones diverge (rings of even length, lines, stars)."""
    import dataclasses

    from mfdiag.datasets.scenario import Scenario, simulate
    from mfdiag.pipeline.dsmc import MFDSMCParams, auto_reach

    table = {"o0": [0.1 * ((i % 7) - 3) for i in range(n)], "fault": {"onset": False},
             "topology": {"preset": name, "n": n, "p": min(0.2, 8 / n)}}  # fmt: skip
    sc = Scenario.from_dict(table)
    q = auto_reach(sc.topology)
    assert q * sc.topology.pinned_radius <= 1.5 + 1e-12
    run = simulate(sc)  # raises ValueError if the loop diverges
    assert np.isfinite(run.o).all() and np.abs(run.o).max() < 10
    if name != "random":
        with pytest.raises(ValueError, match="diverged"):
            simulate(dataclasses.replace(sc, mf_dsmc=MFDSMCParams(reach=1.0)))
