"""The parts of the closed-loop Monte Carlo of :mod:`ctabs.simulation.simulate`.

- :class:`NetworkLayout`: which subsystem's states, internal inputs and internal outputs
  sit where in the network's stacked vectors, and the coupling ``w = M ζ2``.
- a stepper per integrator (:func:`make_stepper`): the exact discretization of the
  linear closed loop per class (:class:`ExactStepper`) or of the whole network
  (:class:`NetworkExactStepper`), or Euler–Maruyama (:class:`EulerStepper`).
  Beside them the refined controllers' inputs (:func:`concrete_inputs`) and the
  abstraction's transition (:func:`abstract_successor`).
- a specification monitor (:func:`make_monitor`): safety and reach-avoid on boxes of ζ1
  (:class:`BoxMonitor`) or the automaton (:class:`AutomatonMonitor`).
- a recorder (:class:`Recorder`): what a chunk keeps per path (sup distances, flags,
  distance traces, recorded paths, input samples), handed back as a :class:`Chunk`.

Only the steppers and :func:`abstract_successor` draw random numbers, through the
chunk's streams, in the order :func:`ctabs.simulation.simulate.run_chunk` calls them: that order
fixes every number of a run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, overload

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ctabs.boxes import Box
from ctabs.exceptions import InvalidArgumentError

__all__ = [
    "DENSE_LIMIT",
    "AutomatonMonitor",
    "BoxMonitor",
    "Chunk",
    "EulerStepper",
    "ExactStepper",
    "GroupLayout",
    "NetworkExactStepper",
    "NetworkLayout",
    "Normal",
    "Recorder",
    "SpecificationMonitor",
    "Stepper",
    "SubStep",
    "abstract_successor",
    "concrete_inputs",
    "exact_discretization",
    "as_box",
    "make_monitor",
    "make_stepper",
    "mm",
]


def mm(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``x @ A.T`` over the last axis; fast for the tiny matrices of subsystems."""
    if A.shape == (1, 1):
        return x * A[0, 0]
    lead = x.shape[:-1]
    return (x.reshape(-1, x.shape[-1]) @ A.T).reshape(*lead, A.shape[0])


@overload
def as_box(box: Box | tuple[np.ndarray, np.ndarray]) -> Box: ...
@overload
def as_box(box: None) -> None: ...
def as_box(box: Box | tuple[np.ndarray, np.ndarray] | None) -> Box | None:
    """A GroupSpec's box (a ``(lower, upper)`` pair or a Box; the deflated ones may be
    empty) as a Box, once per run."""
    if box is None or isinstance(box, Box):
        return box
    lower, upper = box
    return Box(lower, upper)


@dataclass(frozen=True, eq=False)
class GroupLayout:
    """Where the members of one class of identical subsystems sit in the network.

    Attributes
    ----------
    members : ndarray of int64, (N_g,)
        Indices of the subsystems in the network.
    n, p, q2, r, m : int
        A member's state, internal input, internal output, noise and input dimensions.
    sidx, pidx, qidx : ndarray of int, (N_g, n), (N_g, p), (N_g, q2)
        Each member's coordinates in the stacked state ξ, internal input w and internal
        output ζ2.
    A_cl : ndarray, (n, n)
        ``A + BK``.
    resid : ndarray, (n, p)
        ``D − BH``, zero under ``Con_3``.
    C1P, C2P : ndarray
        ``C1 P`` and ``C2 P``: the outputs of the abstraction ``ξ̂`` through the interface.
    """

    members: np.ndarray
    n: int
    p: int
    q2: int
    r: int
    m: int
    sidx: np.ndarray
    pidx: np.ndarray
    qidx: np.ndarray
    A_cl: np.ndarray
    resid: np.ndarray
    C1P: np.ndarray
    C2P: np.ndarray


@dataclass(frozen=True, eq=False)
class NetworkLayout:
    """The network's stacked vectors and its coupling ``w = M ζ2``.

    Attributes
    ----------
    groups : list of GroupLayout
        One per class, in the order of the simulation's groups.
    owner : ndarray of int, (N,)
        The class of every subsystem.
    subsystems : list
        The subsystem (``A, B, C1, C2, D, G, b``) of every network index.
    s_off, p_off, q_off : ndarray of int, (N + 1,)
        Offsets of every subsystem's state, internal input and internal output.
    M : scipy.sparse.csr_matrix, (Σp_i, Σq2_i)
    has_coupling : bool
        ``M`` has a nonzero entry.
    coupled : bool
        Some class has ``D ≠ BH`` under a nonzero coupling: the closed loops of the
        subsystems do not separate (``Con_3`` residual).
    """

    groups: list[GroupLayout]
    owner: np.ndarray
    subsystems: list[Any]
    s_off: np.ndarray
    p_off: np.ndarray
    q_off: np.ndarray
    M: sp.csr_matrix
    has_coupling: bool
    coupled: bool

    @classmethod
    def build(cls, groups: Sequence[Any], M: Any, n_subsystems: int) -> NetworkLayout:
        """Lay out ``groups`` (``ctabs.simulation.simulate.GroupSpec``) over ``n_subsystems``.

        Raises
        ------
        InvalidArgumentError
            When the groups do not cover every subsystem, or ``M`` has the wrong shape.
        """
        N = n_subsystems
        owner = np.full(N, -1)
        for g, grp in enumerate(groups):
            owner[grp.members] = g
        if np.any(owner < 0):
            raise InvalidArgumentError("groups do not cover every subsystem", "groups")
        sub_of = [groups[owner[i]].subsystem for i in range(N)]
        n_i = np.array([s.A.shape[0] for s in sub_of])
        p_i = np.array([s.D.shape[1] for s in sub_of])
        q2_i = np.array([s.C2.shape[0] for s in sub_of])
        s_off = np.concatenate([[0], np.cumsum(n_i)])
        p_off = np.concatenate([[0], np.cumsum(p_i)])
        q_off = np.concatenate([[0], np.cumsum(q2_i)])
        M = sp.csr_matrix(M)
        if M.shape != (int(p_off[-1]), int(q_off[-1])):
            raise InvalidArgumentError(
                f"M has shape {M.shape}, expected {(int(p_off[-1]), int(q_off[-1]))}", "M"
            )
        has_coupling = M.nnz > 0
        layouts = []
        coupled = False
        for grp in groups:
            s, itf = grp.subsystem, grp.interface
            n, p, q2 = s.A.shape[0], s.D.shape[1], s.C2.shape[0]
            members = np.asarray(grp.members, dtype=np.int64)
            resid = s.D - s.B @ itf.H if p else np.zeros((n, 0))
            if p and has_coupling and np.abs(resid).max() > 1e-10 * max(1.0, np.abs(s.D).max()):
                coupled = True
            layouts.append(
                GroupLayout(
                    members=members,
                    n=n,
                    p=p,
                    q2=q2,
                    r=s.G.shape[1],
                    m=s.B.shape[1],
                    sidx=s_off[members][:, None] + np.arange(n),
                    pidx=p_off[members][:, None] + np.arange(p),
                    qidx=q_off[members][:, None] + np.arange(q2),
                    A_cl=s.A + s.B @ itf.K,
                    resid=resid,
                    C1P=s.C1 @ itf.P,
                    C2P=s.C2 @ itf.P,
                )
            )
        return cls(
            groups=layouts,
            owner=owner,
            subsystems=sub_of,
            s_off=s_off,
            p_off=p_off,
            q_off=q_off,
            M=M,
            has_coupling=has_coupling,
            coupled=coupled,
        )

    @property
    def n_subsystems(self) -> int:
        return len(self.subsystems)

    @property
    def n_states(self) -> int:
        """``Σ n_i``."""
        return int(self.s_off[-1])

    @property
    def n_noise(self) -> int:
        """``Σ r_i``."""
        return sum(s.G.shape[1] for s in self.subsystems)

    @property
    def n_coupling(self) -> int:
        """``Σ q2_i``."""
        return int(self.q_off[-1])

    @property
    def n_inputs(self) -> int:
        """``Σ m_i``."""
        return sum(s.B.shape[1] for s in self.subsystems)

    def coupling(self, zeta2: Sequence[np.ndarray], n_paths: int) -> list[np.ndarray]:
        """``w = M ζ2``: stack the groups' internal outputs, apply ``M``, split back.

        Parameters
        ----------
        zeta2 : sequence of ndarray, (paths, N_g, q2) per group
        n_paths : int

        Returns
        -------
        list of ndarray, (paths, N_g, p) per group
        """
        if not self.has_coupling:
            return [np.zeros((n_paths, len(d.members), d.p)) for d in self.groups]
        z = np.zeros((n_paths, self.n_coupling))
        for d, part in zip(self.groups, zeta2, strict=True):
            if d.q2:
                z[:, d.qidx] = part
        w = (self.M @ z.T).T
        return [w[:, d.pidx] for d in self.groups]

    def network_closed_loop(self) -> tuple[np.ndarray, np.ndarray]:
        """The network's closed loop ``A_cl = blkdiag(A + BK) + blkdiag(D − BH) M
        blkdiag(C2)`` and noise matrix ``blkdiag(G)``, dense."""
        N, ns = self.n_subsystems, self.n_states
        Acl = np.zeros((ns, ns))
        Gn = np.zeros((ns, self.n_noise))
        C2b = sp.block_diag([self.subsystems[i].C2 for i in range(N)], format="csr")
        Rb = sp.block_diag([self.groups[self.owner[i]].resid for i in range(N)], format="csr")
        r_off = 0
        for i in range(N):
            sl = slice(self.s_off[i], self.s_off[i + 1])
            Acl[sl, sl] = self.groups[self.owner[i]].A_cl
            r = self.subsystems[i].G.shape[1]
            Gn[sl, r_off : r_off + r] = self.subsystems[i].G
            r_off += r
        Acl += (Rb @ self.M @ C2b).toarray()
        return Acl, Gn


# ---------------------------------------------------------------------- steppers


def exact_discretization(
    A_cl: np.ndarray, G: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretization of ``dx = (A_cl x + c) dt + G dW`` over a step ``h``.

    Returns
    -------
    Phi, Gamma, L : ndarray
        ``x(h) = Phi x(0) + Gamma c + L z`` with ``z ~ N(0, I)``: ``Phi = e^{A_cl h}``,
        ``Gamma = ∫_0^h e^{A_cl s} ds`` and ``L Lᵀ = ∫_0^h e^{A_cl s} G Gᵀ e^{A_clᵀ s} ds``.
    """
    n = A_cl.shape[0]
    aug = np.zeros((2 * n, 2 * n))
    aug[:n, :n] = A_cl
    aug[:n, n:] = np.eye(n)
    E = sla.expm(aug * h)
    Phi = E[:n, :n]
    Gamma = E[:n, n:]
    GG = G @ G.T
    eig = np.linalg.eigvals(A_cl)
    if np.all(eig.real < 0):
        # stationary covariance X: A X + X Aᵀ + GGᵀ = 0, then Cov(h) = X − Φ X Φᵀ; stable
        # for the large decay rates a large κ̃ produces (Van Loan's block exponential
        # multiplies e^{+|A|h} by e^{−|A|h} there).
        X = sla.solve_continuous_lyapunov(A_cl, -GG)
        cov = X - Phi @ X @ Phi.T
    else:
        vl = np.zeros((2 * n, 2 * n))
        vl[:n, :n] = -A_cl
        vl[:n, n:] = GG
        vl[n:, n:] = A_cl.T
        F = sla.expm(vl * h)
        cov = F[n:, n:].T @ F[:n, n:]
    cov = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(cov)
    L = V * np.sqrt(np.clip(w, 0.0, None))
    return Phi, Gamma, L


#: ``normal(tail)``: standard normals of shape ``(paths, *tail)`` from the chunk's streams.
Normal = Callable[[tuple[int, ...]], np.ndarray]


@dataclass(frozen=True, eq=False)
class SubStep:
    """What the concrete network is driven by over one sub-step, per group.

    Attributes
    ----------
    frozen : list of ndarray, (paths, N_g, m)
        The part of ν frozen over the sampling period (``Interface.sampled_part``).
    nu : list of ndarray, (paths, N_g, m)
        ``ν(t)`` at the start of the sub-step.
    w_k, w_t : list of ndarray, (paths, N_g, p)
        The internal inputs ``w = M ζ2`` at ``kτ`` and at the start of the sub-step.
    """

    frozen: list[np.ndarray]
    nu: list[np.ndarray]
    w_k: list[np.ndarray]
    w_t: list[np.ndarray]


class Stepper(Protocol):
    """Advances the concrete states of every group over one sub-step of length ``h``."""

    def advance(self, xi: list[np.ndarray], u: SubStep, normal: Normal) -> None:
        """Replace ``xi[g]`` (paths, N_g, n) by the states one sub-step later."""
        ...


@dataclass(frozen=True, eq=False)
class ExactStepper:
    """The exact discretization per class, when the closed loops separate (``D = BH``).

    ``ξ ← Φ ξ + Γ (B ν_k + b + (D − BH) w(kτ)) + L z``: the coupling residual (zero under
    ``Con_3``, below the tolerance of :meth:`NetworkLayout.build`) is kept frozen at
    ``w(kτ)``.

    Attributes
    ----------
    layout : NetworkLayout
    subsystems : list
        The subsystem of every group.
    disc : list of (Phi, Gamma, L)
        :func:`exact_discretization` of every group's ``A + BK`` over the sub-step.
    """

    layout: NetworkLayout
    subsystems: list[Any]
    disc: list[tuple[np.ndarray, np.ndarray, np.ndarray]]

    def advance(self, xi: list[np.ndarray], u: SubStep, normal: Normal) -> None:
        for g, (d, s) in enumerate(zip(self.layout.groups, self.subsystems, strict=True)):
            Phi, Gam, L = self.disc[g]
            forcing = mm(u.frozen[g], s.B) + s.b
            if d.p:
                # zero when D = BH exactly; kept frozen at w(kτ) otherwise
                forcing = forcing + mm(u.w_k[g], d.resid)
            z = normal((xi[g].shape[1], L.shape[1]))
            xi[g] = mm(xi[g], Phi) + mm(forcing, Gam) + mm(z, L)


@dataclass(frozen=True, eq=False)
class NetworkExactStepper:
    """The exact discretization of the whole network's closed loop (``D ≠ BH``):
    :meth:`NetworkLayout.network_closed_loop` over the sub-step.

    Attributes
    ----------
    layout : NetworkLayout
    subsystems : list
        The subsystem of every group.
    Phi, Gamma, L : ndarray
        :func:`exact_discretization` of the network.
    """

    layout: NetworkLayout
    subsystems: list[Any]
    Phi: np.ndarray
    Gamma: np.ndarray
    L: np.ndarray

    def advance(self, xi: list[np.ndarray], u: SubStep, normal: Normal) -> None:
        n_paths = xi[0].shape[0]
        flat = np.zeros((n_paths, self.layout.n_states))
        forcing = np.zeros_like(flat)
        for g, (d, s) in enumerate(zip(self.layout.groups, self.subsystems, strict=True)):
            flat[:, d.sidx] = xi[g]
            forcing[:, d.sidx] = mm(u.frozen[g], s.B) + s.b
        z = normal((self.L.shape[1],))
        flat = flat @ self.Phi.T + forcing @ self.Gamma.T + z @ self.L.T
        for g, d in enumerate(self.layout.groups):
            xi[g] = flat[:, d.sidx]


@dataclass(frozen=True, eq=False)
class EulerStepper:
    """Euler–Maruyama on the network SDE with ``ν(t)`` and ``w(t)`` at every step:
    ``ξ ← ξ + (Aξ + Bν + Dw + b) h + √h G z``. An independent check of the exact one.

    Attributes
    ----------
    layout : NetworkLayout
    subsystems : list
        The subsystem of every group.
    h : float
        The sub-step.
    """

    layout: NetworkLayout
    subsystems: list[Any]
    h: float

    def advance(self, xi: list[np.ndarray], u: SubStep, normal: Normal) -> None:
        h = self.h
        for g, (d, s) in enumerate(zip(self.layout.groups, self.subsystems, strict=True)):
            drift = mm(xi[g], s.A) + mm(u.nu[g], s.B) + s.b
            if d.p:
                drift = drift + mm(u.w_t[g], s.D)
            z = normal((xi[g].shape[1], s.G.shape[1]))
            xi[g] = xi[g] + drift * h + np.sqrt(h) * mm(z, s.G)


#: The exact network exponential is dense: refused above this many states.
DENSE_LIMIT = 2000


def make_stepper(
    method: str, layout: NetworkLayout, subsystems: list[Any], h: float
) -> ExactStepper | NetworkExactStepper | EulerStepper:
    """The stepper of ``method`` (``"exact"`` or ``"euler"``) over sub-steps ``h``.

    Raises
    ------
    InvalidArgumentError
        ``"exact"`` with ``D ≠ BH`` on more than :data:`DENSE_LIMIT` states.
    """
    if method == "euler":
        return EulerStepper(layout, subsystems, h)
    if layout.coupled:
        if layout.n_states > DENSE_LIMIT:
            raise InvalidArgumentError(
                f"D != BH (Con_3 residual) couples the closed loop of {layout.n_states} "
                f"states; the exact network exponential is limited to {DENSE_LIMIT}",
                "groups",
            )
        Phi, Gam, L = exact_discretization(*layout.network_closed_loop(), h)
        return NetworkExactStepper(layout, subsystems, Phi, Gam, L)
    disc = [
        exact_discretization(d.A_cl, s.G, h) for d, s in zip(layout.groups, subsystems, strict=True)
    ]
    return ExactStepper(layout, subsystems, disc)


def concrete_inputs(
    groups: Sequence[Any],
    layout: NetworkLayout,
    xi: Sequence[np.ndarray],
    frozen: Sequence[np.ndarray],
    w_t: Sequence[np.ndarray],
) -> list[np.ndarray]:
    """The refined controllers' inputs ``ν(t) = K ξ(t) + (frozen part) − H w(t)``
    (``Eq_405a``) per group, (paths, N_g, m)."""
    nus = []
    for g, grp in enumerate(groups):
        itf = grp.interface
        nu = mm(xi[g], itf.K) + frozen[g]
        if layout.groups[g].p:
            nu = nu - mm(w_t[g], itf.H)
        nus.append(nu)
    return nus


def abstract_successor(
    controller: Any,
    x_hat: np.ndarray,
    nu_hat: np.ndarray,
    w_hat: np.ndarray,
    normal: Normal,
) -> tuple[np.ndarray, np.ndarray]:
    """The abstraction's transition ``ξ̂(k+1) = Π(ξ̂ + ν̂ + D̃ŵ + R̃ς)`` for one group.

    Returns
    -------
    x_hat_next : ndarray, (paths, N_g, n̂)
        The cell centres.
    inside : ndarray of bool, (paths, N_g)
        Whether ``ξ̂ + ν̂ + D̃ŵ + R̃ς`` fell in ``X̂`` (else into the sink).
    """
    c = controller
    nxt = x_hat + nu_hat
    if c.D_tilde is not None:
        nxt = nxt + mm(w_hat, c.D_tilde)
    if c.R_tilde is not None:
        # correlated abstraction noise: ς through R̃ itself
        nxt = nxt + mm(normal((*nxt.shape[1:-1], c.R_tilde.shape[1])), c.R_tilde)
    elif c.noise_std is not None and np.any(c.noise_std > 0):
        nxt = nxt + normal(nxt.shape[1:]) * c.noise_std
    q, _, inside = c.quantize(nxt)
    return q, inside


# ---------------------------------------------------------------------- monitors


class SpecificationMonitor(Protocol):
    """Follows the specification along the paths of a chunk, per subsystem.

    At every instant the simulation first reports the abstraction's outputs
    (:meth:`abstract`, per group), then the concrete outputs at the sampling instant
    (:meth:`sample`) and, when :attr:`reads_substeps`, at every sub-step
    (:meth:`substep`, the sampling instants included).
    """

    #: Whether :meth:`substep` does anything (else the caller may skip the outputs).
    reads_substeps: bool

    def abstract(self, g: int, y_hat: np.ndarray, inside: np.ndarray) -> None:
        """The abstraction's outputs ``C1 P ξ̂`` of group ``g``, (paths, N_g, q1), and
        which of them are in ``X̂`` (not in the sink), (paths, N_g)."""
        ...

    def sample(self, k: int, y: Sequence[np.ndarray]) -> None:
        """The concrete outputs ``ζ1(kτ)`` of every group, (paths, N_g, q1)."""
        ...

    def substep(self, y: Sequence[np.ndarray]) -> None:
        """The concrete outputs at a sub-step."""
        ...

    def policy_state(self, g: int) -> np.ndarray | None:
        """The automaton state the policy of group ``g`` reads, (paths, N_g), or None."""
        ...

    def outcome(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per path (bool): the concrete specification met at the sampling instants,
        also at every sub-step, and the abstraction met its deflated specification."""
        ...


def _advance(st: np.ndarray, safe: np.ndarray, reached: np.ndarray | None) -> None:
    """One instant of a reach-avoid run ``st`` (0 running, 1 reached, -1 failed): a
    running subsystem that reaches the target is done, one that leaves the safe set fails."""
    running = st == 0
    if reached is not None:
        st[running & reached] = 1
        running = st == 0
    st[running & ~safe] = -1


class BoxMonitor:
    """Safety (``reach=False``) or reach-avoid (``reach=True``) on boxes of ζ1.

    Three runs per subsystem (0 running, 1 reached, -1 failed): the concrete outputs at
    the sampling instants (what the guarantee covers), at every sub-step, and the
    abstraction's outputs against the ε-deflated boxes (the sink fails).

    Parameters
    ----------
    groups : sequence of ctabs.simulation.simulate.GroupSpec
        Their ``safe``, ``target``, ``safe_abs``, ``target_abs`` boxes.
    n_paths : int
    reach : bool
    """

    reads_substeps = True

    def __init__(self, groups: Sequence[Any], n_paths: int, reach: bool) -> None:
        self.groups = list(groups)
        self.reach = reach
        self.safe = [as_box(grp.safe) for grp in self.groups]
        self.target = [as_box(grp.target) for grp in self.groups]
        self.safe_abs = [as_box(grp.safe_abs) for grp in self.groups]
        self.target_abs = [as_box(grp.target_abs) for grp in self.groups]
        shapes = [(n_paths, len(grp.members)) for grp in self.groups]
        self.sampled = [np.zeros(s, dtype=np.int8) for s in shapes]
        self.fine = [np.zeros(s, dtype=np.int8) for s in shapes]
        self.abstract_run = [np.zeros(s, dtype=np.int8) for s in shapes]
        self.n_paths = n_paths

    def abstract(self, g: int, y_hat: np.ndarray, inside: np.ndarray) -> None:
        safe_abs, target_abs = self.safe_abs[g], self.target_abs[g]
        reached = None
        if self.reach and target_abs is not None:
            reached = target_abs.contains(y_hat) & inside
        _advance(self.abstract_run[g], safe_abs.contains(y_hat) & inside, reached)

    def _concrete(self, runs: list[np.ndarray], y: Sequence[np.ndarray]) -> None:
        for g, (safe, target) in enumerate(zip(self.safe, self.target, strict=True)):
            reached = None
            if self.reach and target is not None:
                reached = target.contains(y[g])
            _advance(runs[g], safe.contains(y[g]), reached)

    def sample(self, k: int, y: Sequence[np.ndarray]) -> None:
        self._concrete(self.sampled, y)

    def substep(self, y: Sequence[np.ndarray]) -> None:
        self._concrete(self.fine, y)

    def policy_state(self, g: int) -> np.ndarray | None:
        return None

    def _met(self, runs: list[np.ndarray]) -> np.ndarray:
        ok = np.ones(self.n_paths, dtype=bool)
        for st in runs:
            ok &= np.all(st == (1 if self.reach else 0), axis=1)
        return ok

    def outcome(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sampled = self._met(self.sampled)
        return sampled, self._met(self.fine) & sampled, self._met(self.abstract_run)


class AutomatonMonitor:
    """``kind = "automaton"``: every group's ``monitor`` (ctabs.control.automaton.SpecMonitor).

    The automaton state of every subsystem is driven by its concrete outputs at the
    sampling instants (the labels the guarantee reads; the policy is applied at that
    state). Beside it, whether the abstraction's robust labels allowed the concrete
    valuation at every instant so far.

    Parameters
    ----------
    groups : sequence of ctabs.simulation.simulate.GroupSpec
    n_paths : int
    """

    reads_substeps = False

    def __init__(self, groups: Sequence[Any], n_paths: int) -> None:
        self.monitors = [grp.monitor for grp in groups]
        self.n_paths = n_paths
        G = len(self.monitors)
        self.q: list[Any] = [None] * G  # automaton state per subsystem
        self.allowed: list[Any] = [None] * G  # valuations the robust labels allow now
        self.consistent: list[Any] = [None] * G  # they allowed the concrete one so far

    def abstract(self, g: int, y_hat: np.ndarray, inside: np.ndarray) -> None:
        self.allowed[g] = self.monitors[g].abstract_consistent(y_hat, inside)
        if self.consistent[g] is None:
            self.consistent[g] = np.ones(y_hat.shape[:-1], dtype=bool)

    def sample(self, k: int, y: Sequence[np.ndarray]) -> None:
        for g, mon in enumerate(self.monitors):
            self.q[g] = mon.start(y[g]) if k == 0 else mon.step(self.q[g], y[g])
            v = mon.dfa.valuation(y[g])
            self.consistent[g] &= np.take_along_axis(self.allowed[g], v[..., None], axis=-1)[..., 0]

    def substep(self, y: Sequence[np.ndarray]) -> None:
        return None

    def policy_state(self, g: int) -> np.ndarray | None:
        return self.q[g]

    def outcome(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # concrete: the run on the concrete outputs accepts; abstract: it accepts and the
        # abstraction's robust labels allowed it at every instant
        conc = np.ones(self.n_paths, dtype=bool)
        abst = np.ones(self.n_paths, dtype=bool)
        for g, mon in enumerate(self.monitors):
            acc = mon.accepted(self.q[g])
            conc &= np.all(acc, axis=1)
            abst &= np.all(acc & self.consistent[g], axis=1)
        return conc, conc.copy(), abst


def make_monitor(kind: str, groups: Sequence[Any], n_paths: int) -> BoxMonitor | AutomatonMonitor:
    """The monitor of ``kind`` (``"safety"``, ``"reach_avoid"`` or ``"automaton"``)."""
    if kind == "automaton":
        return AutomatonMonitor(groups, n_paths)
    return BoxMonitor(groups, n_paths, reach=kind == "reach_avoid")


# ---------------------------------------------------------------------- recorder


@dataclass
class Chunk:
    """What one chunk of paths observed (merged by ``ctabs.simulation.simulate.merge_chunks``)."""

    index: int
    sup2: np.ndarray
    supi: np.ndarray
    trace2: np.ndarray
    tracei: np.ndarray
    concrete_ok: np.ndarray
    concrete_ok_continuous: np.ndarray
    abstract_ok: np.ndarray
    abstract_sink: np.ndarray
    in_X: np.ndarray
    rec_xi: np.ndarray
    rec_xh: np.ndarray
    rec_nu: np.ndarray
    nu_min: list[np.ndarray]
    nu_max: list[np.ndarray]
    nu_norm_max: list[float]
    nu_samples: list[np.ndarray]
    seconds: float = 0.0


class Recorder:
    """What a chunk keeps of its paths.

    For every path: ``||ζ(kτ) − ζ̂(k)||₂`` and its largest coordinate at every sampling
    instant (their sup over time is kept for every path, the traces for the first
    ``trace_paths`` of the run), whether every state stayed in its ``X`` at every ``kτ``,
    and whether some abstraction entered the sink. For the first ``n_record`` paths of
    the run: the representative subsystem's state at every sub-step, its abstract state
    at every ``kτ`` and its input ν at the start of every sub-step. For every group: the
    extremes of ν over all paths and the samples of ν of the first ``nu_sample_paths``.

    Parameters
    ----------
    groups : sequence of ctabs.simulation.simulate.GroupSpec
    n_paths, start : int
        The chunk's paths and the index in the run of its first path.
    horizon, substeps : int
    n_record, nu_sample_paths, trace_paths : int
        Counted from the first path of the run, across chunks.
    rep_g, rep_local : int
        The representative subsystem's group and its index in the group.
    n_hat : int
        The dimension of its abstraction (``P`` may be rectangular).
    """

    def __init__(
        self,
        groups: Sequence[Any],
        *,
        n_paths: int,
        start: int,
        horizon: int,
        substeps: int,
        n_record: int,
        nu_sample_paths: int,
        trace_paths: int,
        rep_g: int,
        rep_local: int,
        n_hat: int,
    ) -> None:
        Np, T = n_paths, horizon
        self.groups = list(groups)
        self.n_paths = Np
        self.rep_g, self.rep_local = rep_g, rep_local
        self.n_rec = int(np.clip(n_record - start, 0, Np))
        self.n_nu = int(np.clip(nu_sample_paths - start, 0, Np))
        self.n_tr = int(np.clip(trace_paths - start, 0, Np))
        self.distance = np.zeros((Np, T + 1))
        self.distance_inf = np.zeros((Np, T + 1))
        self.in_X = np.ones(Np, dtype=bool)
        self.X = [as_box(grp.X) for grp in self.groups]
        self.abs_sink = np.zeros(Np, dtype=bool)
        rep = self.groups[rep_g].subsystem
        self.rec_xi = np.zeros((self.n_rec, T * substeps + 1, rep.A.shape[0]))
        self.rec_xh = np.zeros((self.n_rec, T + 1, n_hat))
        self.rec_nu = np.zeros((self.n_rec, T * substeps, rep.B.shape[1]))
        ms = [grp.subsystem.B.shape[1] for grp in self.groups]
        self.nu_min = [np.full(m, np.inf) for m in ms]
        self.nu_max = [np.full(m, -np.inf) for m in ms]
        self.nu_norm_max = [0.0 for _ in ms]
        self.nu_samples: list[list[np.ndarray]] = [[] for _ in ms]

    def sink(self, inside: np.ndarray) -> None:
        """Which subsystems' abstractions are in ``X̂``, (paths, N_g), for one group."""
        self.abs_sink |= ~np.all(inside, axis=1)

    def instant(
        self,
        k: int,
        y: Sequence[np.ndarray],
        y_hat: Sequence[np.ndarray],
        xi: Sequence[np.ndarray],
        xh: Sequence[np.ndarray],
    ) -> None:
        """The sampling instant ``kτ``: concrete outputs ``y`` and abstract outputs
        ``y_hat`` (paths, N_g, q1), states ``xi`` and abstract states ``xh`` per group."""
        Np = self.n_paths
        dist2 = np.zeros(Np)
        dinf = np.zeros(Np)
        for g, X in enumerate(self.X):
            diff = y[g] - y_hat[g]
            dist2 += np.einsum("ijk,ijk->i", diff, diff)
            if diff.size:
                dinf = np.maximum(dinf, np.abs(diff).reshape(Np, -1).max(axis=1))
            self.in_X &= np.all(X.contains(xi[g]), axis=1)
        self.distance[:, k] = np.sqrt(dist2)
        self.distance_inf[:, k] = dinf
        self.rec_xh[:, k] = xh[self.rep_g][: self.n_rec, self.rep_local]

    def state(self, i: int, xi: Sequence[np.ndarray]) -> None:
        """The states at fine instant ``i`` (sub-step ``i`` of the run)."""
        self.rec_xi[:, i] = xi[self.rep_g][: self.n_rec, self.rep_local]

    def inputs(self, i: int, nu: Sequence[np.ndarray]) -> None:
        """The inputs ν (paths, N_g, m) per group at the start of sub-step ``i``."""
        for g, v in enumerate(nu):
            if g == self.rep_g:
                self.rec_nu[:, i] = v[: self.n_rec, self.rep_local]
            self.nu_min[g] = np.minimum(self.nu_min[g], v.min(axis=(0, 1)))
            self.nu_max[g] = np.maximum(self.nu_max[g], v.max(axis=(0, 1)))
            nrm = np.abs(v[..., 0]) if v.shape[-1] == 1 else np.linalg.norm(v, axis=-1)
            self.nu_norm_max[g] = max(self.nu_norm_max[g], float(nrm.max()))
            if self.n_nu:
                self.nu_samples[g].append(
                    v[: self.n_nu].reshape(-1, v.shape[-1]).astype(np.float32)
                )

    def finish(
        self, index: int, outcome: tuple[np.ndarray, np.ndarray, np.ndarray], seconds: float
    ) -> Chunk:
        """The chunk's :class:`Chunk`, with the monitor's ``outcome``
        (:meth:`SpecificationMonitor.outcome`)."""
        concrete_ok, concrete_ok_continuous, abstract_ok = outcome
        return Chunk(
            index=index,
            sup2=self.distance.max(axis=1),
            supi=self.distance_inf.max(axis=1),
            trace2=self.distance[: self.n_tr].copy(),
            tracei=self.distance_inf[: self.n_tr].copy(),
            concrete_ok=concrete_ok,
            concrete_ok_continuous=concrete_ok_continuous,
            abstract_ok=abstract_ok,
            abstract_sink=self.abs_sink,
            in_X=self.in_X,
            rec_xi=self.rec_xi,
            rec_xh=self.rec_xh,
            rec_nu=self.rec_nu,
            nu_min=self.nu_min,
            nu_max=self.nu_max,
            nu_norm_max=self.nu_norm_max,
            nu_samples=[
                np.concatenate(v, axis=0)
                if v
                else np.zeros((0, grp.subsystem.B.shape[1]), np.float32)
                for v, grp in zip(self.nu_samples, self.groups, strict=True)
            ],
            seconds=seconds,
        )
