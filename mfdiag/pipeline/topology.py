"""Communication topology of the multi-agent system, equations (16)–(17).

``adjacency[i, j] = a_ij > 0`` means agent *i* receives information from agent *j*.
``pinning[i] = B_i > 0`` means agent *i* receives the reference. The Laplacian is
``L = D - A`` with ``D = diag(sum_j a_ij)`` and ``L_B = L + B`` (17).

Matrices are ``scipy.sparse.csr_array`` so that N = 10,000 agents on a sparse graph
costs O(edges) memory and time per step. The operators a stage applies every step come
from :func:`step_operator`: dense up to ``DENSE_MAX`` agents, where scipy's per-call
overhead (about 5 µs) would dominate a 3-agent monitor step. A graph of at most
``DENSE_MAX`` agents is checked and held as a dense array, its sparse matrices made on
first use: scipy.sparse and its graph routines take 0.2–0.5 s to import, which a replay
of a small fleet with methods that never read the graph (LFD) need not pay in every
process. Both forms give the same bits (``tests/test_topology.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mfdiag._config import ConfigError, check_keys

__all__ = ["DENSE_MAX", "Operator", "Topology", "step_operator"]

#: up to this many agents, per-step matrix products use a dense array
DENSE_MAX = 32
#: the most pairs a random graph draws (one uniform number and two indices each)
RANDOM_PAIRS_MAX = 50_000_000
#: the most agents a topology table may declare (a monitor holds ~100 arrays of N)
MAX_AGENTS = 1_000_000
RANDOM_MAX_AGENTS = 10_000
if TYPE_CHECKING:  # scipy loads with the first graph, not with mfdiag (0.3 s)
    import scipy.sparse as sp

Operator: TypeAlias = "sp.csr_array | NDArray[np.float64]"


def step_operator(m: sp.csr_array) -> Operator:
    """``m`` in the form that is fastest to apply once per step: dense for small N."""
    return m.toarray() if m.shape[0] <= DENSE_MAX else m


@dataclass(frozen=True, eq=False)
class Topology:
    """A weighted directed graph with pinned agents.

    Parameters
    ----------
    adjacency
        ``(N, N)`` non-negative weights, dense or sparse; the diagonal must be zero.
    pinning
        ``(N,)`` non-negative pinning gains ``B_i``; at least one must be positive.

    Raises
    ------
    ValueError
        If the shapes disagree, a weight is negative or not finite, the diagonal is not
        zero, or no spanning tree is rooted at a pinned agent (Lemma 1: then ``L_B`` is
        singular and the distributed errors cannot drive every agent).

    Examples
    --------
    >>> topo = Topology.paper()
    >>> topo.laplacian_pinned.toarray().tolist()
    [[3.0, -1.0, -1.0], [-1.0, 2.0, -1.0], [-1.0, -1.0, 2.0]]
    """

    pinning: NDArray[np.float64]
    degree: NDArray[np.float64] = field(init=False)
    #: the adjacency as a dense array when the graph has at most DENSE_MAX agents and was
    #: given dense (no scipy needed), else None
    _dense: NDArray[np.float64] | None = field(init=False, repr=False)

    def __init__(self, adjacency: ArrayLike | sp.sparray, pinning: ArrayLike) -> None:
        b = np.asarray(pinning, dtype=np.float64)
        dense: NDArray[np.float64] | None = None
        if not hasattr(adjacency, "tocsr"):  # not a scipy sparse array or matrix
            dense = np.array(adjacency, dtype=np.float64)
            if dense.ndim != 2 or dense.shape[0] > DENSE_MAX:
                dense = None
        if dense is not None:
            shape, data, diagonal = dense.shape, dense[dense != 0], np.diagonal(dense)
        else:
            import scipy.sparse as sp

            a = sp.csr_array(adjacency, dtype=np.float64)
            a.eliminate_zeros()
            shape, data, diagonal = a.shape, a.data, a.diagonal()
        n = shape[0]
        if shape != (n, n):
            raise ValueError(f"adjacency must be square, got shape {shape}")
        if b.shape != (n,):
            raise ValueError(f"pinning must have shape ({n},), got {b.shape}")
        if n == 0:
            raise ValueError("adjacency must have at least one agent")
        if not np.all(np.isfinite(data)) or np.any(data < 0):
            raise ValueError("adjacency weights must be finite and non-negative")
        if np.any(diagonal != 0):
            raise ValueError("adjacency must have a zero diagonal (no self-loops)")
        if not np.all(np.isfinite(b)) or np.any(b < 0):
            raise ValueError("pinning gains must be finite and non-negative")
        if not np.any(b > 0):
            raise ValueError("no agent is pinned to the reference: set pinning[i] > 0 for one")
        if dense is not None:
            _check_spanning_tree(_unreached_dense(dense, b))
            deg = _row_sums(dense)
        else:
            _check_spanning_tree(_unreached_sparse(a, b))
            deg = np.asarray(a.sum(axis=1)).ravel()
            self.__dict__["adjacency"] = a  # the cached_property's value
        object.__setattr__(self, "pinning", b)
        object.__setattr__(self, "degree", deg)
        object.__setattr__(self, "_dense", dense)

    @cached_property
    def adjacency(self) -> sp.csr_array:
        """``A``, ``a_ij`` (sparse; made on first use for a graph held dense)."""
        import scipy.sparse as sp

        return sp.csr_array(self._dense)

    @cached_property
    def laplacian_pinned(self) -> sp.csr_array:
        """``L_B = L + B`` (17), sparse."""
        import scipy.sparse as sp

        return sp.csr_array(sp.diags_array(self.degree + self.pinning) - self.adjacency)

    @property
    def n_agents(self) -> int:
        return int(self.pinning.shape[0])

    @property
    def laplacian(self) -> sp.csr_array:
        """``L = D - A`` (16)."""
        import scipy.sparse as sp

        return sp.csr_array(sp.diags_array(self.degree) - self.adjacency)

    @property
    def diagonal_pinned(self) -> NDArray[np.float64]:
        """``d_i + B_i``: the diagonal of ``L_B``, what agent *i* knows of it locally."""
        return self.degree + self.pinning

    def observer_matrix(self) -> sp.csr_array:
        """``L + I``: the matrix of the observer's and estimator's distributed errors.

        In (31) and (50) every agent's own measured output plays the leader, so every
        agent is "pinned" with weight 1 (see docs/paper.md, decision D6).
        """
        import scipy.sparse as sp

        return sp.csr_array(sp.diags_array(self.degree + 1.0) - self.adjacency)

    def distributed_error(
        self, y: NDArray[np.float64], reference: float | NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """``E(k) = sum_j a_ij (y_j - y_i) + B_i (O_d - y_i)`` (16), that is ``L_B e`` (17).

        ``y`` is ``(N,)`` or ``(B, N)``: a batch of runs on this graph, one per row.
        """
        return self.pinning * reference - y @ self._lb_t

    @cached_property
    def _lb_t(self) -> Operator:
        """``L_Bᵀ`` as a step operator (cached: topologies are immutable)."""
        if self._dense is not None:  # C order, as step_operator's toarray() gives it
            return np.ascontiguousarray(self._laplacian_pinned_dense().T)
        import scipy.sparse as sp

        return step_operator(sp.csr_array(self.laplacian_pinned.T))

    def _laplacian_pinned_dense(self) -> NDArray[np.float64]:
        """``L_B`` of a graph held dense, the values of ``laplacian_pinned.toarray()``."""
        assert self._dense is not None
        return np.diag(self.degree + self.pinning) - self._dense

    @cached_property
    def pinned_radius(self) -> float:
        """ρ(D⁻¹ L_B), D = diag(d_i + B_i): the spectral radius of the loop every agent
        closes when it drives its own E_i(k+1) to zero (docs/paper.md, D14). At most 2
        (Gershgorin: each row of D⁻¹ L_B has 1 on the diagonal and off-diagonal sum at most
        1); near 2 on bipartite graphs (rings of even length, lines, stars). Cached."""
        return _pinned_radius(self)

    def permuted(self, perm: ArrayLike) -> Topology:
        """The same graph with agents renumbered: new agent ``i`` is old ``perm[i]``."""
        p = np.asarray(perm)
        a = self.adjacency if self._dense is None else self._dense
        return Topology(a[p][:, p], self.pinning[p])

    # ----- files ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The ``edges`` form of :meth:`from_dict`: ``[i, j, a_ij]`` for each ``a_ij > 0``."""
        if self._dense is not None:  # row-major, as the sparse form's entries
            row, col = np.nonzero(self._dense)
            data = self._dense[row, col]
        else:
            import scipy.sparse as sp

            a = sp.coo_array(self.adjacency)
            row, col, data = a.row, a.col, a.data
        edges = [[int(i), int(j), float(w)] for i, j, w in zip(row, col, data, strict=True)]
        return {"n_agents": self.n_agents, "edges": edges, "pinning": self.pinning.tolist()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "topology") -> Topology:
        """A topology from a TOML/JSON table, in one of four forms (docs/files.md).

        ``preset`` (one of :attr:`NAMED`) with ``n``, ``pinned`` (agent indices) or
        ``pin_every`` = k (agents 0, k, 2k, … pinned) and, for ``random``, ``p`` and
        ``seed``; ``adjacency`` (dense, ``a_ij``) with ``pinning``; ``laplacian`` (dense
        ``L_B`` as (65)); or ``n_agents``, ``edges`` (``[i, j, a_ij]``) and ``pinning``.

        Examples
        --------
        >>> Topology.from_dict({"laplacian": [[3, -1, -1], [-1, 2, -1], [-1, -1, 2]]}).pinning
        array([1., 0., 0.])
        """
        forms = {
            "preset": {"preset", "n", "pinned", "pin_every", "p", "seed"},
            "adjacency": {"adjacency", "pinning"},
            "laplacian": {"laplacian"},
            "edges": {"n_agents", "edges", "pinning"},
        }
        chosen = [f for f in forms if f in data]
        if len(chosen) != 1:
            raise ConfigError(f"{where}: give exactly one of preset, adjacency, laplacian or edges")
        form = chosen[0]
        check_keys(data, sorted(forms[form]), f"{where} ({form} form)")
        size = data.get("n") if form == "preset" else data.get("n_agents")
        if isinstance(size, int | float) and size > MAX_AGENTS:  # before any allocation
            raise ConfigError(
                f"{where}: {size:g} agents; at most {MAX_AGENTS:,} (every agent's state is "
                "held in memory): split the fleet, or check the file"
            )
        try:
            if form == "preset":
                n = int(data.get("n", 3))
                pinned = tuple(data.get("pinned", (0,)))
                if "pin_every" in data:  # agents 0, k, 2k, …: fewer hops to the reference
                    if "pinned" in data:
                        raise ConfigError(f"{where}: give pinned or pin_every, not both")
                    every = data["pin_every"]
                    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
                        raise ConfigError(f"{where}: pin_every must be a whole number >= 1")
                    pinned = tuple(range(0, n, every))
                return cls.named(data["preset"], n, pinned, float(data.get("p", 0.2)),
                                 int(data.get("seed", 0)))  # fmt: skip
            if form == "adjacency":
                return cls(np.asarray(data["adjacency"], dtype=np.float64), data["pinning"])
            if form == "laplacian":
                return cls.from_laplacian(data["laplacian"])
            n = int(data["n_agents"])
            e = np.asarray(data["edges"], dtype=np.float64).reshape(-1, 3)
            a = _from_edges(n, e[:, 0].astype(int), e[:, 1].astype(int), e[:, 2])
            return cls(a, data["pinning"])
        except ConfigError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            missing = f"missing key {exc}" if isinstance(exc, KeyError) else str(exc)
            raise ConfigError(f"{where}: {missing}") from None

    @classmethod
    def from_csv(
        cls, path: str, pinned: tuple[int | str, ...] = (0,), labels: tuple[str, ...] = ()
    ) -> Topology:
        r"""A topology from a CSV file: an edge list under a header line of names (rows
        ``i,j`` or ``i,j,a_ij``: agent i hears agent j), or, without a header, an N×N
        adjacency matrix of numbers a_ij. ``pinned``: the agents that hear the reference,
        with pinning gain 1 (the file has none).

        An agent in an edge row or in ``pinned`` is an index 0 … N-1 or, given the log's
        agent ``labels`` (agent i is ``labels[i]``), a label; N is ``len(labels)``, else the
        largest index + 1.

        Examples
        --------
        >>> import tempfile, pathlib
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "ring.csv"
        >>> _ = f.write_text("source,target\n0,1\n1,0\n1,2\n2,1\n")
        >>> Topology.from_csv(str(f)).n_agents
        3
        >>> _ = f.write_text("source,target\neast,west\nwest,east\n")
        >>> Topology.from_csv(str(f), ("west",), ("west", "east")).pinning.tolist()
        [1.0, 0.0]
        """
        try:
            with open(path, encoding="utf-8") as fh:
                rows = [line.strip() for line in fh if line.strip()]
            edges = bool(rows) and not _numeric(rows[0])  # a header: an edge list
            a: Any
            if edges:
                cells = [[v.strip() for v in r.split(",")] for r in rows[1:]]
                if not cells:
                    raise ValueError("no rows of numbers")
                widths = {len(c) for c in cells}
                if not widths <= {2, 3} or len(widths) != 1:
                    raise ValueError("an edge list has 2 or 3 columns (i,j[,a_ij]) in every row")
                ij = [[_agent(v, labels) for v in c[:2]] for c in cells]
                i, j = (np.array(col, dtype=int) for col in zip(*ij, strict=True))
                w = (np.array([float(c[2]) for c in cells]) if widths == {3}
                     else np.ones(len(cells)))  # fmt: skip
                n = len(labels) or int(max(i.max(), j.max())) + 1
                if max(i.max(), j.max()) >= n:
                    raise ValueError(
                        f"an edge names agent {max(i.max(), j.max())}, the log has {n}"
                    )
                a = _from_edges(n, i, j, w)
            else:
                table = np.array([[float(v) for v in r.split(",")] for r in rows])
                if table.ndim != 2 or table.size == 0:
                    raise ValueError("no rows of numbers")
                n_rows, n_cols = table.shape
                if n_rows != n_cols:
                    raise ValueError(
                        f"{n_rows} rows of {n_cols} numbers: not a square adjacency matrix (an "
                        "edge list needs a header line, e.g. source,target,weight)"
                    )
                a = table
            pin = np.zeros(a.shape[0])
            pin[[_agent(str(p), labels) for p in pinned]] = 1.0
            return cls(a, pin)
        except (OSError, ValueError, IndexError, TypeError) as exc:
            raise ConfigError(f"{path}: not a topology CSV ({exc})") from None

    # ----- named graphs -------------------------------------------------------------
    @classmethod
    def paper(cls) -> Topology:
        """Section 6: complete graph on three agents, agent 1 pinned, giving (65)."""
        return cls(np.ones((3, 3)) - np.eye(3), [1.0, 0.0, 0.0])

    @classmethod
    def ring(cls, n: int, pinned: tuple[int, ...] = (0,)) -> Topology:
        """Undirected ring of ``n`` agents (``n >= 3``), the listed agents pinned."""
        if n < 3:
            raise ValueError(f"a ring needs n >= 3 agents, got {n}")
        i = np.arange(n)
        return cls._undirected(n, i, (i + 1) % n, pinned)

    @classmethod
    def line(cls, n: int, pinned: tuple[int, ...] = (0,)) -> Topology:
        """Undirected path 0 - 1 - … - (n-1), the listed agents pinned."""
        if n < 2:
            raise ValueError(f"a line needs n >= 2 agents, got {n}")
        i = np.arange(n - 1)
        return cls._undirected(n, i, i + 1, pinned)

    @classmethod
    def star(cls, n: int, pinned: tuple[int, ...] = (0,)) -> Topology:
        """Undirected star: agent 0 is the hub, linked to every other; listed agents pinned."""
        if n < 2:
            raise ValueError(f"a star needs n >= 2 agents, got {n}")
        i = np.arange(1, n)
        return cls._undirected(n, np.zeros(n - 1, dtype=int), i, pinned)

    @classmethod
    def random(
        cls, n: int, p: float = 0.2, seed: int = 0, pinned: tuple[int, ...] = (0,)
    ) -> Topology:
        """A random connected undirected graph: a uniformly random recursive tree (agent i
        joins a random earlier agent, in a random order) plus each other pair with
        probability ``p``, from ``numpy.random.default_rng(seed)``.

        Examples
        --------
        >>> topo = Topology.random(6, p=0.3, seed=1)
        >>> topo.n_agents, bool((topo.laplacian.sum(axis=1) == 0).all())
        (6, True)
        """
        if n < 2:
            raise ValueError(f"a random graph needs n >= 2 agents, got {n}")
        if not 0 <= p <= 1:
            raise ValueError(f"p must be in [0, 1], got {p}")
        pairs_n = n * (n - 1) // 2
        if pairs_n > RANDOM_PAIRS_MAX:  # checked before allocating: 17 bytes per pair
            raise ValueError(
                f"a random graph of {n} agents draws all {pairs_n:.3g} pairs "
                f"({17 * pairs_n / 2**30:.1f} GiB); at most {RANDOM_MAX_AGENTS} agents: give "
                "a ring, line or star, or the edges, for a fleet this large"
            )
        rng = np.random.default_rng(seed)
        order = rng.permutation(n)
        parent = order[(rng.random(n - 1) * np.arange(1, n)).astype(int)]
        tree = {(min(a, b), max(a, b)) for a, b in zip(order[1:], parent, strict=True)}
        iu, ju = np.triu_indices(n, 1)
        extra = rng.random(len(iu)) < p
        pairs = tree | {(int(a), int(b)) for a, b in zip(iu[extra], ju[extra], strict=True)}
        a, b = (np.array(x, dtype=int) for x in zip(*sorted(pairs), strict=True))
        return cls._undirected(n, a, b, pinned)

    NAMED = ("paper", "ring", "line", "star", "random")

    @classmethod
    def named(
        cls, name: str, n: int = 3, pinned: tuple[int, ...] = (0,), p: float = 0.2, seed: int = 0
    ) -> Topology:
        """One of :attr:`NAMED` by name (``paper`` is the 3-agent graph of (65))."""
        if name == "paper":
            if n != 3:
                raise ValueError(f"the paper's graph has 3 agents, not {n}")
            return cls.paper()
        if name == "random":
            return cls.random(n, p, seed, pinned)
        if name in ("ring", "line", "star"):
            return getattr(cls, name)(n, pinned)
        raise ValueError(f"unknown topology {name!r}; use one of {', '.join(cls.NAMED)}")

    @classmethod
    def _undirected(
        cls, n: int, a: NDArray[np.int_], b: NDArray[np.int_], pinned: tuple[int, ...]
    ) -> Topology:
        rows, cols = np.r_[a, b], np.r_[b, a]
        adj = _from_edges(n, rows, cols, np.ones(len(rows)))
        if any(not 0 <= i < n for i in pinned) or not pinned:
            raise ValueError(f"pinned must list agents in [0, {n}), got {pinned}")
        pin = np.zeros(n)
        pin[list(pinned)] = 1.0
        return cls(adj, pin)

    @classmethod
    def from_laplacian(cls, laplacian_pinned: ArrayLike) -> Topology:
        """Split a given ``L_B`` such as (65) into adjacency and pinning.

        Off-diagonal entries must be non-positive; row sums give the pinning gains.
        """
        lb = np.asarray(laplacian_pinned, dtype=np.float64)
        if lb.ndim != 2 or lb.shape[0] != lb.shape[1]:
            raise ValueError(f"L_B must be square, got shape {lb.shape}")
        a = -lb.copy()
        np.fill_diagonal(a, 0.0)
        if np.any(a < 0):
            raise ValueError("L_B off-diagonal entries must be <= 0")
        b = lb.sum(axis=1)
        b[np.abs(b) < 1e-12] = 0.0
        return cls(a, b)


def _from_edges(
    n: int, i: NDArray[np.int_], j: NDArray[np.int_], w: NDArray[np.float64]
) -> sp.csr_array | NDArray[np.float64]:
    """The ``(n, n)`` adjacency with ``a[i, j] = w``: dense for a small graph whose pairs are
    distinct and in range, else sparse (scipy sums repeated pairs, in its own order, and
    says which index is out of range)."""
    if n <= DENSE_MAX and (
        not i.size or (min(i.min(), j.min()) >= 0 and max(i.max(), j.max()) < n)
    ):
        flat = i * n + j
        if np.unique(flat).size == flat.size:
            a = np.zeros((n, n))
            a[i, j] = w
            return a
    import scipy.sparse as sp

    return sp.csr_array((w, (i, j)), shape=(n, n))


def _unreached_dense(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.int_]:
    """The agents no pinned agent reaches along information flow (j -> i when a_ij > 0)."""
    reached = b > 0
    while True:
        grown = reached | (a[:, reached] > 0).any(axis=1)
        if np.array_equal(grown, reached):
            return np.flatnonzero(~reached)
        reached = grown


def _unreached_sparse(a: sp.csr_array, b: NDArray[np.float64]) -> NDArray[np.int_]:
    """:func:`_unreached_dense` of a sparse adjacency: a breadth-first search of the
    transposed adjacency from a virtual root joined to every pinned agent."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import breadth_first_order

    n = a.shape[0]
    root = n
    at = sp.csr_array(a.T)
    pinned = np.flatnonzero(b > 0)
    ext = sp.block_array(
        [
            [at, sp.csr_array((n, 1))],
            [sp.csr_array((np.ones(pinned.size), (np.zeros(pinned.size), pinned)), (1, n)), None],
        ],
        format="csr",
    )
    reached = breadth_first_order(ext, root, directed=True, return_predecessors=False)
    return np.setdiff1d(np.arange(n), reached)


def _check_spanning_tree(missing: NDArray[np.int_]) -> None:
    """Lemma 1: every agent must be reachable from a pinned agent along information flow;
    ``missing`` are the agents that are not."""
    if missing.size:
        shown = ", ".join(str(int(m)) for m in missing[:5])
        more = "" if missing.size <= 5 else f" and {missing.size - 5} more"
        raise ValueError(
            f"no spanning tree rooted at a pinned agent: agent(s) {shown}{more} receive no "
            "information from any pinned agent (Lemma 1); add edges or pin them"
        )


def _row_sums(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each row's sum of its non-zero entries, as scipy sums a CSR matrix's rows (one
    ``np.add.reduceat`` over the entries in row-major order), to the same bits."""
    nz = a != 0
    counts = nz.sum(axis=1)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    out = np.zeros(a.shape[0])
    rows = np.flatnonzero(counts)
    if rows.size:
        out[rows] = np.add.reduceat(a[nz], starts[rows])
    return out


def _pinned_radius(t: Topology) -> float:
    """ρ(D⁻¹ L_B): dense eigenvalues up to 400 agents, else ARPACK's (of the symmetric
    D^-1/2 L_B D^-1/2 on an undirected graph); the bound 2 (Gershgorin) if it does not
    converge.

    ARPACK starts from a fixed vector, so a graph gets the same ρ in every run (scipy's
    default start is random: the default reach, and so a dataset's bytes, would vary).
    On a directed graph it finds 6 eigenvalues of largest magnitude, not 1: with one,
    the iteration often settled on a smaller one, 0.7 % low (on 2 and 16 of 20 random
    starts for two of the four 450-agent graphs of tests/test_topology.py, a scratch
    run). Its tolerance, 1e-6, is what the reach needs: at 0 (machine precision) the
    clustered spectrum of a long ring or line took minutes (ring of 10,000: 420 s against
    11 s, a scratch timing)."""
    import inspect

    d = t.diagonal_pinned
    n = t.n_agents
    dense: NDArray[np.float64] | None
    if t._dense is not None:  # no scipy: the values of the sparse branch's toarray()
        dense, symmetric = t._laplacian_pinned_dense(), np.array_equal(t._dense, t._dense.T)
    else:
        import scipy.sparse as sp

        lb = sp.csr_array(t.laplacian_pinned)
        symmetric = (abs(t.adjacency - t.adjacency.T) > 0).nnz == 0
        dense = lb.toarray() if n <= 400 else None
    if dense is not None:
        if symmetric:
            s = 1.0 / np.sqrt(d)
            return float(np.abs(np.linalg.eigvalsh(dense * s[:, None] * s[None, :])).max())
        return float(np.abs(np.linalg.eigvals(dense / d[:, None])).max())
    import scipy.sparse as sp
    from scipy.sparse.linalg import ArpackNoConvergence, eigs, eigsh

    kw: dict[str, Any] = dict(
        which="LM", v0=np.random.default_rng(0).uniform(-1.0, 1.0, n), tol=1e-6,
        ncv=min(n - 1, 48), return_eigenvectors=False,
    )  # fmt: skip
    if "rng" in inspect.signature(eigs).parameters:  # where scipy has it: restarts too
        kw["rng"] = 0
    try:
        if symmetric:
            s = sp.diags_array(1.0 / np.sqrt(d))
            return float(np.abs(eigsh(sp.csr_array(s @ lb @ s), k=1, **kw)).max())
        m = sp.csr_array(sp.diags_array(1.0 / d) @ lb)
        return float(np.abs(eigs(m, k=6, **kw)).max())
    except ArpackNoConvergence:
        return 2.0


def _agent(v: str, labels: tuple[str, ...]) -> int:
    """An agent named in a topology CSV or by --pinned: its index, or its label's."""
    if v in labels:
        return labels.index(v)
    try:
        i = int(v)
    except ValueError:
        known = f"the log's agents are {', '.join(labels[:8])}{', …' if len(labels) > 8 else ''}"
        raise ValueError(
            f"no agent {v!r}: {known}" if labels else f"agent {v!r} is not an index 0, 1, …"
        ) from None
    if i < 0 or (labels and i >= len(labels)):
        raise ValueError(f"agent index {i} out of range")
    return i


def _numeric(line: str) -> bool:
    """Whether every comma-separated field of ``line`` is a number."""
    try:
        [float(v) for v in line.split(",")]
    except ValueError:
        return False
    return True
