"""Models: continuous-time stochastic affine subsystems and their networks.

A subsystem is the paper's ``Eq_5a``::

    dξ = (A ξ + B ν + D w + b) dt + G dW,   ζ1 = C1 ξ,   ζ2 = C2 ξ,

and a network stacks the internal outputs and feeds them back through a coupling
matrix, ``w = M [ζ2_1; …; ζ2_N]`` (Definition ``Concrete interconnection``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ctabs import _validation as _v
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError

__all__ = ["AffineSubsystem", "Classes", "Network"]


class _SubsystemDims:
    """The dimensions of a subsystem, read off its matrices (shared with the model file)."""

    A: np.ndarray
    B: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    D: np.ndarray

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Control input dimension."""
        return int(self.B.shape[1])

    @property
    def p(self) -> int:
        """Internal input dimension."""
        return int(self.D.shape[1])

    @property
    def q1(self) -> int:
        """External output dimension."""
        return int(self.C1.shape[0])

    @property
    def q2(self) -> int:
        """Internal output dimension."""
        return int(self.C2.shape[0])


class AffineSubsystem(_SubsystemDims):
    """A continuous-time stochastic affine control subsystem (paper eq. ``Eq_5a``).

    ``dξ = (A ξ + B ν + D w + b) dt + G dW``, external output ``ζ1 = C1 ξ``, internal
    output ``ζ2 = C2 ξ``.

    Parameters
    ----------
    A : array_like, (n, n)
    B : array_like, (n, m)
        Control input matrix.
    C1 : array_like, (q1, n), optional
        External output matrix; default the identity (ζ1 = ξ).
    C2 : array_like, (q2, n), optional
        Internal output matrix (what the neighbours see); default none (``q2 = 0``), as
        in a model file without ``C2``.
    D : array_like, (n, p), optional
        Internal input matrix; default none (``p = 0``, an ``(n, 0)`` array), as in a
        model file without ``D``.
    G : array_like, (n, r)
        Diffusion matrix, ``r`` independent Brownian motions (the paper's ``G ∈ R^n``
        is ``r = 1``; a 1-D array of length n is taken as that column). Required (a
        keyword after the defaults): pass ``G=0`` for a deterministic subsystem.
    b : array_like, (n,), optional
        Constant drift; default 0.

    Scalars are accepted everywhere for the scalar (``n = m = 1``) case, as in the
    paper's room model.

    Raises
    ------
    InvalidArgumentError
        A shape does not fit or an entry is NaN / infinite (the message names the matrix).
    """

    def __init__(
        self,
        A: Any,
        B: Any,
        C1: Any = None,
        C2: Any = None,
        D: Any = None,
        G: Any = None,
        b: Any = None,
    ) -> None:
        A = _v.matrix(A, "A", None, None)
        if A.shape[0] != A.shape[1]:
            raise InvalidArgumentError(f"A must be square, got shape {A.shape}", argument="A")
        n = A.shape[0]
        if G is None:
            raise InvalidArgumentError(
                "G: the diffusion matrix is required (G=0 for a deterministic subsystem)",
                argument="G",
            )
        if C1 is None:
            C1 = np.eye(n)
        if C2 is None:
            C2 = np.zeros((0, n))
        if D is None:
            D = np.zeros((n, 0))
        if b is None:
            b = np.zeros(n)
        if np.ndim(G) == 0:
            try:
                g0: float | None = float(G)
            except (TypeError, ValueError):
                g0 = None  # not a number: _validation.matrix names G below
            if g0 == 0.0:
                G = np.zeros((n, 1))
        self.A = A
        self.B = _v.matrix(B, "B", n, None)
        self.C1 = _v.matrix(C1, "C1", None, n)
        self.C2 = _v.matrix(C2, "C2", None, n)
        D_arr = np.array(D, dtype=float)
        if D_arr.size == 0:
            self.D = np.zeros((n, 0))
        else:
            self.D = _v.matrix(D, "D", n, None)
        self.G = _v.matrix(G, "G", n, None)
        b_arr = np.array(b, dtype=float)
        if b_arr.ndim == 0:
            b_arr = np.full(n, float(b_arr)) if n == 1 else b_arr.reshape(1)
        b_arr = b_arr.reshape(-1)
        if b_arr.shape[0] != n:
            raise InvalidArgumentError(
                f"b has length {b_arr.shape[0]}, expected n = {n}", argument="b"
            )
        self.b = _v.finite(b_arr, "b")
        for arr in (self.A, self.B, self.C1, self.C2, self.D, self.G, self.b):
            arr.setflags(write=False)
        self._key: str | None = None

    @classmethod
    def from_statespace(
        cls,
        sys: Any,
        *,
        G: Any,
        C2: Any = None,
        D: Any = None,
        b: Any = None,
    ) -> AffineSubsystem:
        """A subsystem from a continuous-time state-space model, e.g. python-control's
        ``StateSpace`` (any object with ``A``, ``B``, ``C``, ``D`` attributes).

        The mapping: ``sys.A → A``, ``sys.B → B``, ``sys.C → C1`` (the external output
        ζ1 = C1 ξ). ``sys.D`` is the *feedthrough* of ``y = Cx + Du``, which ctabs'
        outputs do not have: it must be zero, else refused. It is *not* the internal
        input matrix ``D`` of ``Eq_5a`` (how the neighbours' outputs enter), which is
        the argument ``D`` here, like the noise ``G``, the internal output ``C2`` and
        the drift ``b`` that a state-space model does not carry.

        Parameters
        ----------
        sys : object with ``A``, ``B``, ``C``, ``D``
            A continuous-time model (``sys.dt`` 0 or None when present).
        G : array_like, (n, r)
            Diffusion matrix (required; 0 for a deterministic subsystem).
        C2, D, b : array_like, optional
            As in :class:`AffineSubsystem` (defaults: no internal output, no internal
            input, b = 0).

        Raises
        ------
        InvalidArgumentError
            ``sys`` lacks a matrix, is discrete-time, or has a nonzero feedthrough.
        """
        mats = {}
        for k in ("A", "B", "C", "D"):
            if not hasattr(sys, k):
                raise InvalidArgumentError(
                    f"sys: need a state-space model with attributes A, B, C, D (e.g. "
                    f"control.StateSpace); {type(sys).__name__} has no {k}",
                    argument="sys",
                )
            mats[k] = getattr(sys, k)
        dt = getattr(sys, "dt", 0)
        if dt not in (0, None) and dt is not False:
            raise InvalidArgumentError(
                f"sys: a discrete-time model (dt = {dt!r}); ctabs takes continuous-time "
                "subsystems (dt = 0) and samples them itself with τ",
                argument="sys",
            )
        try:
            feed = np.asarray(mats["D"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidArgumentError(f"sys: D is not numeric: {exc}", argument="sys") from None
        if feed.size and np.any(feed != 0):
            raise InvalidArgumentError(
                "sys: D (the feedthrough of y = Cx + Du) is nonzero; ctabs' outputs are "
                "ζ1 = C1 ξ without feedthrough. sys.D is not the internal-input matrix D "
                "of the subsystem (pass that as D=)",
                argument="sys",
            )
        return cls(mats["A"], mats["B"], mats["C"], C2, D, G, b)

    # dimensions (n, m, p, q1, q2 from _SubsystemDims) ---------------------------------
    @property
    def r(self) -> int:
        """Number of independent Brownian motions."""
        return int(self.G.shape[1])

    def key(self) -> str:
        """A content hash: two subsystems with equal matrices have equal keys."""
        if self._key is None:
            h = hashlib.sha256()
            for arr in (self.A, self.B, self.C1, self.C2, self.D, self.G, self.b):
                h.update(str(arr.shape).encode())
                h.update(np.ascontiguousarray(arr).tobytes())
            self._key = h.hexdigest()
        return self._key

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, AffineSubsystem):
            return NotImplemented
        return self is other or self.key() == other.key()

    def __hash__(self) -> int:
        return hash(self.key())

    def __repr__(self) -> str:
        return (
            f"AffineSubsystem(n={self.n}, m={self.m}, p={self.p}, q1={self.q1}, "
            f"q2={self.q2}, r={self.r})"
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain lists, for JSON."""
        return {k: getattr(self, k).tolist() for k in ("A", "B", "C1", "C2", "D", "G", "b")}


# Bytes per subsystem of building a ring or line network (the list of N references, the
# group bookkeeping, and per coupling entry the COO triplets and the CSR copy): the
# tracemalloc peak of Network.ring at N = 10^6, p = 1 is 100 bytes per subsystem; these
# constants give 224, so the estimate errs on the side of refusing.
_NETWORK_BYTES_PER_SUBSYSTEM = 96
_NETWORK_BYTES_PER_COUPLING_ENTRY = 64


def _topology_args(subsystem: Any, n: Any, weight: Any, minimum: int) -> tuple[int, float]:
    """``n`` an integer >= ``minimum`` whose network fits in memory, ``weight`` finite."""
    if not isinstance(subsystem, AffineSubsystem):
        raise InvalidArgumentError(
            f"subsystem: need an AffineSubsystem, got {type(subsystem).__name__}", "subsystem"
        )
    n = _v.integer(n, "n", minimum=minimum)
    weight = _v.real(weight, "weight")
    from ctabs.abstraction.mdp import default_memory_limit

    entries = 2 * n * max(subsystem.p, 1)
    need = n * _NETWORK_BYTES_PER_SUBSYSTEM + entries * _NETWORK_BYTES_PER_COUPLING_ENTRY
    limit = default_memory_limit()
    if need > limit:
        raise MemoryLimitError(
            f"n: a network of {n} subsystems needs about {need / 2**30:.3g} GiB to build, "
            f"above the memory limit of {limit / 2**30:.3g} GiB",
            need,
            limit,
        )
    return n, weight


def _ring_matrix(n: int, weight: float, cyclic: bool) -> sp.csr_matrix:
    i = np.arange(n - 1)
    rows = np.concatenate([i, i + 1])
    cols = np.concatenate([i + 1, i])
    if cyclic:
        rows = np.concatenate([rows, [0, n - 1]])
        cols = np.concatenate([cols, [n - 1, 0]])
    data = np.full(rows.shape[0], float(weight))
    return sp.csr_matrix((data, (rows, cols)), shape=(n, n))


@dataclass(frozen=True, eq=False)
class Classes:
    """A partition of N items into classes of identical ones, numbered in order of first
    appearance. Identical subsystems share one certificate, one MDP and one controller,
    so this is the one grouping every stage uses: :attr:`Network.classes` groups the
    subsystems, ``Classes.of_items(network_certificate.certificates)`` the certificates.

    Attributes
    ----------
    representatives : list
        The first item of each class.
    of : ndarray of int64, (N,)
        The class of each item (read-only).
    members : list of ndarray of int64
        The items of each class, in increasing order (read-only).
    """

    representatives: list[Any]
    of: np.ndarray
    members: list[np.ndarray]

    @classmethod
    def of_items(
        cls, items: Sequence[Any], key: Callable[[Any], Hashable] | None = None
    ) -> Classes:
        """Group ``items`` by object identity and, with ``key``, merge distinct objects
        whose keys are equal. Identity is vectorized over the ids, so 10^6 references to
        one object cost one sort, and ``key`` is called once per distinct object."""
        items = list(items)
        if not items:
            none = np.zeros(0, dtype=np.int64)
            none.flags.writeable = False
            return cls([], none, [])
        ids = np.fromiter(map(id, items), dtype=np.int64, count=len(items))
        _, first, inv = np.unique(ids, return_index=True, return_inverse=True)
        by_first = np.argsort(first, kind="stable")
        rank = np.empty_like(by_first)
        rank[by_first] = np.arange(by_first.size)
        objects = [items[int(i)] for i in first[by_first]]
        if key is None:
            reps = objects
            class_of_object = np.arange(len(objects), dtype=np.int64)
        else:
            by_key: dict[Hashable, int] = {}
            reps = []
            class_of_object = np.empty(len(objects), dtype=np.int64)
            for j, o in enumerate(objects):
                g = by_key.setdefault(key(o), len(reps))
                if g == len(reps):
                    reps.append(o)
                class_of_object[j] = g
        of = class_of_object[rank[inv.reshape(-1)]]
        order = np.argsort(of, kind="stable")
        members = np.split(order, np.cumsum(np.bincount(of, minlength=len(reps)))[:-1])
        for a in (of, *members):
            a.flags.writeable = False
        return cls(reps, of, members)

    def __len__(self) -> int:
        return len(self.representatives)


class Network:
    """Interconnection of subsystems: ``w = M [ζ2_1; …; ζ2_N]``.

    Parameters
    ----------
    subsystems : sequence of AffineSubsystem
        The same object may repeat (a ring of identical rooms stores one object).
    coupling : array_like or scipy.sparse matrix, (Σ p_i, Σ q2_i)
        The coupling matrix M; any real entries. Stored as CSR.

    Attributes
    ----------
    subsystems : list of AffineSubsystem
    coupling : scipy.sparse.csr_matrix
    classes : Classes
        The groups of identical subsystems (equal objects or equal data); identical
        subsystems share one certificate and one abstraction.
    group_of : ndarray of int, (N,)
        ``classes.of``: index of each subsystem's group.
    groups : list of ndarray of int
        ``classes.members``: the members of each group.
    representatives : list of AffineSubsystem
        ``classes.representatives``.
    """

    def __init__(self, subsystems: Sequence[AffineSubsystem], coupling: Any) -> None:
        subsystems = list(subsystems)
        if not subsystems:
            raise InvalidArgumentError("a network needs at least one subsystem", "subsystems")
        for i, s in enumerate(subsystems):
            if not isinstance(s, AffineSubsystem):
                raise InvalidArgumentError(
                    f"subsystems[{i}] is a {type(s).__name__}, not an AffineSubsystem",
                    argument="subsystems",
                )
        self.subsystems = subsystems
        # identical subsystems: the same object (cheap for 10^6 copies of one room), or
        # equal data
        self.classes = Classes.of_items(subsystems, key=AffineSubsystem.key)
        self.group_of = self.classes.of
        self.representatives: list[AffineSubsystem] = self.classes.representatives
        self.groups = self.classes.members
        reps, group_of = self.representatives, self.group_of

        p = np.array([r.p for r in reps], dtype=np.int64)[group_of]
        q2 = np.array([r.q2 for r in reps], dtype=np.int64)[group_of]
        self.p_offsets = np.concatenate([[0], np.cumsum(p)])
        self.q2_offsets = np.concatenate([[0], np.cumsum(q2)])
        shape = (int(self.p_offsets[-1]), int(self.q2_offsets[-1]))

        if sp.issparse(coupling):
            M = sp.csr_matrix(coupling, dtype=float)
        else:
            arr = _v._numeric_array(coupling, "coupling")
            if arr.size == 0:
                arr = np.zeros(shape)
            if arr.ndim != 2:
                raise InvalidArgumentError(
                    f"coupling must be a matrix, got {arr.ndim} dimensions", argument="coupling"
                )
            M = sp.csr_matrix(arr)
        if M.shape != shape:
            raise InvalidArgumentError(
                f"coupling has shape {M.shape}, expected (Σp_i, Σq2_i) = {shape}",
                argument="coupling",
            )
        M.sum_duplicates()
        _v.finite(M.data, "coupling")
        M.eliminate_zeros()
        self.coupling = M

    @property
    def n_subsystems(self) -> int:
        """Number of subsystems N."""
        return len(self.subsystems)

    def __len__(self) -> int:
        return len(self.subsystems)

    def __repr__(self) -> str:
        return (
            f"Network(N={self.n_subsystems}, groups={len(self.groups)}, "
            f"coupling nnz={self.coupling.nnz})"
        )

    # topologies ---------------------------------------------------------------------
    @classmethod
    def ring(cls, subsystem: AffineSubsystem, n: int, weight: float = 1.0) -> Network:
        """``n`` copies of ``subsystem`` on a ring: ``w_i = weight·(ζ2_{i-1} + ζ2_{i+1})``.

        This is the case study's coupling (``m_{i,i±1} = m_{1,n} = m_{n,1} = 1``). Needs
        ``p = q2`` (the coupling per edge is ``weight·I``) and ``n ≥ 3``.
        """
        if isinstance(n, int | np.integer) and not isinstance(n, bool) and n < 3:
            raise InvalidArgumentError(f"n: a ring needs n >= 3 subsystems, got {n}", argument="n")
        n, weight = _topology_args(subsystem, n, weight, 3)
        cls._check_square_coupling(subsystem)
        M = _ring_matrix(n, weight, cyclic=True)
        if subsystem.p > 1:
            M = sp.kron(M, sp.identity(subsystem.p), format="csr")
        return cls([subsystem] * n, M)

    @classmethod
    def line(cls, subsystem: AffineSubsystem, n: int, weight: float = 1.0) -> Network:
        """``n`` copies of ``subsystem`` on a path: ``w_i = weight·(ζ2_{i-1} + ζ2_{i+1})``
        (missing neighbours at the ends contribute nothing). Needs ``p = q2``."""
        n, weight = _topology_args(subsystem, n, weight, 1)
        cls._check_square_coupling(subsystem)
        M = _ring_matrix(n, weight, cyclic=False) if n > 1 else sp.csr_matrix((1, 1))
        if subsystem.p > 1:
            M = sp.kron(M, sp.identity(subsystem.p), format="csr")
        return cls([subsystem] * n, M)

    @classmethod
    def from_edges(
        cls,
        subsystems: Sequence[AffineSubsystem],
        edges: Iterable[tuple[int, int]],
        weights: Iterable[Any] | None = None,
    ) -> Network:
        """A network from directed edges ``(i, j)``: subsystem ``i`` receives ``ζ2_j``.

        Parameters
        ----------
        subsystems : sequence of AffineSubsystem
        edges : iterable of (i, j)
            ``w_i += W_e ζ2_j``. Repeated edges add up.
        weights : iterable, optional
            Per edge a scalar (the block ``weight·I``, needs ``p_i = q2_j``) or a
            ``(p_i, q2_j)`` matrix. Default 1.
        """
        net = cls(subsystems, _zeros_for(subsystems))
        try:
            edges = [(_v.integer(i, "edges"), _v.integer(j, "edges")) for i, j in edges]
        except (TypeError, ValueError) as exc:
            if isinstance(exc, InvalidArgumentError):
                raise
            raise InvalidArgumentError(
                f"edges: need pairs (i, j) of subsystem indices ({exc})", "edges"
            ) from None
        ws = [1.0] * len(edges) if weights is None else list(weights)
        if len(ws) != len(edges):
            raise InvalidArgumentError(
                f"{len(ws)} weights for {len(edges)} edges", argument="weights"
            )
        N = net.n_subsystems
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        data: list[np.ndarray] = []
        for e, ((i, j), w) in enumerate(zip(edges, ws, strict=True)):
            if not (0 <= i < N and 0 <= j < N):
                raise InvalidArgumentError(
                    f"edges[{e}] = ({i}, {j}) refers to a subsystem outside 0..{N - 1}",
                    argument="edges",
                )
            pi, qj = net.subsystems[i].p, net.subsystems[j].q2
            W = _v._numeric_array(w, "weights")
            if not np.all(np.isfinite(W)):
                raise InvalidArgumentError(
                    f"weights: the weight of edge {e} is not finite", argument="weights"
                )
            if W.ndim == 0:
                if pi != qj:
                    raise InvalidArgumentError(
                        f"weights[{e}] (edge ({i}, {j})) is a scalar but p_{i} = {pi} != "
                        f"q2_{j} = {qj}; give a ({pi}, {qj}) matrix",
                        argument="weights",
                    )
                W = float(W) * np.eye(pi)
            if W.shape != (pi, qj):
                raise InvalidArgumentError(
                    f"weight of edge {e} has shape {W.shape}, expected ({pi}, {qj})",
                    argument="weights",
                )
            r, c = np.nonzero(np.ones_like(W, dtype=bool))
            rows.append(r + net.p_offsets[i])
            cols.append(c + net.q2_offsets[j])
            data.append(W[r, c])
        shape = net.coupling.shape
        if rows:
            M = sp.csr_matrix(
                (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=shape
            )
        else:
            M = sp.csr_matrix(shape)
        return cls(net.subsystems, M)

    @staticmethod
    def _check_square_coupling(subsystem: AffineSubsystem) -> None:
        if subsystem.p != subsystem.q2:
            raise InvalidArgumentError(
                f"this topology couples ζ2 of one subsystem into w of the next with weight·I, "
                f"which needs p = q2; got p = {subsystem.p}, q2 = {subsystem.q2}",
                argument="subsystem",
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain lists for JSON: one entry per group plus the coupling in COO form."""
        M = self.coupling.tocoo()
        return {
            "n_subsystems": self.n_subsystems,
            "groups": [
                {"subsystem": r.to_dict(), "members": g.tolist()}
                for r, g in zip(self.representatives, self.groups, strict=True)
            ],
            "coupling": {
                "shape": list(M.shape),
                "row": M.row.tolist(),
                "col": M.col.tolist(),
                "data": M.data.tolist(),
            },
        }


def _zeros_for(subsystems: Sequence[AffineSubsystem]) -> sp.csr_matrix:
    p = sum(s.p for s in subsystems)
    q2 = sum(s.q2 for s in subsystems)
    return sp.csr_matrix((p, q2))
