"""Refinement of abstract controllers to the concrete subsystems (interface ``Eq_405a``).

The abstract controller of a subsystem is the time-varying policy synthesized on its
finite MDP: at step ``k`` in abstract state ``ξ̂(k)`` it applies the abstract input
``ν̂(k)``. The concrete subsystem follows the abstract one through the interface of the
paper's appendix (``Eq_405a``), with the feedback ``F`` on the sampled error (docs/method.md §8)::

    ν(t) = K(ξ(t) − Pξ̂(k)) − Qξ̂(k) + F(ξ(kτ) − Pξ̂(k)) + H(w(kτ) − ŵ(k)) − H w(t),

for ``kτ ≤ t < (k+1)τ``, where ``ŵ(k) = M̂ [Ĉ2_1 ξ̂_1(k); …]`` comes from the
neighbours' abstract states (``Ĉ2 = C2 P``, ``M̂ = M`` by ``Con_2a``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctabs.app.policy_store import PolicyRef
from ctabs.exceptions import InvalidArgumentError

__all__ = ["AbstractController", "Controller", "Interface", "load_controller", "load_controllers"]

#: Version of the controller files written by :meth:`Controller.save`.
CONTROLLER_FORMAT = 1


@dataclass
class AbstractController:
    """A time-varying policy on the finite MDP of one subsystem.

    Parameters
    ----------
    grid : ctabs.Grid
        The quantization Π of ``X̂`` (cell centres are the abstract states).
    inputs : ndarray, (n_u, n̂)
        Abstract input shifts ν̂ (the abstract state dimension n̂, ``time-discretized``).
    policy : ndarray of int, (T, n_cells + 1), or ctabs.app.policy_store.PolicyRef
        Input index per step and state (the sink is the last state). A
        :class:`~ctabs.app.policy_store.PolicyRef` (a policy in a store, docs/distributed.md)
        is mapped read-only; pickling the controller then sends the reference only, and
        :meth:`abstract_input` reads one step's row at a time from the file.
    noise_std : ndarray, (n,), optional
        Per-axis standard deviation of ``R̃ς`` (diagonal ``R̃``); None for R̃ = 0.
    D_tilde : ndarray, (n, p), optional
        Internal-input matrix of the abstraction; None for D̃ = 0.
    R_tilde : ndarray, (n, r), optional
        The abstraction's noise matrix when its covariance R̃R̃ᵀ is not diagonal
        (correlated noise); then ``noise_std`` holds only the marginal σ_j and ς is drawn
        through R̃.
    """

    grid: Any
    inputs: np.ndarray
    policy: np.ndarray
    noise_std: np.ndarray | None = None
    D_tilde: np.ndarray | None = None
    R_tilde: np.ndarray | None = None

    def __post_init__(self) -> None:
        self._stored: tuple[Any, np.ndarray] | None = None
        if isinstance(self.policy, PolicyRef):
            ref = self.policy
            self.policy = ref.open()
            self._stored = (ref, self.policy)

    def _ref(self) -> Any:
        """The store reference of the policy, if it is still the mapped store file."""
        st = self.__dict__.get("_stored")
        return st[0] if st is not None and self.policy is st[1] else None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_stored", None)
        ref = self._ref()
        if ref is not None:
            state["policy"] = ref  # the reference, not the array
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__post_init__()

    @property
    def horizon(self) -> int:
        return int(self.policy.shape[0])

    @property
    def n(self) -> int:
        return int(self.inputs.shape[1])

    def state_index(self, x_hat: np.ndarray) -> np.ndarray:
        """Flat cell index of each point (``grid.n_cells`` = the sink)."""
        flat = np.ascontiguousarray(x_hat.reshape(-1, self.n), dtype=float)
        return np.asarray(self.grid.index_of(flat), dtype=np.int64).reshape(x_hat.shape[:-1])

    def center_of(self, index: np.ndarray) -> np.ndarray:
        """Cell centres of flat indices inside the grid (as ``Grid.center_of``, keeping the
        leading axes of ``index``)."""
        c = np.asarray(self.grid.center_of(index.reshape(-1)), dtype=float)
        return c.reshape(*index.shape, self.n)

    centres = center_of  # the earlier public spelling

    def quantize(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Π of the points: ``(values, index, in_grid)``.

        Outside ``X̂`` the MDP goes to the sink; the simulation keeps the unquantized
        point there (the abstraction's guarantee no longer covers that run).
        """
        idx = self.state_index(points)
        inside = idx < self.grid.n_cells
        out = points.copy()
        if np.any(inside):
            out[inside] = self.center_of(idx[inside])
        return out, idx, inside

    def abstract_input(self, k: int, index: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """ν̂(k) for states ``index`` (any shape); beyond the horizon the smallest input.

        A policy of an automaton specification has shape (T, n_cells + 1, n_q) and needs
        ``q``, the automaton state of each entry of ``index`` (ctabs.control.automaton).
        """
        if k >= self.horizon:
            return self.inputs[np.zeros(index.shape, dtype=np.int64)]
        if self.policy.ndim == 3 and q is None:
            raise InvalidArgumentError("q: this policy depends on the automaton state; pass q", "q")
        ref = self._ref()
        # a stored policy: map step k's row alone, so that only the pages of the visited
        # cells are read and none stays mapped after the step
        row = ref.row(k) if ref is not None else np.asarray(self.policy)[k]
        u = row[index] if self.policy.ndim == 2 else row[index, q]
        del row
        return self.inputs[np.asarray(u, dtype=np.int64)]


@dataclass
class Interface:
    """The interface map ``Eq_405a`` of one subsystem (with the feedback F, docs/method.md §8).

    Parameters
    ----------
    K : ndarray, (m, n)
        Feedback gain of ``Con_1``.
    P : ndarray, (n, n̂)
        Storage-function matrix of ``Eq_7a`` (n̂ < n: a reduced-order abstraction).
    Q : ndarray, (m, n̂)
        Solution of ``Con_2``: ``BQ = AP``.
    H : ndarray, (m, p)
        Solution of ``Con_3``: ``D = BH``.
    F : ndarray, (m, n)
        Feedback on the sampled error (the paper's F = I; F = 0 allowed).
    """

    K: np.ndarray
    P: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    F: np.ndarray

    def __post_init__(self) -> None:
        m, n = self.K.shape
        nh = self.P.shape[1] if self.P.ndim == 2 and 1 <= self.P.shape[1] <= n else n
        for name, arr, shape in (
            ("P", self.P, (n, nh)),
            ("Q", self.Q, (m, nh)),
            ("F", self.F, (m, n)),
        ):
            if arr.shape != shape:
                raise InvalidArgumentError(
                    f"interface {name} has shape {arr.shape}, expected {shape}", argument=name
                )
        if self.H.shape[0] != m:
            raise InvalidArgumentError(
                f"interface H has shape {self.H.shape}, expected ({m}, p)", argument="H"
            )

    def sampled_part(
        self, xi_k: np.ndarray, x_hat: np.ndarray, w_k: np.ndarray, w_hat: np.ndarray
    ) -> np.ndarray:
        """The part of ν(t) frozen over ``[kτ, (k+1)τ)``:
        ``−KPξ̂ − Qξ̂ + F(ξ(kτ) − Pξ̂) + H(w(kτ) − ŵ)`` (last axis = components)."""
        px = x_hat @ self.P.T
        out = -(px @ self.K.T) - x_hat @ self.Q.T + (xi_k - px) @ self.F.T
        if self.H.shape[1]:
            out = out + (w_k - w_hat) @ self.H.T
        return out

    def __call__(
        self,
        xi: np.ndarray,
        xi_k: np.ndarray,
        x_hat: np.ndarray,
        w: np.ndarray,
        w_k: np.ndarray,
        w_hat: np.ndarray,
    ) -> np.ndarray:
        """ν(t) of ``Eq_405a`` (vectorized over leading axes)."""
        out = xi @ self.K.T + self.sampled_part(xi_k, x_hat, w_k, w_hat)
        if self.H.shape[1]:
            out = out - w @ self.H.T
        return out


@dataclass
class Controller:
    """The refined controller of one class of identical subsystems, ready to deploy.

    It maps the step ``k``, the sampled concrete state ``ξ(kτ)`` and the abstract state
    ``ξ̂(k)`` to the concrete input ``ν`` of the interface ``Eq_405a``, and runs the
    abstraction alongside (:meth:`abstract_successor`). The guarantee of the run that
    synthesized it holds at the sampling instants ``kτ``, ``k = 0..horizon``, while the
    concrete and abstract states stay in X and X̂, and only when the whole network runs
    these controllers (see docs/guarantees.md).

    Attributes
    ----------
    abstract : AbstractController
        Grid, abstract inputs ν̂, the time-varying policy (T, n_cells + 1).
    interface : Interface
        K, P, Q, H, F of the certificate.
    members : ndarray of int
        The subsystems of the network this class controls.
    tau : float
        The sampling time τ.
    info : dict
        Provenance (mode, model name, ...), written to the JSON as is.
    """

    abstract: AbstractController
    interface: Interface
    members: np.ndarray
    tau: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return self.abstract.horizon

    @property
    def n(self) -> int:
        """The concrete state dimension n."""
        return int(self.interface.K.shape[1])

    @property
    def n_hat(self) -> int:
        """The abstract state dimension n̂ (= n unless the abstraction is of reduced order)."""
        return self.abstract.n

    def __repr__(self) -> str:
        g = self.abstract.grid
        nh = "" if self.n_hat == self.n else f", n_hat={self.n_hat}"
        return (
            f"Controller(n={self.n}{nh}, m={self.interface.K.shape[0]}, horizon={self.horizon}, "
            f"cells={int(g.n_cells)}, inputs={int(self.abstract.inputs.shape[0])}, "
            f"members={int(len(self.members))}, tau={self.tau:g})"
        )

    def _points(self, x: Any, name: str, abstract: bool = False) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        dim = self.n_hat if abstract else self.n
        if a.ndim == 0 or a.shape[-1] != dim:
            what = "abstract state dimension n̂" if abstract and dim != self.n else "state dimension"
            raise InvalidArgumentError(
                f"{name}: need the {what} {dim} on the last axis, got shape {a.shape}",
                name,
            )
        return a

    def abstract_state(self, x_hat: Any) -> np.ndarray:
        """Flat cell index of ``ξ̂`` (``n_cells`` = the sink: outside X̂)."""
        return self.abstract.state_index(self._points(x_hat, "x_hat", abstract=True))

    def abstract_input(self, k: int, x_hat: Any, q: Any = None) -> np.ndarray:
        """``ν̂(k)`` of the policy in the cell of ``ξ̂`` (leading axes kept); ``q`` the
        automaton state for an automaton specification (ctabs.control.automaton.SpecMonitor)."""
        qq = None if q is None else np.asarray(q, dtype=np.int64)
        return self.abstract.abstract_input(int(k), self.abstract_state(x_hat), qq)

    def __call__(
        self,
        k: int,
        xi_k: Any,
        x_hat: Any,
        *,
        xi: Any = None,
        w: Any = None,
        w_k: Any = None,
        w_hat: Any = None,
    ) -> np.ndarray:
        """The concrete input ν of ``Eq_405a`` (vectorized over leading axes).

        Parameters
        ----------
        k : int
            The step (``kτ ≤ t < (k+1)τ``). It selects nothing here (ν does not depend
            on the policy); it is checked against the horizon so that a deployment
            beyond it is noticed.
        xi_k : array_like, (..., n)
            ξ(kτ), the concrete state at the last sampling instant.
        x_hat : array_like, (..., n̂)
            ξ̂(k), the abstract state (a cell centre; n̂ = n unless P is rectangular).
        xi : array_like, (..., n), optional
            ξ(t) at the current time; default ``xi_k`` (t = kτ).
        w, w_k, w_hat : array_like, (..., p), optional
            The internal input w(t), w(kτ) and the abstract ŵ(k) = M̂ [Ĉ2_j ξ̂_j(k)]_j;
            zeros by default (no internal input, or D = BH so that they cancel).

        Returns
        -------
        ndarray, (..., m)
        """
        if not 0 <= int(k) <= self.horizon:
            raise InvalidArgumentError(
                f"k: step {k} is outside 0..{self.horizon}, the horizon the controller was "
                "synthesized for",
                "k",
            )
        xk = self._points(xi_k, "xi_k")
        xh = self._points(x_hat, "x_hat", abstract=True)
        x = xk if xi is None else self._points(xi, "xi")
        p = self.interface.H.shape[1]
        lead = np.broadcast_shapes(xk.shape[:-1], xh.shape[:-1], x.shape[:-1])

        def internal(v: Any, name: str) -> np.ndarray:
            if v is None:
                return np.zeros((*lead, p))
            a = np.asarray(v, dtype=float)
            if a.ndim == 0 or a.shape[-1] != p:
                raise InvalidArgumentError(
                    f"{name}: need {p} internal inputs on the last axis, got shape {a.shape}",
                    name,
                )
            return a

        return self.interface(
            x, xk, xh, internal(w, "w"), internal(w_k, "w_k"), internal(w_hat, "w_hat")
        )

    def abstract_successor(
        self,
        k: int,
        x_hat: Any,
        *,
        w_hat: Any = None,
        rng: np.random.Generator | None = None,
        q: Any = None,
    ) -> np.ndarray:
        """ξ̂(k+1) = Π(ξ̂ + ν̂(k) + D̃ŵ + R̃ς) (``Eq:1``); outside X̂ the point is kept
        unquantized (the abstraction is in its sink). ``rng`` draws ς when the
        abstraction has noise, ``w_hat`` is ŵ(k) when it has internal inputs (each
        required then); ``q`` is the automaton state for an automaton specification (the
        state the concrete outputs drive, ctabs.control.automaton.SpecMonitor)."""
        xh = self._points(x_hat, "x_hat", abstract=True)
        nxt = xh + self.abstract_input(k, xh, q)
        a = self.abstract
        if a.D_tilde is not None:
            if w_hat is None:
                raise InvalidArgumentError(
                    "w_hat: the abstraction has internal inputs (D̃ ≠ 0): pass ŵ(k) = "
                    "M̂ [Ĉ2_j ξ̂_j(k)]_j",
                    "w_hat",
                )
            nxt = nxt + np.asarray(w_hat, dtype=float) @ a.D_tilde.T
        if a.noise_std is not None and np.any(a.noise_std > 0):
            if rng is None:
                raise InvalidArgumentError(
                    "rng: the abstraction has noise (R̃ ≠ 0): pass a numpy Generator", "rng"
                )
            if a.R_tilde is not None:
                R = np.asarray(a.R_tilde, dtype=float)
                nxt = nxt + rng.standard_normal((*nxt.shape[:-1], R.shape[1])) @ R.T
            else:
                nxt = nxt + rng.standard_normal(nxt.shape) * a.noise_std
        return a.quantize(nxt)[0]

    # ------------------------------------------------------------------ files

    def save(self, directory: str | os.PathLike[str], name: str) -> tuple[Path, Path]:
        """Write ``directory/name.json`` (grid, inputs, interface K, P, Q, H, F, members,
        τ, horizon, info) and ``directory/name.npz`` (the policy and the same arrays,
        exactly). :func:`load_controller` reads either back."""
        d = Path(directory)
        a, itf, g = self.abstract, self.interface, self.abstract.grid
        arrays: dict[str, Any] = {
            "policy": np.asarray(a.policy),
            "inputs": np.asarray(a.inputs, dtype=float),
            "lower": np.asarray(g.lower, dtype=float),
            "upper": np.asarray(g.upper, dtype=float),
            "counts": np.asarray(g.counts, dtype=np.int64),
            "members": np.asarray(self.members, dtype=np.int64),
            **{k: np.asarray(getattr(itf, k), dtype=float) for k in ("K", "P", "Q", "H", "F")},
        }
        if a.noise_std is not None:
            arrays["noise_std"] = np.asarray(a.noise_std, dtype=float)
        if a.D_tilde is not None:
            arrays["D_tilde"] = np.asarray(a.D_tilde, dtype=float)
        if a.R_tilde is not None:
            arrays["R_tilde"] = np.asarray(a.R_tilde, dtype=float)
        npz = d / f"{name}.npz"
        np.savez_compressed(npz, **arrays)
        doc = {
            "format": "ctabs-controller",
            "version": CONTROLLER_FORMAT,
            "policy_file": npz.name,
            "tau": float(self.tau),
            "horizon": int(self.horizon),
            "members": arrays["members"].tolist(),
            "grid": {
                "lower": arrays["lower"].tolist(),
                "upper": arrays["upper"].tolist(),
                "counts": arrays["counts"].tolist(),
                "widths": np.asarray(g.widths, dtype=float).tolist(),
                "sink": int(g.n_cells),
            },
            "inputs": arrays["inputs"].tolist(),
            "noise_std": None if a.noise_std is None else arrays["noise_std"].tolist(),
            "D_tilde": None if a.D_tilde is None else arrays["D_tilde"].tolist(),
            "R_tilde": None if a.R_tilde is None else arrays["R_tilde"].tolist(),
            "interface": {k: arrays[k].tolist() for k in ("K", "P", "Q", "H", "F")},
            "interface_law": (
                "nu(t) = K (xi(t) - P x_hat(k)) - Q x_hat(k) + F (xi(k tau) - P x_hat(k)) "
                "+ H (w(k tau) - w_hat(k)) - H w(t), for k tau <= t < (k+1) tau (Eq_405a)"
            ),
            "policy": (
                f"{npz.name}['policy'][k, s] is the index into inputs of nu_hat(k) in cell "
                f"s (flat index, last axis fastest; s = {int(g.n_cells)} is the sink)"
            ),
            "info": self.info,
        }
        js = d / f"{name}.json"
        js.write_text(json.dumps(doc, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
        return js, npz


def _controller_from(js: Path) -> Controller:
    from ctabs.abstraction.grid import Grid

    try:
        doc = json.loads(js.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InvalidArgumentError(f"path: cannot read {js}: {e}", "path") from None
    if not isinstance(doc, dict) or doc.get("format") != "ctabs-controller":
        raise InvalidArgumentError(f"path: {js} is not a ctabs controller file", "path")
    if doc.get("version") != CONTROLLER_FORMAT:
        raise InvalidArgumentError(
            f"path: {js} has controller format version {doc.get('version')!r}; this ctabs "
            f"reads version {CONTROLLER_FORMAT}",
            "path",
        )
    npz = js.parent / str(doc.get("policy_file", ""))
    try:
        with np.load(npz, allow_pickle=False) as z:
            arr = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise InvalidArgumentError(
            f"path: cannot read the policy file {npz}: {e}", "path"
        ) from None
    grid = Grid(arr["lower"], arr["upper"], counts=arr["counts"])
    abstract = AbstractController(
        grid=grid,
        inputs=arr["inputs"],
        policy=arr["policy"],
        noise_std=arr.get("noise_std"),
        D_tilde=arr.get("D_tilde"),
        R_tilde=arr.get("R_tilde"),
    )
    # ndim 3: an automaton specification's policy, the last axis the automaton state
    if abstract.policy.ndim not in (2, 3) or abstract.policy.shape[1] != grid.n_cells + 1:
        raise InvalidArgumentError(
            f"path: the policy in {npz} has shape {abstract.policy.shape}, the grid "
            f"{grid.n_cells} cells + the sink",
            "path",
        )
    itf = Interface(**{k: arr[k] for k in ("K", "P", "Q", "H", "F")})
    return Controller(
        abstract=abstract,
        interface=itf,
        members=arr["members"],
        tau=float(doc["tau"]),
        info=dict(doc.get("info") or {}),
    )


def load_controllers(path: str | os.PathLike[str]) -> list[Controller]:
    """Every class's controller in a ``controllers/`` directory written by ``ctabs run``
    (its ``index.json`` gives the order), or the one of a ``class<c>.json`` file."""
    p = Path(path)
    if p.is_dir():
        idx = p / "index.json"
        try:
            names = json.loads(idx.read_text(encoding="utf-8"))["classes"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InvalidArgumentError(
                f"path: {p} has no readable index.json of a ctabs controllers directory ({e})",
                "path",
            ) from None
        return [_controller_from(p / str(n)) for n in names]
    if p.suffix == ".npz":
        p = p.with_suffix(".json")
    return [_controller_from(p)]


def load_controller(path: str | os.PathLike[str]) -> Controller:
    """The controller saved at ``path``: a ``class<c>.json`` (or its ``.npz``) written by
    :meth:`Controller.save`, or a ``controllers/`` directory holding exactly one class.

    Returns
    -------
    Controller
        Maps ``(k, ξ(kτ), ξ̂(k))`` to the concrete input ν (``controller(k, xi_k,
        x_hat)``); ``abstract_input`` and ``abstract_successor`` run the abstraction.

    Raises
    ------
    InvalidArgumentError
        ``path`` is not a controller file, or a directory with several classes (then
        load ``class<c>.json``, or all with :func:`load_controllers`).
    """
    out = load_controllers(path)
    if len(out) != 1:
        raise InvalidArgumentError(
            f"path: {path} holds the controllers of {len(out)} classes; load one "
            "class<c>.json, or all with ctabs.load_controllers",
            "path",
        )
    return out[0]
