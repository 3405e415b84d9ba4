"""Finite MDPs: the abstraction's transition kernel (eq. ``Eq:1``) in sparse form.

Rows are choices, grouped by state (CSR with row groups, as in Storm and PRISM); column
indices are ``uint32`` and probabilities ``float64``. One absorbing sink state collects
everything that leaves the grid and every probability dropped by truncation, so safety
values computed on the kernel are lower bounds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ctabs import _core, _interrupt
from ctabs import _validation as _v
from ctabs._validation import _numeric_array
from ctabs.abstraction.grid import Grid, as_matrix, as_vector
from ctabs.exceptions import InvalidArgumentError

__all__ = ["FiniteMDP", "ShiftStructure", "build_mdp", "default_memory_limit"]

# Covariances with |correlation| below this are treated as diagonal: the effect on any
# cell probability is of the same order, far below the truncation cutoffs in use.
_CORRELATION_TOL = 1e-12


def default_memory_limit() -> int:
    """80 % of the machine's memory (``MemTotal`` of ``/proc/meminfo``), in bytes.

    Falls back to ``os.sysconf`` where ``/proc/meminfo`` is missing.
    """
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(0.8 * int(line.split()[1]) * 1024)
    except OSError:
        pass
    try:
        return int(0.8 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def _memory_limit(memory_limit: object) -> int:
    """``memory_limit`` validated as a positive int of bytes; None -> the default."""
    if memory_limit is None:
        return default_memory_limit()
    limit = _v.integer(memory_limit, "memory_limit", minimum=1, maximum=None)
    # the core counts bytes in 64 bits; a larger limit is no limit
    return min(limit, 2**64 - 1)


@dataclass(frozen=True, eq=False)
class ShiftStructure:
    """The data of a shift-form abstraction ``Π(x + ν̂ + D̃ŵ + R̃ς)``.

    Enough to rebuild any kernel row, and all the structured engine needs: the kernel is
    shift-invariant (docs/method.md §2), so one stencil per input shift serves every row.

    Attributes
    ----------
    grid : Grid
    inputs : ndarray, shape (n_u, dim)
        Abstract input shifts ν̂.
    noise_std : ndarray, shape (dim,)
        Per-axis standard deviation σ_j of ``R̃ς`` (0: deterministic on that axis).
    D_tilde : ndarray, shape (dim, p), or None
    w_points : ndarray, shape (n_w, p), or None
        Internal inputs ŵ (adversarial: max over ν̂ of min over ŵ).
    cutoff : float
        Truncation threshold on each axis's 1-D cell probabilities.
    noise_cov : ndarray, shape (dim, dim), or None
        The covariance ``R̃R̃ᵀ`` when it is not diagonal (correlated noise: the kernel's
        stencil is non-separable, docs/method.md "Correlated noise"); None otherwise.
    """

    grid: Grid
    inputs: NDArray[np.float64]
    noise_std: NDArray[np.float64]
    D_tilde: NDArray[np.float64] | None
    w_points: NDArray[np.float64] | None
    cutoff: float
    noise_cov: NDArray[np.float64] | None = None

    @property
    def n_inputs(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def n_internal(self) -> int:
        return 1 if self.w_points is None else int(self.w_points.shape[0])

    @property
    def shifts(self) -> NDArray[np.float64]:
        """Total shift ``ν̂ + D̃ŵ`` per choice, shape ``(n_u * n_w, dim)``, u-major."""
        return _shifts(self.inputs, self.D_tilde, self.w_points)


def _shifts(
    inputs: NDArray[np.float64],
    D_tilde: NDArray[np.float64] | None,
    w_points: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    if D_tilde is None or w_points is None:
        return np.ascontiguousarray(inputs)
    dw = w_points @ D_tilde.T  # (n_w, dim)
    s = inputs[:, None, :] + dw[None, :, :]
    return np.ascontiguousarray(s.reshape(-1, inputs.shape[1]))


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


class FiniteMDP:
    """A finite MDP with one row per choice, the rows of a state contiguous.

    Build one with :func:`build_mdp` (the abstraction ``Eq:1``) or
    :meth:`FiniteMDP.from_csr` (any MDP).

    Attributes
    ----------
    n_states : int
        Number of states, the sink included.
    n_choices, nnz : int
        Rows and stored nonzeros (``nnz`` also known without a stored kernel).
    sink : int or None
        Index of the absorbing sink (``grid.n_cells`` for :func:`build_mdp`).
    dropped_mass : float
        The largest probability a row sends to the sink by truncation alone (not by
        leaving the grid); never renormalized onto other cells.
    n_internal : int
        Internal-input choices per input (consecutive rows of a state); with
        ``n_internal > 1`` values are max over inputs of min over internal inputs.
    grid : Grid or None
    structure : ShiftStructure or None
        Set when the structured engine can apply.
    materialized : bool
        Whether the kernel is stored (``build_mdp(..., materialize=False)`` stores none).
    """

    def __init__(
        self,
        *,
        n_states: int,
        n_choices: int,
        nnz: int,
        row_groups: NDArray[np.int64] | None,
        indptr: NDArray[np.int64] | None,
        indices: NDArray[np.uint32] | None,
        data: NDArray[np.float64] | None,
        n_internal: int = 1,
        sink: int | None = None,
        dropped_mass: float = 0.0,
        grid: Grid | None = None,
        structure: ShiftStructure | None = None,
    ) -> None:
        self.n_states = int(n_states)
        self.n_choices = int(n_choices)
        self.nnz = int(nnz)
        self.n_internal = int(n_internal)
        self.sink = sink
        self.dropped_mass = float(dropped_mass)
        self.grid = grid
        self.structure = structure
        self._row_groups = None if row_groups is None else _readonly(row_groups)
        self._indptr = None if indptr is None else _readonly(indptr)
        self._indices = None if indices is None else _readonly(indices)
        self._data = None if data is None else _readonly(data)

    def __repr__(self) -> str:
        return (
            f"FiniteMDP(n_states={self.n_states}, n_choices={self.n_choices}, nnz={self.nnz}, "
            f"n_internal={self.n_internal}, sink={self.sink}, "
            f"dropped_mass={self.dropped_mass:.3g}, materialized={self.materialized})"
        )

    @property
    def materialized(self) -> bool:
        return self._data is not None

    def _arrays(
        self,
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.uint32], NDArray[np.float64]]:
        if (
            self._row_groups is None
            or self._indptr is None
            or self._indices is None
            or self._data is None
        ):
            raise InvalidArgumentError(
                "mdp: this MDP was built with materialize=False and stores no kernel; only "
                "the structured engine can use it (rebuild with materialize=True)",
                "mdp",
            )
        return self._row_groups, self._indptr, self._indices, self._data

    @property
    def row_groups(self) -> NDArray[np.int64]:
        """Row-group starts, length ``n_states + 1`` (state ``s`` owns rows
        ``row_groups[s]:row_groups[s+1]``)."""
        return self._arrays()[0]

    @property
    def indptr(self) -> NDArray[np.int64]:
        return self._arrays()[1]

    @property
    def indices(self) -> NDArray[np.uint32]:
        return self._arrays()[2]

    @property
    def data(self) -> NDArray[np.float64]:
        return self._arrays()[3]

    @property
    def n_inputs(self) -> NDArray[np.int64]:
        """Number of inputs (choice groups) per state."""
        return np.diff(self.row_groups) // self.n_internal

    @classmethod
    def from_csr(
        cls,
        indptr: ArrayLike,
        indices: ArrayLike,
        data: ArrayLike,
        row_groups: ArrayLike,
        n_internal: int = 1,
        sink: int | None = None,
    ) -> FiniteMDP:
        """An MDP from CSR arrays with row groups (Storm's / PRISM's layout).

        Parameters
        ----------
        indptr : array_like of int, shape (n_choices + 1,)
        indices : array_like of int, shape (nnz,)
            Successor states, ``0 <= j < n_states``.
        data : array_like of float, shape (nnz,)
            Probabilities: finite, non-negative, each row summing to 1 within 1e-9.
        row_groups : array_like of int, shape (n_states + 1,)
            State ``s`` owns rows ``row_groups[s]:row_groups[s+1]`` (at least one).
        n_internal : int
            Consecutive rows per input; every state's row count must be a multiple.
        sink : int, optional
            An absorbing state that stands for "left the grid" (as ``build_mdp``'s
            ``grid.n_cells``): never safe and never a target, whatever a mask says. It
            must be absorbing (every row a self-loop of probability 1), else refused.
            Pass ``mdp.sink`` to rebuild an MDP from :meth:`to_scipy` with the same
            values.

        Raises
        ------
        InvalidArgumentError
            Naming the offending array and entry.
        """
        ip = _v.index_array(indptr, "indptr")
        rg = _v.index_array(row_groups, "row_groups")
        idx64 = _v.index_array(indices, "indices")
        try:
            dat = np.ascontiguousarray(np.asarray(data, dtype=np.float64).ravel())
        except (TypeError, ValueError) as e:
            raise InvalidArgumentError(f"data: not an array of numbers ({e})", "data") from None
        if np.ndim(data) != 1:
            raise InvalidArgumentError(f"data: need a 1-D array, got {np.shape(data)}", "data")
        if (
            isinstance(n_internal, bool)
            or not isinstance(n_internal, int | np.integer)
            or n_internal < 1
        ):
            raise InvalidArgumentError(
                f"n_internal: need an int >= 1, got {n_internal!r}", "n_internal"
            )
        if rg.shape[0] < 2:
            raise InvalidArgumentError(
                "row_groups: need at least one state (length >= 2)", "row_groups"
            )
        n_states = rg.shape[0] - 1
        if n_states >= 2**32:
            raise InvalidArgumentError(
                f"row_groups: {n_states} states exceed 2**32 - 1", "row_groups"
            )
        if idx64.size and (idx64.min() < 0 or idx64.max() >= n_states):
            k = int(np.flatnonzero((idx64 < 0) | (idx64 >= n_states))[0])
            raise InvalidArgumentError(
                f"indices: entry {k} = {int(idx64[k])} is not a state (n_states = {n_states})",
                "indices",
            )
        idx = np.ascontiguousarray(idx64.astype(np.uint32))
        _core.validate_csr(n_states, rg, ip, idx, dat, int(n_internal))
        if sink is not None:
            sink = _absorbing_state(sink, rg, ip, idx, dat, n_states)
        return cls(
            n_states=n_states,
            n_choices=ip.shape[0] - 1,
            nnz=dat.shape[0],
            row_groups=rg,
            indptr=ip,
            indices=idx,
            data=dat,
            n_internal=int(n_internal),
            sink=sink,
        )

    @classmethod
    def from_scipy(
        cls,
        matrix: Any,
        row_groups: ArrayLike,
        n_internal: int = 1,
        sink: int | None = None,
    ) -> FiniteMDP:
        """The inverse of :meth:`to_scipy`: an MDP from a sparse (n_choices, n_states)
        matrix and its row groups (see :meth:`from_csr` for ``n_internal`` and ``sink``).
        """
        if not sp.issparse(matrix):
            raise InvalidArgumentError(
                f"matrix: need a scipy.sparse matrix or array, got {type(matrix).__name__}",
                "matrix",
            )
        m = sp.csr_array(matrix)
        m.sort_indices()
        return cls.from_csr(m.indptr, m.indices, m.data, row_groups, n_internal, sink)

    def to_scipy(self) -> tuple[sp.csr_array, NDArray[np.int64]]:
        """``(matrix, row_groups)``: a ``scipy.sparse.csr_array`` of shape
        (n_choices, n_states) and a copy of the row-group starts (length n_states + 1).

        The array does not carry ``sink`` or ``n_internal``; rebuild with
        ``FiniteMDP.from_scipy(matrix, row_groups, mdp.n_internal, sink=mdp.sink)``.
        """
        rg, ip, idx, dat = self._arrays()
        itype = np.int32 if max(self.nnz, self.n_states) < 2**31 else np.int64
        m = sp.csr_array(
            (dat.copy(), idx.astype(itype), ip.astype(itype)),
            shape=(self.n_choices, self.n_states),
        )
        return m, rg.copy()

    def _labels(
        self,
        safe: ArrayLike | None,
        target: ArrayLike | None,
        init: ArrayLike | None,
    ) -> dict[str, NDArray[np.bool_]]:
        labels: dict[str, NDArray[np.bool_]] = {}
        if init is None:
            labels["init"] = np.ones(self.n_states, dtype=bool)
        else:
            labels["init"] = _v.mask(init, "init", self.n_states)
        if safe is not None:
            labels["safe"] = _v.mask(safe, "safe", self.n_states, sink=self.sink)
        if target is not None:
            labels["target"] = _v.mask(target, "target", self.n_states, sink=self.sink)
        return labels

    # ------------------------------------------------------------------ export

    def _export_model(
        self, policy: ArrayLike | None, what: str
    ) -> tuple[int, tuple[NDArray[Any], ...], int]:
        """``(n_states, (rg, ip, idx, dat), layers)`` of what an export writes: the MDP
        itself (``layers = 1``), or with ``policy`` its time-unrolled worst case."""
        if policy is None:
            if self.n_internal > 1:
                raise InvalidArgumentError(
                    f"policy: this MDP has internal inputs ŵ ({self.n_internal} per input), "
                    "and its values are max over inputs of min over ŵ. "
                    f"{what} cannot say that (Storm's DRN reader does not take games, and "
                    "PRISM's and Storm's explicit MDP files have one player): every "
                    "(input, ŵ) pair would become a choice that a model checker maximizes, "
                    "i.e. a controller that also picks ŵ. Pass `policy=` (e.g. a "
                    "SynthesisResult's policy) to export the worst case over ŵ for that "
                    "fixed policy instead (check it with Pmin / min over choices)",
                    "policy",
                )
            return self.n_states, self._arrays(), 1
        n, arrays, T = self._unrolled(policy)
        return n, arrays, T + 1

    def _unrolled(self, policy: ArrayLike) -> tuple[int, tuple[NDArray[Any], ...], int]:
        """The time-unrolled MDP of a fixed time-varying policy: state ``k·n + s`` is
        state ``s`` at step ``k`` (k = 0..T); at ``k < T`` its choices are the internal
        inputs ŵ of the policy's input ``policy[k, s]`` (rows ``u·n_w .. u·n_w + n_w − 1``
        of ``s``), leading to step ``k + 1``; at ``k = T`` one self-loop."""
        rg, ip, idx, dat = self._arrays()
        pol = np.asarray(policy)
        n, n_w = self.n_states, self.n_internal
        if pol.ndim != 2 or pol.shape[1] != n or pol.shape[0] < 1:
            raise InvalidArgumentError(
                f"policy: need shape (T, {n}) with T >= 1 (input index per step and "
                f"state), got {pol.shape}",
                "policy",
            )
        if pol.size and not np.issubdtype(pol.dtype, np.integer):
            raise InvalidArgumentError(f"policy: need integers, got dtype {pol.dtype}", "policy")
        T = int(pol.shape[0])
        u = pol.astype(np.int64)
        first = rg[:-1][None, :] + u * n_w  # (T, n): first row of the chosen input
        bad = (u < 0) | (first + n_w > rg[1:][None, :])
        if np.any(bad):
            k, st = (int(v) for v in np.argwhere(bad)[0])
            raise InvalidArgumentError(
                f"policy: entry [{k}, {st}] = {int(u[k, st])} is not an input of state {st} "
                f"(it has {int((rg[st + 1] - rg[st]) // n_w)})",
                "policy",
            )
        rows = (first[:, :, None] + np.arange(n_w)).reshape(-1)  # (T·n·n_w,) source rows
        lens = ip[rows + 1] - ip[rows]
        nnz = int(lens.sum()) + n  # + the last layer's self-loops
        need = nnz * 12 + (rows.size + n + 1) * 8 + (T + 1) * n * 8
        if need > default_memory_limit():
            from ctabs.exceptions import MemoryLimitError

            raise MemoryLimitError(
                f"policy: the time-unrolled MDP ({T + 1} steps × {n} states, {nnz} "
                f"transitions) needs about {need} bytes",
                need,
                default_memory_limit(),
            )
        starts = np.repeat(ip[rows], lens)
        offs = np.arange(int(lens.sum())) - np.repeat(np.cumsum(lens) - lens, lens)
        src = starts + offs
        layer = np.repeat(np.repeat(np.arange(T, dtype=np.int64), n * n_w), lens)
        indices = np.concatenate(
            [idx[src].astype(np.int64) + (layer + 1) * n, T * n + np.arange(n)]
        )
        data = np.concatenate([dat[src], np.ones(n)])
        indptr = np.concatenate([[0], np.cumsum(np.concatenate([lens, np.ones(n, np.int64)]))])
        row_groups = np.concatenate(
            [np.arange(T * n + 1, dtype=np.int64) * n_w, T * n * n_w + 1 + np.arange(n)]
        )
        if (T + 1) * n >= 2**32:
            raise InvalidArgumentError(
                f"policy: the time-unrolled MDP has {(T + 1) * n} states, beyond 2**32 - 1",
                "policy",
            )
        arrays = (
            np.ascontiguousarray(row_groups, dtype=np.int64),
            np.ascontiguousarray(indptr, dtype=np.int64),
            np.ascontiguousarray(indices.astype(np.uint32)),
            np.ascontiguousarray(data, dtype=np.float64),
        )
        return (T + 1) * n, arrays, T

    def unrolled_for_policy(self, policy: ArrayLike) -> FiniteMDP:
        """The worst case over ŵ of a fixed time-varying policy, as an ordinary MDP.

        State ``k * n_states + s`` is state ``s`` at step ``k`` (``k = 0..T``). At
        ``k < T`` its choices are the internal inputs ŵ of the input ``policy[k, s]``
        (one choice when ``n_internal == 1``) and lead to step ``k + 1``; the states of
        step ``T`` are absorbing. Its *minimum* over choices (Storm's ``Pmin``) of
        "safe for T steps" from ``(0, s)`` is the value of ``s`` under that policy
        against the worst ŵ; for the policy of :func:`ctabs.safety` it equals
        ``values[0]``. (Its maximum is a controller that also picks ŵ: not ctabs'
        semantics.) This is what the exporters write for ``policy=``.

        Parameters
        ----------
        policy : array_like of int, shape (T, n_states)
            Input index per step and state, as :attr:`SynthesisResult.policy`.

        Returns
        -------
        FiniteMDP
            ``(T + 1) * n_states`` states, ``n_internal = 1``; its ``sink`` is None (the
            sink of every step is a separate state ``k * n_states + sink``).
        """
        n, (rg, ip, idx, dat), _ = self._unrolled(policy)
        return FiniteMDP(
            n_states=n,
            n_choices=ip.shape[0] - 1,
            nnz=dat.shape[0],
            row_groups=rg,
            indptr=ip,
            indices=idx,
            data=dat,
        )

    def _export_labels(
        self,
        safe: ArrayLike | None,
        target: ArrayLike | None,
        init: ArrayLike | None,
        layers: int,
    ) -> dict[str, NDArray[np.bool_]]:
        labels = self._labels(safe, target, init)
        if layers == 1:
            return labels
        out = {k: np.tile(v, layers) for k, v in labels.items()}
        out["init"][self.n_states :] = False  # the unrolled model starts at step 0
        return out

    def to_drn(
        self,
        path: str | os.PathLike[str],
        safe: ArrayLike | None = None,
        target: ArrayLike | None = None,
        init: ArrayLike | None = None,
        *,
        policy: ArrayLike | None = None,
    ) -> Path:
        """Write Storm's DRN format (``stormpy.build_model_from_drn``, ``storm
        --explicit-drn``).

        Parameters
        ----------
        path : path-like
        safe, target : array_like of bool, shape (n_states,), optional
            Written as the state labels ``"safe"`` and ``"target"`` (the sink never
            carries them).
        init : array_like of bool, shape (n_states,), optional
            States labelled ``"init"``; default all, so Storm keeps (and reports) every
            state.
        policy : array_like of int, shape (T, n_states), optional
            Write :meth:`unrolled_for_policy` instead (labels repeated on every step,
            ``init`` on step 0 only). Required when ``n_internal > 1``: DRN has no
            max–min semantics (Storm's DRN reader refuses games), and writing every
            (input, ŵ) pair as a choice would silently let the model checker pick ŵ.

        Returns
        -------
        pathlib.Path

        Raises
        ------
        InvalidArgumentError
            ``n_internal > 1`` without ``policy`` (argument ``"policy"``), a malformed
            mask or policy.
        """
        n, (rg, ip, idx, dat), layers = self._export_model(policy, "DRN")
        labels = self._export_labels(safe, target, init, layers)
        p = Path(path)
        _core.write_model(str(p), "drn", n, rg, ip, idx, dat, list(labels.items()))
        return p

    def to_prism(
        self,
        prefix: str | os.PathLike[str],
        safe: ArrayLike | None = None,
        target: ArrayLike | None = None,
        init: ArrayLike | None = None,
        *,
        policy: ArrayLike | None = None,
    ) -> tuple[Path, Path, Path]:
        """Write PRISM's explicit files ``prefix.tra``, ``prefix.sta``, ``prefix.lab``.

        What ``prism -importtrans prefix.tra -importlabels prefix.lab -mdp`` (or
        ``-importmodel prefix.tra,sta,lab``) reads:

        - ``.tra``: the header ``states choices transitions``, then one line
          ``s c s' p`` per transition, states and their choices numbered from 0.
        - ``.lab``: ``0="init" 1="safe" ...``, then ``s: i j ...`` for every state with a
          label (labels as in :meth:`to_drn`).
        - ``.sta``: for an MDP on a grid, the header ``(i0,...,i{dim-1})`` and per state
          its cell multi-index ``s:(i0,...)`` (the sink: all ``-1``), followed by the
          cell centre, ``s:(i0,...) centre (x0,...)`` (``sink`` for the sink); PRISM
          reads the integers in parentheses and ignores the rest of the line (its
          state variables are integers). Otherwise ``(s)`` and ``s:(s)``. With
          ``policy`` a leading variable ``k`` (the step) is added.

        Storm reads PRISM's ``.tra`` only without the count header: use
        :meth:`to_storm` for Storm. ``policy`` as in :meth:`to_drn` (required when
        ``n_internal > 1``). Returns the three paths.
        """
        n, (rg, ip, idx, dat), layers = self._export_model(policy, "PRISM's explicit format")
        labels = self._export_labels(safe, target, init, layers)
        base = str(prefix)
        tra, sta, lab = Path(base + ".tra"), Path(base + ".sta"), Path(base + ".lab")
        _core.write_model(str(tra), "tra", n, rg, ip, idx, dat, [])
        self._write_sta(sta, layers)
        names = list(labels)
        with open(lab, "w") as f:
            f.write(" ".join(f'{i}="{nm}"' for i, nm in enumerate(names)) + "\n")
            f.write(_label_lines(labels, names, lambda ids: ": " + " ".join(ids)))
        return tra, sta, lab

    def to_storm(
        self,
        prefix: str | os.PathLike[str],
        safe: ArrayLike | None = None,
        target: ArrayLike | None = None,
        init: ArrayLike | None = None,
        *,
        policy: ArrayLike | None = None,
    ) -> tuple[Path, Path]:
        """Write Storm's explicit format, ``prefix.tra`` and ``prefix.lab``.

        What ``stormpy.build_model_from_explicit(prefix.tra, prefix.lab)`` and ``storm
        --explicit prefix.tra prefix.lab`` read as they are: ``.tra`` starts with the
        model type ``mdp`` (no count header, which Storm refuses), then ``s c s' p``
        lines as PRISM's; ``.lab`` is ``#DECLARATION`` / the label names / ``#END``,
        then ``s name ...`` per labelled state. Labels and ``policy`` as in
        :meth:`to_drn`. Returns the two paths.
        """
        n, (rg, ip, idx, dat), layers = self._export_model(policy, "Storm's explicit format")
        labels = self._export_labels(safe, target, init, layers)
        base = str(prefix)
        tra, lab = Path(base + ".tra"), Path(base + ".lab")
        _core.write_model(str(tra), "tra_storm", n, rg, ip, idx, dat, [])
        names = list(labels)
        with open(lab, "w") as f:
            f.write("#DECLARATION\n" + " ".join(names) + "\n#END\n")
            f.write(_label_lines(labels, names, lambda ids: " " + " ".join(ids), by_name=True))
        return tra, lab

    def _write_sta(self, path: Path, layers: int) -> None:
        g = self.grid
        on_grid = g is not None and self.sink == g.n_cells and self.n_states == g.n_cells + 1
        k_var = ["k"] if layers > 1 else []
        with open(path, "w") as f:
            if g is None or not on_grid:
                f.write("(" + ",".join([*k_var, "s"]) + ")\n")
                for k in range(layers):
                    pre = f"{k}," if k_var else ""
                    off = k * self.n_states
                    f.write("".join(f"{off + s}:({pre}{s})\n" for s in range(self.n_states)))
                return
            f.write("(" + ",".join([*k_var, *(f"i{j}" for j in range(g.dim))]) + ")\n")
            cells = np.arange(g.n_cells)
            multi = np.asarray(g.multi_index(cells)).tolist()
            centers = np.asarray(g.center_of(cells), dtype=float).tolist()
            body = [
                f"({','.join(map(str, m))}) centre ({','.join(repr(float(x)) for x in c)})"
                for m, c in zip(multi, centers, strict=True)
            ]
            body.append(f"({','.join(['-1'] * g.dim)}) sink (outside the grid)")
            for k in range(layers):
                pre = f"{k}," if k_var else ""
                off = k * self.n_states
                f.write("".join(f"{off + s}:({pre}{t[1:]}\n" for s, t in enumerate(body)))


def _label_lines(
    labels: dict[str, NDArray[np.bool_]],
    names: list[str],
    fmt: Any,
    by_name: bool = False,
) -> str:
    """One line per state with at least one label, ``s`` followed by ``fmt(ids)``."""
    if not names:
        return ""
    stack = np.stack([labels[nm] for nm in names])
    keys = names if by_name else [str(i) for i in range(len(names))]
    out = []
    for s in np.flatnonzero(stack.any(axis=0)).tolist():
        out.append(f"{s}{fmt([keys[i] for i in np.flatnonzero(stack[:, s]).tolist()])}\n")
    return "".join(out)


def _absorbing_state(
    sink: object,
    rg: NDArray[np.int64],
    ip: NDArray[np.int64],
    idx: NDArray[np.uint32],
    dat: NDArray[np.float64],
    n_states: int,
) -> int:
    """``sink`` checked to be a state whose every row is a self-loop of probability 1."""
    if isinstance(sink, bool) or not isinstance(sink, int | np.integer):
        raise InvalidArgumentError(f"sink: need a state index (int), got {sink!r}", "sink")
    s = int(sink)
    if not 0 <= s < n_states:
        raise InvalidArgumentError(f"sink: {s} is not a state (n_states = {n_states})", "sink")
    for r in range(int(rg[s]), int(rg[s + 1])):
        cols, vals = idx[ip[r] : ip[r + 1]], dat[ip[r] : ip[r + 1]]
        # validate_csr already checked the row sums to 1: all of it must stay on s
        nz = vals != 0
        if not np.all(cols[nz] == s):
            raise InvalidArgumentError(
                f"sink: state {s} is not absorbing (its choice {r - int(rg[s])} leads to "
                f"states {sorted(set(cols[nz].tolist()) - {s})[:5]})",
                "sink",
            )
    return s


def correlation_blocks(cov: ArrayLike) -> list[list[int]]:
    """The blocks of mutually correlated noisy axes of a covariance ``R̃R̃ᵀ``: connected
    components of the nonzero correlations (relative to ``σ_i σ_j``, tolerance
    ``_CORRELATION_TOL`` as in ``build_mdp``), each sorted; axes without noise are in no
    block. ``build_mdp`` integrates blocks of at most 3 axes."""
    c = np.asarray(cov, dtype=float)
    sd = np.sqrt(np.maximum(np.diag(c), 0.0))
    noisy = [j for j in range(c.shape[0]) if sd[j] > 0]
    linked = np.abs(c) > _CORRELATION_TOL * np.outer(sd, sd)
    blocks: list[list[int]] = []
    seen: set[int] = set()
    for j in noisy:
        if j in seen:
            continue
        stack, comp = [j], []
        seen.add(j)
        while stack:
            a = stack.pop()
            comp.append(a)
            for b in noisy:
                if b not in seen and linked[a, b]:
                    seen.add(b)
                    stack.append(b)
        blocks.append(sorted(comp))
    return blocks


def _eye_if_scalar(x: ArrayLike, dim: int, name: str) -> ArrayLike:
    """A scalar ``r`` stands for ``r·I`` (dim × dim)."""
    if np.ndim(x) != 0:
        return x
    try:
        if isinstance(x, str | bytes | bool | np.bool_):
            raise TypeError
        return np.eye(dim) * float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        raise InvalidArgumentError(f"{name}: not a number or matrix: {x!r}", name) from None


@_interrupt.guarded
def build_mdp(
    grid: Grid,
    inputs: ArrayLike,
    noise_std: ArrayLike | None = None,
    R_tilde: ArrayLike | None = None,
    D_tilde: ArrayLike | None = None,
    w_points: ArrayLike | None = None,
    cutoff: float = 1e-12,
    memory_limit: int | None = None,
    materialize: bool = True,
) -> FiniteMDP:
    """The finite abstraction ``x̂' = Π(x̂ + ν̂ + D̃ŵ + R̃ς)`` (eq. ``Eq:1``).

    States ``0 .. n_cells-1`` are the grid's cells (flat index), state ``n_cells`` the
    absorbing sink. The choices of a state are ``n_u × n_w``, u-major
    (``choice = iu * n_w + iw``); the sink has ``n_w`` self-loops. Gaussian cell
    probabilities are exact: per axis ``Φ((hi − m)/σ) − Φ((lo − m)/σ)`` evaluated with
    ``erfc`` on the interval's side of the mean, the row the product over axes.

    Truncation: on each axis the 1-D probabilities below ``cutoff`` are dropped; the mass
    ``1 − Σ kept`` goes to the sink, never renormalized, so safety probabilities computed
    on the kernel are lower bounds of the untruncated abstraction's.

    Parameters
    ----------
    grid : Grid
        The quantization Π on the box X̂.
    inputs : array_like, shape (n_u, dim)
        Abstract input shifts ν̂ (state dimension).
    noise_std : float or array_like, shape (dim,), optional
        Per-axis standard deviation of ``R̃ς``; 0 on an axis = deterministic there.
    R_tilde : array_like, shape (dim, r), optional
        Alternative to ``noise_std``. A non-diagonal ``R̃R̃ᵀ`` (correlated noise) is
        integrated as rectangle probabilities of a correlated Gaussian, each a lower
        bound (its stated error, at most about 1e-14, subtracted; the rest of the row
        goes to the sink), for blocks of at most 3 mutually correlated axes; a larger
        block is refused. See docs/method.md "Correlated noise".
    D_tilde : array_like, shape (dim, p), optional
    w_points : array_like, shape (n_w, p), optional
        Internal inputs ŵ, adversarial (max over ν̂ of min over ŵ). Give both or neither.
    cutoff : float
        Truncation threshold in [0, 1) (0: keep every cell with nonzero probability).
    memory_limit : int, optional
        Bytes the stored kernel may use; default 80 % of the machine's memory. The need
        is computed exactly before anything is allocated.
    materialize : bool
        ``False``: store no kernel (only the structured engine can run on the result;
        ``nnz`` and ``dropped_mass`` are still computed).

    Returns
    -------
    FiniteMDP

    Raises
    ------
    InvalidArgumentError
        An argument is malformed (named in the error).
    MemoryLimitError
        The kernel would exceed ``memory_limit`` (the error states the estimate).
    """
    if not isinstance(grid, Grid):
        raise InvalidArgumentError(f"grid: need a ctabs.Grid, got {type(grid).__name__}", "grid")
    dim = grid.dim
    u = as_matrix(inputs, "inputs", dim)
    if noise_std is not None and R_tilde is not None:
        raise InvalidArgumentError("give at most one of `noise_std` and `R_tilde`", "R_tilde")
    noise_cov: NDArray[np.float64] | None = None
    if R_tilde is not None:
        # A scalar r means R̃ = r·I.
        R = as_matrix(_eye_if_scalar(R_tilde, dim, "R_tilde"), "R_tilde")
        if R.shape[0] != dim:
            raise InvalidArgumentError(f"R_tilde: need shape ({dim}, r), got {R.shape}", "R_tilde")
        cov = R @ R.T
        d = np.sqrt(np.diag(cov))
        off = np.abs(cov - np.diag(np.diag(cov)))
        scale = np.outer(d, d)
        if not np.all(np.isfinite(cov)):
            raise InvalidArgumentError("R_tilde: R_tilde R_tilde^T is not finite", "R_tilde")
        if np.any(off > _CORRELATION_TOL * scale):
            noise_cov = np.ascontiguousarray((cov + cov.T) / 2)
        sigma = d
    elif noise_std is not None:
        sigma = as_vector(noise_std, "noise_std", dim)
        if np.any(sigma < 0):
            j = int(np.flatnonzero(sigma < 0)[0])
            raise InvalidArgumentError(
                f"noise_std: axis {j} has a negative standard deviation {float(sigma[j])!r}",
                "noise_std",
            )
    else:
        sigma = np.zeros(dim)
    Dt: NDArray[np.float64] | None = None
    W: NDArray[np.float64] | None = None
    if (D_tilde is None) != (w_points is None):
        missing = "w_points" if w_points is None else "D_tilde"
        raise InvalidArgumentError(
            f"{missing}: `D_tilde` and `w_points` go together (give both or neither)", missing
        )
    if D_tilde is not None and w_points is not None:
        Dt = _numeric_array(_eye_if_scalar(D_tilde, dim, "D_tilde"), "D_tilde")
        if Dt.ndim == 1 and dim == 1:
            Dt = Dt[None, :]
        Dt = as_matrix(Dt, "D_tilde")
        if Dt.shape[0] != dim:
            raise InvalidArgumentError(f"D_tilde: need shape ({dim}, p), got {Dt.shape}", "D_tilde")
        Wa = _numeric_array(w_points, "w_points")
        if Wa.ndim == 1 and Dt.shape[1] == 1:
            Wa = Wa[:, None]
        W = as_matrix(Wa, "w_points", Dt.shape[1])
    cut = _v.real(cutoff, "cutoff", lo=0.0, hi=1.0, hi_open=True)
    limit = _memory_limit(memory_limit)
    if not isinstance(materialize, bool | np.bool_):
        raise InvalidArgumentError(
            f"materialize: need True or False, got {materialize!r}", "materialize"
        )
    shifts = _shifts(u, Dt, W)
    if not np.all(np.isfinite(shifts)):
        raise InvalidArgumentError("inputs: ν̂ + D̃ŵ overflows to a non-finite shift", "inputs")
    n_w = 1 if W is None else W.shape[0]
    if noise_cov is not None:
        out = _core.build_correlated_kernel(
            grid._core,
            shifts,
            noise_cov,
            cut,
            n_w,
            limit,
            bool(materialize),
        )
    else:
        out = _core.build_kernel(
            grid._core,
            shifts,
            np.ascontiguousarray(sigma),
            cut,
            n_w,
            limit,
            bool(materialize),
        )
    structure = ShiftStructure(
        grid=grid,
        inputs=_readonly(u.copy()),
        noise_std=_readonly(np.array(sigma, dtype=float)),
        D_tilde=None if Dt is None else _readonly(Dt.copy()),
        w_points=None if W is None else _readonly(W.copy()),
        cutoff=cut,
        noise_cov=None if noise_cov is None else _readonly(noise_cov.copy()),
    )
    if "plan" in out:
        # the correlated stencils the unmaterialized build just computed
        from ctabs.abstraction._structured import adopt

        adopt(structure, out["plan"])
    return FiniteMDP(
        n_states=out["n_states"],
        n_choices=out["n_choices"],
        nnz=out["nnz"],
        row_groups=out.get("row_groups"),
        indptr=out.get("indptr"),
        indices=out.get("indices"),
        data=out.get("data"),
        n_internal=n_w,
        sink=grid.n_cells,
        dropped_mass=out["dropped_mass"],
        grid=grid,
        structure=structure,
    )
