"""Closed-loop Monte Carlo simulation of the concrete network with refined controllers.

Every subsystem's abstraction runs its synthesized policy (``Eq:1``); the concrete
subsystem is driven by the interface ``Eq_405a`` (docs/method.md §8) and the concrete network is
the interconnected SDE ``dξ = (Aξ + Bν + Dw + b) dt + G dW`` with ``w = M ζ2``.

Over a sampling period the interface freezes ``ξ̂(k), ŵ(k), ξ(kτ), w(kτ)``, so the
closed loop is a linear SDE with constant forcing::

    dξ = (A_cl ξ + B ν_k + b) dt + G dW,
    A_cl = blkdiag(A + BK) + blkdiag(D − BH) M blkdiag(C2),

which is integrated exactly (matrix exponential, exact Gaussian increments) over each of
``substeps`` equal sub-intervals. When ``D = BH`` (``Con_3``) the coupling term vanishes
and the exponential is taken per distinct subsystem; otherwise one network exponential
is used. ``method="euler"`` instead integrates the network SDE literally with
Euler–Maruyama, evaluating ``ν(t)`` and ``w(t) = M ζ2(t)`` at every step: an
independent implementation, used in the tests to check the exact one.

All randomness comes from one seeded :class:`numpy.random.Generator`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ctabs import _validation as _v
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError
from ctabs.refine import AbstractController, Interface

__all__ = ["GroupSpec", "SimulationResult", "simulate_closed_loop", "exact_discretization"]

_DENSE_LIMIT = 2000


@dataclass
class GroupSpec:
    """The subsystems of one class of identical subsystems and how they are controlled.

    Attributes
    ----------
    subsystem : AffineSubsystem-like
        Has ``A, B, C1, C2, D, G, b``.
    interface : Interface
    controller : AbstractController
    members : ndarray of int
        Indices of the subsystems in the network.
    safe : (lower, upper)
        Safe box of the external output ζ1 (concrete specification).
    X : (lower, upper)
        The compact state set X where the guarantee is claimed.
    safe_abs : (lower, upper)
        The ε-deflated safe box the abstract controller was synthesized for (on Ĉ1 ξ̂).
    target, target_abs : (lower, upper) or None
        Reach-avoid target (concrete and deflated).
    """

    subsystem: Any
    interface: Interface
    controller: AbstractController
    members: np.ndarray
    safe: tuple[np.ndarray, np.ndarray]
    X: tuple[np.ndarray, np.ndarray]
    safe_abs: tuple[np.ndarray, np.ndarray]
    target: tuple[np.ndarray, np.ndarray] | None = None
    target_abs: tuple[np.ndarray, np.ndarray] | None = None


@dataclass
class SimulationResult:
    """What the Monte Carlo run observed.

    Events are evaluated at the sampling instants ``kτ, k = 0..T_d`` (what the guarantee
    covers) unless named ``*_continuous`` (every sub-step, for information).
    """

    paths: int
    horizon: int
    tau: float
    substeps: int
    method: str
    seed: int | None
    distance: np.ndarray  # (paths, T+1): ||ζ(kτ) − ζ̂(k)||₂ over the stacked outputs
    distance_inf: np.ndarray  # (paths, T+1): the largest |coordinate| of ζ(kτ) − ζ̂(k)
    concrete_ok: np.ndarray  # (paths,) bool: concrete specification met (safety/reach-avoid)
    concrete_ok_continuous: np.ndarray  # (paths,) also safe at every sub-step
    abstract_ok: np.ndarray  # (paths,) the abstraction met the deflated specification
    abstract_sink: np.ndarray  # (paths,) some abstraction left X̂
    in_X: np.ndarray  # (paths,) every concrete state stayed in its X at every kτ
    times_fine: np.ndarray  # (T*substeps+1,)
    record_xi: np.ndarray  # (n_record, T*substeps+1, n) representative subsystem
    record_x_hat: np.ndarray  # (n_record, T+1, n)
    record_index: int
    # (n_record, T*substeps, m): the concrete input ν at the start of every sub-step of
    # the representative subsystem (held over the sub-step in the figure)
    record_nu: np.ndarray | None = None
    nu_stats: list[dict[str, Any]] = field(default_factory=list)  # per group
    seconds: float = 0.0

    def __repr__(self) -> str:
        return (
            f"SimulationResult(paths={self.paths}, horizon={self.horizon}, tau={self.tau:g}, "
            f"substeps={self.substeps}, method={self.method!r}, seed={self.seed}, "
            f"concrete_ok={int(np.sum(self.concrete_ok))}/{self.paths}, "
            f"seconds={self.seconds:.3g})"
        )

    def close_count(self, eps: float) -> int:
        """Paths with ``sup_k ||ζ(kτ) − ζ̂(k)|| < ε``."""
        return int(np.sum(self.distance.max(axis=1) < eps))

    def close_count_inf(self, eps: float) -> int:
        """Paths with every output coordinate within ε at every sampling instant."""
        return int(np.sum(self.distance_inf.max(axis=1) < eps))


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


def _mm(x: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``x @ A.T`` over the last axis; fast for the tiny matrices of subsystems."""
    if A.shape == (1, 1):
        return x * A[0, 0]
    lead = x.shape[:-1]
    return (x.reshape(-1, x.shape[-1]) @ A.T).reshape(*lead, A.shape[0])


def _in_box(y: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """All coordinates of all subsystems in the box: (paths, N_g, q) -> (paths, N_g)."""
    return np.all((y >= box[0]) & (y <= box[1]), axis=-1)


def monte_carlo_bytes(
    *,
    paths: int,
    horizon: int,
    substeps: int,
    n_states: int,
    n_noise: int,
    n_coupling: int,
    n_inputs: int,
    n_subsystems: int,
    n_record: int,
    record_dim: int,
    nu_sample_paths: int = 200,
) -> int:
    """Bytes the closed-loop Monte Carlo of :func:`simulate_closed_loop` holds at its peak.

    Per path: about ten float64 arrays of the network's state (state, abstract state,
    forcing, next state and their temporaries), three of its noise and two of its coupled
    outputs, the two distance traces over the horizon and the int8 bookkeeping per
    subsystem. Besides: the recorded trajectories of the plotted paths (every sub-step)
    and the kept input samples (float32, every sub-step, kept twice while concatenated).
    Python ints: no overflow, a huge argument gives a huge estimate.

    Parameters
    ----------
    paths, horizon, substeps : int
    n_states, n_noise, n_coupling, n_inputs : int
        Σ n_i, Σ r_i, Σ q2_i and Σ m_i over the network.
    n_subsystems : int
    n_record, record_dim : int
        Paths recorded for the figure and the dimension of the recorded subsystem.
    nu_sample_paths : int
    """
    per_path = 8 * (10 * n_states + 3 * n_noise + 2 * n_coupling + 2 * (horizon + 1))
    per_path += 6 * n_subsystems
    n_rec = min(n_record, paths)
    record = 8 * n_rec * ((horizon * substeps + 1) + (horizon + 1)) * record_dim
    nu = 2 * 4 * min(nu_sample_paths, paths) * horizon * substeps * n_inputs
    return paths * per_path + record + nu


def check_monte_carlo_memory(limit: int | None = None, **sizes: int) -> int:
    """Refuse a Monte Carlo whose :func:`monte_carlo_bytes` exceeds ``limit`` (default
    ``ctabs.mdp.default_memory_limit()``); returns the estimate.

    Raises
    ------
    MemoryLimitError
        Naming ``paths`` and ``substeps`` and the estimate.
    """
    need = monte_carlo_bytes(**sizes)
    if limit is None:
        from ctabs.mdp import default_memory_limit

        limit = default_memory_limit()
    if need > limit:
        raise MemoryLimitError(
            f"paths/substeps: the closed-loop Monte Carlo with paths = {sizes['paths']} and "
            f"substeps = {sizes['substeps']} over {sizes['horizon']} periods needs about "
            f"{need / 2**30:.4g} GiB ({need} bytes), above the memory limit of "
            f"{limit / 2**30:.4g} GiB; lower paths or substeps",
            need,
            limit,
        )
    return need


def simulate_closed_loop(
    groups: Sequence[GroupSpec],
    M: sp.spmatrix,
    x0: Sequence[np.ndarray],
    x_hat0: Sequence[np.ndarray],
    *,
    tau: float,
    horizon: int,
    paths: int,
    seed: int | None = 0,
    substeps: int = 1,
    method: str = "exact",
    kind: str = "safety",
    n_record: int = 20,
    representative: int = 0,
    nu_sample_paths: int = 200,
    progress: Callable[[int], Any] | None = None,
) -> SimulationResult:
    """Simulate the closed-loop network ``paths`` times over ``T_d = horizon`` periods.

    Parameters
    ----------
    groups : sequence of GroupSpec
        One per class of identical subsystems; their ``members`` partition 0..N-1.
    M : sparse matrix, (Σp_i, Σq2_i)
        Coupling ``w = M ζ2`` (``M̂ = M``, ``Con_2a``).
    x0, x_hat0 : sequence of ndarray
        Initial concrete and abstract states per subsystem (ξ̂(0) must be a cell centre
        or is quantized by Π).
    tau, horizon : float, int
        Sampling time τ and horizon T_d.
    paths, seed : int
        Number of Monte Carlo paths and the seed of the generator.
    substeps : int
        Sub-intervals per sampling period (exact at every sub-step; Euler–Maruyama step
        for ``method="euler"``).
    method : {"exact", "euler"}
    kind : {"safety", "reach_avoid"}
    n_record, representative : int
        How many paths of which subsystem to keep for the trajectory figure.
    nu_sample_paths : int
        Paths whose inputs ν(t) are kept for the percentiles (min/max use all paths).
    progress : callable, optional
        Called with 1 after each sampling period.

    Returns
    -------
    SimulationResult
    """
    import time

    t_start = time.perf_counter()
    method = _v.choice(method, "method", ("exact", "euler"))
    kind = _v.choice(kind, "kind", ("safety", "reach_avoid"))
    paths = _v.integer(paths, "paths", minimum=1)
    horizon = _v.horizon(horizon)
    substeps = _v.integer(substeps, "substeps", minimum=1)
    tau = _v.positive(tau, "tau")
    seed = _v.seed(seed)
    n_record = _v.integer(n_record, "n_record", minimum=0)
    nu_sample_paths = _v.integer(nu_sample_paths, "nu_sample_paths", minimum=0)
    representative = _v.integer(representative, "representative", minimum=0)
    if len(x0) != len(x_hat0):
        raise InvalidArgumentError(
            f"x_hat0: {len(x_hat0)} abstract initial states for {len(x0)} subsystems", "x_hat0"
        )
    if representative >= len(x0):
        raise InvalidArgumentError(
            f"representative: need a subsystem index below {len(x0)}, got {representative}",
            "representative",
        )
    rng = np.random.default_rng(seed)
    N = len(x0)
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

    rep_sub = sub_of[representative]
    check_monte_carlo_memory(
        paths=paths,
        horizon=horizon,
        substeps=substeps,
        n_states=int(s_off[-1]),
        n_noise=sum(s.G.shape[1] for s in sub_of),
        n_coupling=int(q_off[-1]),
        n_inputs=sum(s.B.shape[1] for s in sub_of),
        n_subsystems=N,
        n_record=n_record,
        record_dim=rep_sub.A.shape[0],
        nu_sample_paths=nu_sample_paths,
    )
    h = tau / substeps
    G_data = []
    coupled = False
    for grp in groups:
        s, itf = grp.subsystem, grp.interface
        n, p = s.A.shape[0], s.D.shape[1]
        members = np.asarray(grp.members, dtype=np.int64)
        resid = s.D - s.B @ itf.H if p else np.zeros((n, 0))
        if p and has_coupling and np.abs(resid).max() > 1e-10 * max(1.0, np.abs(s.D).max()):
            coupled = True
        d = {
            "members": members,
            "n": n,
            "p": p,
            "q2": s.C2.shape[0],
            "sidx": s_off[members][:, None] + np.arange(n),
            "pidx": p_off[members][:, None] + np.arange(p),
            "qidx": q_off[members][:, None] + np.arange(s.C2.shape[0]),
            "A_cl": s.A + s.B @ itf.K,
            "resid": resid,
            "C2P": s.C2 @ itf.P,
            "C1P": s.C1 @ itf.P,
            "r": s.G.shape[1],
        }
        G_data.append(d)

    if method == "exact":
        if coupled:
            if s_off[-1] > _DENSE_LIMIT:
                raise InvalidArgumentError(
                    f"D != BH (Con_3 residual) couples the closed loop of {int(s_off[-1])} "
                    f"states; the exact network exponential is limited to {_DENSE_LIMIT}",
                    "groups",
                )
            Acl = np.zeros((s_off[-1], s_off[-1]))
            Gn = np.zeros((s_off[-1], sum(sub_of[i].G.shape[1] for i in range(N))))
            C2b = sp.block_diag([sub_of[i].C2 for i in range(N)], format="csr")
            Rb = sp.block_diag([G_data[owner[i]]["resid"] for i in range(N)], format="csr")
            r_off = 0
            for i in range(N):
                d = G_data[owner[i]]
                sl = slice(s_off[i], s_off[i + 1])
                Acl[sl, sl] = d["A_cl"]
                r = sub_of[i].G.shape[1]
                Gn[sl, r_off : r_off + r] = sub_of[i].G
                r_off += r
            Acl += (Rb @ M @ C2b).toarray()
            net_disc = exact_discretization(Acl, Gn, h)
        else:
            for d, grp in zip(G_data, groups, strict=True):
                d["disc"] = exact_discretization(d["A_cl"], grp.subsystem.G, h)

    # state per group: (paths, N_g, n)
    xi = []
    xh = []
    for d, grp in zip(G_data, groups, strict=True):
        x0g = np.stack([np.asarray(x0[i], dtype=float) for i in d["members"]])
        xh0g = np.stack([np.asarray(x_hat0[i], dtype=float) for i in d["members"]])
        q, _, _ = grp.controller.quantize(xh0g)
        xi.append(np.broadcast_to(x0g, (paths, *x0g.shape)).copy())
        xh.append(np.broadcast_to(q, (paths, *q.shape)).copy())

    Np = paths
    T = horizon
    distance = np.zeros((Np, T + 1))
    distance_inf = np.zeros((Np, T + 1))
    in_X = np.ones(Np, dtype=bool)
    abs_sink = np.zeros(Np, dtype=bool)
    # reach-avoid bookkeeping per subsystem: 0 running, 1 reached, -1 failed
    c_state = [np.zeros((Np, len(d["members"])), dtype=np.int8) for d in G_data]
    c_state_cont = [np.zeros((Np, len(d["members"])), dtype=np.int8) for d in G_data]
    a_state = [np.zeros((Np, len(d["members"])), dtype=np.int8) for d in G_data]

    rep_g = int(owner[representative])
    rep_local = int(np.nonzero(G_data[rep_g]["members"] == representative)[0][0])
    n_rec = min(n_record, Np)
    rec_xi = np.zeros((n_rec, T * substeps + 1, G_data[rep_g]["n"]))
    rec_xh = np.zeros((n_rec, T + 1, G_data[rep_g]["n"]))
    rec_nu = np.zeros((n_rec, T * substeps, groups[rep_g].subsystem.B.shape[1]))
    n_nu = min(nu_sample_paths, Np)
    nu_min = [np.full(grp.subsystem.B.shape[1], np.inf) for grp in groups]
    nu_max = [np.full(grp.subsystem.B.shape[1], -np.inf) for grp in groups]
    nu_norm_max = [0.0 for _ in groups]
    nu_samples: list[list[np.ndarray]] = [[] for _ in groups]

    def coupling_in(parts: list[np.ndarray]) -> list[np.ndarray]:
        """Stack per-group internal outputs, apply M, split back per group."""
        if not has_coupling:
            return [np.zeros((Np, len(d["members"]), d["p"])) for d in G_data]
        z = np.zeros((Np, int(q_off[-1])))
        for d, part in zip(G_data, parts, strict=True):
            if d["q2"]:
                z[:, d["qidx"]] = part
        w = (M @ z.T).T
        return [w[:, d["pidx"]] for d in G_data]

    def outputs_check(k: int, fine: bool) -> None:
        """Update the specification bookkeeping with the current states."""
        for g, grp in enumerate(groups):
            y = _mm(xi[g], grp.subsystem.C1)
            st = c_state_cont[g] if fine else c_state[g]
            running = st == 0
            if kind == "reach_avoid" and grp.target is not None:
                reached = _in_box(y, grp.target)
                st[running & reached] = 1
                running = st == 0
            st[running & ~_in_box(y, grp.safe)] = -1

    def abstract_check(g: int, inside: np.ndarray) -> None:
        d, grp = G_data[g], groups[g]
        st = a_state[g]
        y = _mm(xh[g], d["C1P"])
        running = st == 0
        ok_safe = _in_box(y, grp.safe_abs) & inside
        if kind == "reach_avoid" and grp.target_abs is not None:
            reached = _in_box(y, grp.target_abs) & inside
            st[running & reached] = 1
            running = st == 0
        st[running & ~ok_safe] = -1

    def record_sample(k: int) -> None:
        nonlocal in_X
        dist2 = np.zeros(Np)
        dinf = np.zeros(Np)
        for g, (d, grp) in enumerate(zip(G_data, groups, strict=True)):
            diff = _mm(xi[g], grp.subsystem.C1) - _mm(xh[g], d["C1P"])
            dist2 += np.einsum("ijk,ijk->i", diff, diff)
            if diff.size:
                dinf = np.maximum(dinf, np.abs(diff).reshape(Np, -1).max(axis=1))
            in_X &= np.all(_in_box(xi[g], grp.X), axis=1)
        distance[:, k] = np.sqrt(dist2)
        distance_inf[:, k] = dinf
        outputs_check(k, fine=False)
        rec_xh[:, k] = xh[rep_g][:n_rec, rep_local]

    # step 0
    sunk = []
    for g, grp in enumerate(groups):
        idx0 = grp.controller.state_index(xh[g])
        inside0 = idx0 < grp.controller.grid.n_cells
        sunk.append(~inside0)
        abs_sink |= ~np.all(inside0, axis=1)
        abstract_check(g, inside0)
    record_sample(0)
    outputs_check(0, fine=True)
    rec_xi[:, 0] = xi[rep_g][:n_rec, rep_local]

    for k in range(T):
        # abstract inputs and internal inputs at step k
        idx = []
        nu_hat = []
        for g, grp in enumerate(groups):
            ix = grp.controller.state_index(xh[g])
            ix[sunk[g]] = grp.controller.grid.n_cells
            idx.append(ix)
            nu_hat.append(grp.controller.abstract_input(k, ix))
        w_hat = coupling_in([_mm(xh[g], d["C2P"]) for g, d in enumerate(G_data)])
        w_k = coupling_in([_mm(xi[g], groups[g].subsystem.C2) for g in range(len(groups))])
        xi_k = [x.copy() for x in xi]
        frozen = [
            grp.interface.sampled_part(xi_k[g], xh[g], w_k[g], w_hat[g])
            for g, grp in enumerate(groups)
        ]
        for j in range(substeps):
            # w(t) = M ζ2(t) at the sub-step: needed by ν(t) (and by the Euler drift)
            w_t = (
                coupling_in([_mm(xi[g], groups[g].subsystem.C2) for g in range(len(groups))])
                if j
                else w_k
            )
            nus = []
            for g, grp in enumerate(groups):
                itf = grp.interface
                nu = _mm(xi[g], itf.K) + frozen[g]
                if G_data[g]["p"]:
                    nu = nu - _mm(w_t[g], itf.H)
                nus.append(nu)
                if g == rep_g:
                    rec_nu[:, k * substeps + j] = nu[:n_rec, rep_local]
                nu_min[g] = np.minimum(nu_min[g], nu.min(axis=(0, 1)))
                nu_max[g] = np.maximum(nu_max[g], nu.max(axis=(0, 1)))
                nrm = np.abs(nu[..., 0]) if nu.shape[-1] == 1 else np.linalg.norm(nu, axis=-1)
                nu_norm_max[g] = max(nu_norm_max[g], float(nrm.max()))
                nu_samples[g].append(nu[:n_nu].reshape(-1, nu.shape[-1]).astype(np.float32))
            if method == "euler":
                for g, grp in enumerate(groups):
                    s = grp.subsystem
                    drift = _mm(xi[g], s.A) + _mm(nus[g], s.B) + s.b
                    if G_data[g]["p"]:
                        drift = drift + _mm(w_t[g], s.D)
                    z = rng.standard_normal((Np, xi[g].shape[1], s.G.shape[1]))
                    xi[g] = xi[g] + drift * h + np.sqrt(h) * _mm(z, s.G)
            elif coupled:
                Phi, Gam, L = net_disc
                flat = np.zeros((Np, int(s_off[-1])))
                forcing = np.zeros_like(flat)
                for g, (d, grp) in enumerate(zip(G_data, groups, strict=True)):
                    s = grp.subsystem
                    flat[:, d["sidx"]] = xi[g]
                    forcing[:, d["sidx"]] = _mm(frozen[g], s.B) + s.b
                z = rng.standard_normal((Np, L.shape[1]))
                flat = flat @ Phi.T + forcing @ Gam.T + z @ L.T
                for g, d in enumerate(G_data):
                    xi[g] = flat[:, d["sidx"]]
            else:
                for g, (d, grp) in enumerate(zip(G_data, groups, strict=True)):
                    s = grp.subsystem
                    Phi, Gam, L = d["disc"]
                    forcing = _mm(frozen[g], s.B) + s.b
                    if d["p"]:
                        # zero when D = BH exactly; kept frozen at w(kτ) otherwise
                        forcing = forcing + _mm(w_k[g], d["resid"])
                    z = rng.standard_normal((Np, xi[g].shape[1], L.shape[1]))
                    xi[g] = _mm(xi[g], Phi) + _mm(forcing, Gam) + _mm(z, L)
            rec_xi[:, k * substeps + j + 1] = xi[rep_g][:n_rec, rep_local]
            if j < substeps - 1:
                outputs_check(k, fine=True)
        # abstract transition ξ̂(k+1) = Π(ξ̂ + ν̂ + D̃ŵ + R̃ς)
        for g, grp in enumerate(groups):
            c = grp.controller
            nxt = xh[g] + nu_hat[g]
            if c.D_tilde is not None:
                nxt = nxt + _mm(w_hat[g], c.D_tilde)
            if c.noise_std is not None and np.any(c.noise_std > 0):
                nxt = nxt + rng.standard_normal(nxt.shape) * c.noise_std
            q, _, inside = c.quantize(nxt)
            # once in the sink the MDP stays there
            sunk[g] |= ~inside
            inside = ~sunk[g]
            xh[g] = q
            abs_sink |= ~np.all(inside, axis=1)
            abstract_check(g, inside)
        record_sample(k + 1)
        outputs_check(k + 1, fine=True)
        if progress is not None:
            progress(1)

    def success(states: list[np.ndarray]) -> np.ndarray:
        ok = np.ones(Np, dtype=bool)
        for st in states:
            if kind == "reach_avoid":
                ok &= np.all(st == 1, axis=1)
            else:
                ok &= np.all(st == 0, axis=1)
        return ok

    nu_stats = []
    for g, grp in enumerate(groups):
        allnu = np.concatenate(nu_samples[g], axis=0) if nu_samples[g] else np.zeros((0, 1))
        pct = {}
        for pc in (0.1, 1, 5, 50, 95, 99, 99.9):
            pct[str(pc)] = np.percentile(allnu, pc, axis=0).tolist() if allnu.size else []
        nu_stats.append(
            {
                "members": int(len(grp.members)),
                "min": nu_min[g].tolist(),
                "max": nu_max[g].tolist(),
                "max_norm": nu_norm_max[g],
                "percentiles": pct,
                "percentile_paths": n_nu,
            }
        )

    return SimulationResult(
        paths=Np,
        horizon=T,
        tau=tau,
        substeps=substeps,
        method=method,
        seed=seed,
        distance=distance,
        distance_inf=distance_inf,
        concrete_ok=success(c_state),
        concrete_ok_continuous=success(c_state_cont) & success(c_state),
        abstract_ok=success(a_state),
        abstract_sink=abs_sink,
        in_X=in_X,
        times_fine=np.arange(T * substeps + 1) * h,
        record_xi=rec_xi,
        record_x_hat=rec_xh,
        record_index=representative,
        record_nu=rec_nu,
        nu_stats=nu_stats,
        seconds=time.perf_counter() - t_start,
    )
