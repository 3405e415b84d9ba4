"""The whole method, end to end (docs/method.md).

``run_model`` takes a validated :class:`~ctabs.app.modelfile.Model` and

1. synthesizes one storage certificate per distinct subsystem (``Thm_3a``), in the
   chosen mode and, for comparison, in the other one;
2. composes them into the network's simulation function (``Thm: Comp1``);
3. fixes ε (given, or the smallest one meeting ``spec.closeness_target``) and deflates
   the safe (and target) boxes by ε per output coordinate;
4. builds one finite MDP per distinct subsystem and synthesizes its safety /
   reach-avoid controller (time-varying policy);
5. computes ``||ν̂||∞`` from the synthesized policies over the states they can reach;
6. bounds ``P(sup_k ||ζ(kτ) − ζ̂(k)|| ≥ ε)`` (``Thm_1a``) and the end-to-end guarantee
   ``P(concrete network meets the spec) ≥ P_abs − P_close``;
7. refines the controllers through the interface ``Eq_405a`` and simulates the closed
   loop (Monte Carlo with Clopper–Pearson intervals).

Every guarantee holds at the sampling instants only, for trajectories inside the compact
sets X and X̂, in the stated mode (paper mode is not a guarantee, docs/soundness.md).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np

from ctabs import _interrupt
from ctabs._blas import one_blas_thread
from ctabs._core import __version__
from ctabs._progress import Progress
from ctabs.abstraction._inputs import W_HAT_LIMIT as W_HAT_LIMIT
from ctabs.abstraction._inputs import dedupe as _dedupe
from ctabs.abstraction._inputs import internal_input_values as internal_input_values
from ctabs.abstraction._inputs import network_nu_hat as _network_nu_hat
from ctabs.abstraction._inputs import reachable_input_sup as reachable_input_sup
from ctabs.abstraction.grid import Grid
from ctabs.abstraction.mdp import build_mdp
from ctabs.app.modelfile import Box, Model, SubsystemModel, load_model
from ctabs.app.results import (
    BudgetTerms,
    ClassResult,
    CurveCheck,
    DistanceSup,
    ErrorBudget,
    Estimate,
    GridInfo,
    Guarantee,
    InputStats,
    InternalInputs,
    MdpSize,
    MethodBound,
    ModeBounds,
    ModelSummary,
    MonteCarlo,
    PaperReference,
    ReducedOrder,
    RunResult,
    jsonable,
    network_info,
)
from ctabs.certificates.closeness import Closeness, kappa_tilde_for_confidence
from ctabs.certificates.composition import compose
from ctabs.certificates.modes import mode_of
from ctabs.certificates.storage import synthesize_storage
from ctabs.control.refine import AbstractController, Controller, Interface
from ctabs.control.synthesis import Engine, reach_avoid, safety
from ctabs.exceptions import CtabsError, InvalidArgumentError
from ctabs.simulation.simulate import GroupSpec, SimulationResult, plan_monte_carlo, run_monte_carlo
from ctabs.simulation.stats import clopper_pearson
from ctabs.systems import AffineSubsystem, Classes, Network

__all__ = ["RunResult", "run", "run_model", "check_model", "export_model", "export_prism"]

CONFIDENCE = 0.95

_log = logging.getLogger("ctabs")


# --------------------------------------------------------------------------- helpers


@dataclass
class _Class:
    """A class of identical subsystems (equal data up to the initial state)."""

    index: int
    model: SubsystemModel
    members: np.ndarray
    subsystem: Any = None
    grid: Any = None
    delta_grid: float = 0.0
    delta: float = 0.0
    delta_reason: str = ""
    certificates: dict[str, Any] = field(default_factory=dict)
    cert_errors: dict[str, str] = field(default_factory=dict)
    mdp: Any = None
    vi: Any = None
    safe_mask: np.ndarray | None = None
    target_mask: np.ndarray | None = None


def _classes(model: Model) -> list[_Class]:
    """The classes of identical subsystems (equal data up to the initial state): the one
    grouping of :class:`ctabs.systems.Classes`, keyed by the model file's class key."""
    groups = Classes.of_items(model.subsystems, key=lambda s: s.class_key)
    return [
        _Class(index=c, model=rep, members=np.array(groups.members[c], dtype=np.int64))
        for c, rep in enumerate(groups.representatives)
    ]


def _make_grid(sm: SubsystemModel) -> Any:
    ab = sm.abstraction
    if ab.widths is not None:
        return Grid(sm.X_hat.lower, sm.X_hat.upper, widths=ab.widths)
    return Grid(sm.X_hat.lower, sm.X_hat.upper, counts=ab.counts)


def _lattice_aligned(grid: Any, inputs: np.ndarray, starts: np.ndarray) -> bool:
    """Every input is a multiple of the cell widths and every start is a cell centre."""
    w = np.asarray(grid.widths, dtype=float)
    lo = np.asarray(grid.lower, dtype=float)
    ratio = inputs / w
    if np.any(np.abs(ratio - np.round(ratio)) > 1e-9):
        return False
    off = (starts - lo) / w - 0.5
    return bool(np.all(np.abs(off - np.round(off)) <= 1e-9))


def _effective_delta(cls: _Class, model: Model) -> tuple[float, str]:
    """δ for the certificate.

    With R̃ = 0, D̃ = 0, lattice-aligned inputs and centred starts every successor
    ``ξ̂ + ν̂`` is itself a cell centre, so Π moves no reachable point: the finite
    abstraction coincides with Σ̃ along its runs and δ = 0 is exact (the paper's
    non-quantized abstraction). Otherwise δ = ½||η||₂.
    """
    ab = cls.model.abstraction
    g = cls.grid
    deterministic = ab.noise_std is None or not np.any(ab.noise_std > 0)
    starts = _x_hat0_batch([model.subsystems[i] for i in cls.members], g)
    if deterministic and ab.D_tilde is None and _lattice_aligned(g, ab.inputs, starts):
        return 0.0, (
            "R̃ = 0, D̃ = 0, inputs on the cell lattice and ξ̂(0) a cell centre: every "
            "abstract successor is a cell centre, so Π is exact along the abstract runs"
        )
    return float(g.delta), "δ = ½‖η‖₂ (half the cell diagonal)"


def _x_hat0(sm: SubsystemModel, grid: Any) -> np.ndarray:
    """ξ̂(0): the given one, else Π(ξ(0)) (the centre of the cell holding ξ(0))."""
    return _x_hat0_batch([sm], grid)[0]


def _x_hat0_batch(sms: list[SubsystemModel], grid: Any) -> np.ndarray:
    """ξ̂(0) of several subsystems of one class, snapped to their cell centres."""
    pts = np.stack([s.x_hat0 if s.x_hat0 is not None else s.x0 for s in sms]).astype(float)
    idx = np.asarray(grid.index_of(pts), dtype=np.int64)
    bad = np.nonzero(idx >= grid.n_cells)[0]
    if bad.size:
        raise InvalidArgumentError(
            f"ξ̂(0) = {pts[bad[0]].tolist()} lies outside X̂", argument="x_hat0"
        )
    return np.asarray(grid.center_of(idx), dtype=float)


def _synthesize(cls: _Class, model: Model, mode: str, kappa_tilde: float | None = None) -> Any:
    sm = cls.model
    co = sm.certificate
    ab = sm.abstraction
    kw: dict[str, Any] = {
        "X": sm.X.as_tuple(),
        "X_hat": sm.X_hat.as_tuple(),
        "mode": mode,
        "kappa_tilde": co.kappa_tilde if kappa_tilde is None else kappa_tilde,
        "k_max": co.k_max if kappa_tilde is None else None,
        "M_bar": co.M_bar,
        "K": co.K,
        "P": "auto" if co.P_auto else co.P,
        "F": co.F,
        "pi": co.pi,
        "kappa_bar": co.kappa_bar,
        "delta": cls.delta,
        "R_tilde": ab.R_tilde,
        "D_tilde": ab.D_tilde,
        "W_hat": None if ab.W_hat is None else ab.W_hat.as_tuple(),
    }
    return synthesize_storage(cls.subsystem, model.tau, **kw)


# --------------------------------------------------------------------------- internal inputs


def _internal_inputs(
    model: Model, classes: list[_Class], mode: str, limit: int = W_HAT_LIMIT
) -> dict[int, dict[str, Any]]:
    """The internal-input points ŵ each class's MDP ranges over (classes with D̃ ≠ 0).

    Soundness of the adversarial treatment (max over ν̂, min over ŵ): the value P_i of
    subsystem i's MDP is a lower bound on its abstraction meeting the spec for ANY
    sequence of ŵ_i(k) drawn from the MDP's points, however it depends on the history
    (the neighbours' states at step k depend on the past only, and ς_i(k) is independent
    of them). So the points must contain every value ŵ_i can take: the enumerated set
    (``internal_input_values``) over the neighbours' cell centres, unioned over the
    class's members. User-given ``w_points`` must contain it.

    The neighbours' sink is not a cell centre, so once a neighbour j has left X̂ the
    realized ŵ_i may lie outside the points. For safety this does not matter: j in the
    sink already violates the network's specification, and until the first time any
    subsystem enters the sink every ŵ is covered. Replacing the ŵ's after that time by
    covered ones changes no run on the event "every subsystem safe up to T_d", so each
    subsystem's failure probability is still ≤ 1 − P_i and the union bound
    ``1 − Σ(1 − P_i)`` holds. For reach-avoid a subsystem that reached its target may
    still leave X̂ while its neighbours run, which this argument does not cover: refused.
    """
    from ctabs.exceptions import ConditionError, ModelFileError

    ct_classes = [c for c in classes if c.model.abstraction.D_tilde is not None]
    if not ct_classes:
        return {}
    if model.spec.kind == "automaton" and model.M.nnz:
        raise ConditionError(
            "an automaton specification with D_tilde != 0 on a coupled network is not "
            "supported: a subsystem whose automaton has accepted may leave X̂ (the sink) "
            "while its neighbours still run, and their internal inputs ŵ are then not "
            "covered by the MDP's adversarial choices; use D_tilde = 0 (the abstractions "
            "decouple and the network's specification is the conjunction of the "
            "subsystems', docs/guarantees.md)",
            condition="w_hat_enumeration",
        )
    if model.spec.kind == "reach_avoid" and model.M.nnz:
        raise ConditionError(
            "reach-avoid with D_tilde != 0 on a coupled network is not supported: a "
            "subsystem that has reached its target may leave X̂ (the sink) while its "
            "neighbours still run, and their internal inputs ŵ are then not covered by the "
            "MDP's adversarial choices (safety has no such gap: the sink is unsafe)",
            condition="w_hat_enumeration",
        )
    N = model.N
    cls_of = np.zeros(N, dtype=np.int64)
    for c in classes:
        cls_of[c.members] = c.index
    p = np.array([s.p for s in model.subsystems], dtype=np.int64)
    q2 = np.array([s.q2 for s in model.subsystems], dtype=np.int64)
    grids = [classes[cls_of[i]].grid for i in range(N)]

    def P_of(c: _Class) -> np.ndarray:
        if mode in c.certificates:
            return np.asarray(c.certificates[mode].P, dtype=float)
        # no certificate (export-prism): the synthesis's P, given or the identity
        return c.model.certificate.P if c.model.certificate.P is not None else np.eye(c.model.n)

    C2P_cls = [c.model.C2 @ P_of(c) for c in classes]
    C2P = [C2P_cls[cls_of[i]] for i in range(N)]
    M = model.M.tocsr()
    p_off = np.concatenate([[0], np.cumsum(p)]).astype(np.int64)
    q_off = np.concatenate([[0], np.cumsum(q2)]).astype(np.int64)
    out: dict[int, dict[str, Any]] = {}
    for c in ct_classes:
        cache: dict[Any, np.ndarray] = {}
        parts: list[np.ndarray] = []
        for i in c.members:
            a, b = M.indptr[p_off[i]], M.indptr[p_off[i + 1]]
            cols, vals = M.indices[a:b], M.data[a:b]
            rows = np.repeat(np.arange(int(p[i])), np.diff(M.indptr[p_off[i] : p_off[i + 1] + 1]))
            own = np.searchsorted(q_off, cols, side="right") - 1
            # identical (neighbour class, coupling block) multisets give identical sets
            sig = tuple(
                sorted(
                    (
                        int(cls_of[j]),
                        tuple(
                            zip(
                                rows[own == j].tolist(),
                                (cols[own == j] - q_off[j]).tolist(),
                                vals[own == j].tolist(),
                                strict=True,
                            )
                        ),
                    )
                    for j in np.unique(own)
                )
            )
            if sig not in cache:
                cache[sig] = internal_input_values(M, p, q2, grids, C2P, int(i), limit=limit)
            parts.append(cache[sig])
        allp = np.concatenate(parts, axis=0)
        scale = float(np.abs(allp).max()) if allp.size else 1.0
        pts = _dedupe(allp, scale)
        ab = c.model.abstraction
        if pts.shape[0] > limit:
            raise ConditionError(
                f"class {c.index} (subsystems {c.members[:5].tolist()}...): its members' "
                f"internal inputs ŵ take {pts.shape[0]} > {limit} distinct values together",
                condition="w_hat_enumeration",
            )
        tol = 1e-9 * max(1.0, scale)
        if ab.W_hat is not None:
            bad = ~ab.W_hat.grow(tol).contains(pts)
            if np.any(bad):
                raise ModelFileError(
                    f"{model.path}: {ab.key}.W_hat: the abstract internal input "
                    f"ŵ = {pts[bad][0].tolist()} (neighbours' cell centres through M Ĉ2) "
                    f"lies outside W_hat = [{ab.W_hat.lower.tolist()}, "
                    f"{ab.W_hat.upper.tolist()}] (Con111)",
                    path=model.path,
                    key=f"{ab.key}.W_hat",
                )
        if ab.w_points is not None:
            d = np.abs(pts[:, None, :] - ab.w_points[None, :, :]).max(axis=2).min(axis=1)
            missing = pts[d > tol]
            if missing.size:
                raise ModelFileError(
                    f"{model.path}: {ab.key}.w_points: misses {missing.shape[0]} of the "
                    f"{pts.shape[0]} values the abstract internal input ŵ can take (e.g. "
                    f"{missing[0].tolist()}); the MDP's adversarial ŵ must cover every one "
                    "for the guarantee to hold — omit w_points to use the exact set",
                    path=model.path,
                    key=f"{ab.key}.w_points",
                )
            used, source = ab.w_points, "w_points (checked to contain every reachable ŵ)"
        else:
            used, source = pts, "enumerated: every value over the neighbours' cell centres"
        out[c.index] = {
            "points": used,
            "reachable": pts,
            "n_reachable": int(pts.shape[0]),
            "source": source,
        }
    return out


def _check_face_ties(c: _Class, w_points: np.ndarray | None) -> None:
    """Refuse deterministic successors that land exactly on a cell face.

    On an axis without abstraction noise the successor of a centre x is the cell of
    ``x + ν̂ + D̃ŵ``; from a centre, that point is on a face iff ``½ + s/η`` is an integer
    (s the shift). There the cell is decided by the last bit of floating-point sums
    that the MDP and the controller running online may evaluate in different orders, so
    the MDP need not describe the abstraction that is run. This happens for lattice-
    aligned shifts of half a cell (e.g. D̃ = ½ with ŵ a sum of centres); with noise on
    the axis the kernel is continuous in the shift and a last-bit difference is harmless.
    """
    from ctabs.exceptions import ConditionError

    ab = c.model.abstraction
    # the abstraction's axes: n̂ of them (P is n × n̂)
    sigma = np.zeros(ab.inputs.shape[1]) if ab.noise_std is None else np.asarray(ab.noise_std)
    det = np.nonzero(sigma == 0)[0]
    if det.size == 0:
        return
    shifts = ab.inputs[:, det]
    if ab.D_tilde is not None and w_points is not None:
        dw = w_points @ ab.D_tilde.T
        shifts = (shifts[:, None, :] + dw[None, :, det]).reshape(-1, det.size)
    eta = np.asarray(c.grid.widths, dtype=float)[det]
    r = shifts / eta + 0.5
    off = np.abs(r - np.round(r))
    bad = np.argwhere(off < 1e-9)
    if bad.size:
        k, j = bad[0]
        raise ConditionError(
            f"class {c.index}: a deterministic abstract successor lands exactly on a cell "
            f"face (axis {int(det[j])}: shift ν̂ + D̃ŵ = {shifts[k, j]:.6g} is "
            f"{r[k, j] - 0.5:.6g} cell widths), where floating-point rounding decides the "
            "cell; the MDP's guarantee would not be reliable. Shift the inputs or D̃ by a "
            "fraction of a cell, change the grid, or add abstraction noise on that axis",
            condition="face_tie",
        )


# --------------------------------------------------------------------------- result

SOUND_METHODS = (
    ("gaussian_inf", "gaussian", "inf"),
    ("gaussian_2", "gaussian", "2"),
    ("kushner", "kushner", "2"),
)
"""The sound closeness methods the pipeline reports: (name, method, norm). Every one
bounds the ∞-norm event (each output coordinate within ε) that ε-deflation needs: the
2-norm bounds do too, since ‖·‖∞ ≤ ‖·‖₂."""


def _smallest_eps(cl: Closeness, target: float, method: str, norm: str) -> float | None:
    """Smallest ε with closeness bound ≤ target (None when no ε reaches it)."""
    try:
        return float(cl.smallest_eps(target, method, norm, rtol=1e-8))
    except CtabsError:
        return None


def _reduced_order_info(c: _Class, cert: Any) -> dict[str, Any]:
    """n, n̂, where P came from and the directions the abstraction leaves out, in words
    (the model file's ``states`` names when given, else vectors)."""
    from ctabs.certificates.storage import abstracted_directions

    comp = cert.abstracted_away()
    names = c.model.state_names
    return {
        "n": int(cert.P.shape[0]),
        "n_hat": int(cert.n_hat),
        "P_source": cert.P_source,
        "abstracted_away": abstracted_directions(comp, names),
        "abstracted_away_vectors": comp.T.tolist(),
        "abstract_coordinates": abstracted_directions(cert.P, names),
    }


def _stacked_error_data(
    model: Model, classes: list[_Class], mode: str, x_hat0: list[Any]
) -> tuple[np.ndarray, np.ndarray]:
    """The stacked initial error ``e0 = ξ(0) − P ξ̂(0)`` and the cell widths η of the
    quantization (zero where Π moves no reachable point, δ = 0); η is stacked over the
    abstract states (n̂_i each, P_i being n_i × n̂_i)."""
    n_of = np.zeros(model.N, dtype=np.int64)
    nh_of = np.zeros(model.N, dtype=np.int64)
    for c in classes:
        n_of[c.members] = c.model.A.shape[0]
        nh_of[c.members] = c.certificates[mode].P.shape[1]
    off = np.concatenate([[0], np.cumsum(n_of)])
    offh = np.concatenate([[0], np.cumsum(nh_of)])
    e0 = np.zeros(int(off[-1]))
    eta = np.zeros(int(offh[-1]))
    for c in classes:
        P = c.certificates[mode].P
        w = np.asarray(c.grid.widths, dtype=float) if c.delta > 0 else np.zeros(P.shape[1])
        for i in c.members:
            e0[off[i] : off[i + 1]] = model.subsystems[i].x0 - P @ x_hat0[i]
            eta[offh[i] : offh[i + 1]] = w
    return e0, eta


def _method_entry(
    cl: Closeness, name: str, method: str, norm: str, eps: float, p_abs: float
) -> dict[str, Any]:
    try:
        pc = cl.bound(eps, method, norm)
    except CtabsError as exc:
        return {"method": method, "norm": norm, "error": f"{type(exc).__name__}: {exc}"}
    return {
        "method": method,
        "norm": norm,
        "closeness_bound": pc,
        "closeness_probability_lower": 1.0 - pc,
        "end_to_end_lower": max(0.0, p_abs - pc),
        "eps_for_closeness_0.9": _smallest_eps(cl, 0.1, method, norm),
    }


def _advice(budget: dict[str, Any], eps: float) -> tuple[list[str], bool]:
    """What shrinks the error budget, from the numbers that dominate it, and whether a
    stronger feedback (larger κ̃) is what would help."""
    sd = budget["noise_sd_total"]
    bounded = {
        "ν̂ (the abstract inputs the policy applies)": budget["bounded_nu_hat"],
        "ŵ (the abstract internal inputs over Ŵ)": budget["bounded_w_hat"],
        "quantization (half a cell per axis)": budget["bounded_quantization"],
        "the drift b and the initial error": budget["deterministic_b_and_e0"],
    }
    # what the bound uses (at most the sum of the lines: they may peak at other coordinates)
    total_b = budget["bounded_total"]
    out = []
    gain_helps = False
    if total_b >= eps:
        big = max(bounded, key=lambda k: bounded[k])
        out.append(
            f"the bounded part of the error reaches {total_b:.4g} ≥ ε = {eps:.4g}, mostly "
            f"from {big} ({bounded[big]:.4g}): shrink it (smaller abstract inputs, a finer "
            "grid, a smaller Ŵ) or choose a larger ε; a larger κ̃ does not shrink it"
        )
    elif sd > 0 and (eps - total_b) < 4.0 * sd:
        gain_helps = budget["noise_sd_concrete"] >= budget["noise_sd_abstraction"]
        src = "the concrete noise G (Σ)" if gain_helps else "the abstraction's noise R̃"
        out.append(
            f"the noise standard deviation per output coordinate is {sd:.4g} (mostly {src}) "
            f"against the margin ε − bounded part = {eps - total_b:.4g}: "
            + (
                "a stronger feedback (larger κ̃) shrinks Σ"
                if src.startswith("the concrete")
                else "a smaller R̃ shrinks it"
            )
            + ", or choose a larger ε"
        )
    return out, gain_helps


@one_blas_thread
def _kappa_tilde_needed(
    model: Model,
    classes: list[_Class],
    network: Any,
    eps: float,
    T: int,
    nu: Any,
    V0: float,
    confidence: float,
    e0: Any = None,
    eta: Any = None,
) -> float | None:
    """The κ̃ (same for every class) whose sound certificate gives closeness ≥ confidence
    at ε (``kappa_tilde_for_confidence``); None when out of reach or not applicable (a
    given K fixes κ̃)."""
    if any(c.model.certificate.K is not None for c in classes):
        return None

    def build(kt: float) -> Any:
        per = {c.index: _synthesize(c, model, "sound", kappa_tilde=kt) for c in classes}
        certs: list[Any] = [None] * model.N
        for c in classes:
            for i in c.members:
                certs[i] = per[c.index]
        mu = model.mu
        if mu is None and model.M.shape[1] == 0:
            mu = np.array([1.0 / x.alpha_gain for x in certs])
        return compose(network, certs, mu=mu)

    try:
        r = kappa_tilde_for_confidence(
            network,
            model.tau,
            confidence,
            eps,
            T,
            nu,
            X=None,
            X_hat=None,
            V0=V0,
            kappa_tilde_range=(1.0, 1e7),
            rtol=1e-2,
            build=build,
            method="best",
            norm="inf",
            e0=e0,
            eta=eta,
        )
    except CtabsError:
        return None
    return float(r.kappa_tilde)


@one_blas_thread
def _query(what: str, obj: Any, *args: Any) -> Any:
    """One closeness query (a pure function: a task on a cluster).

    ``what`` is ``"entry"`` (a method's bound at ε and its smallest ε for closeness 0.9
    and for a non-vacuous bound), ``"smallest_eps"``, ``"budget"`` (the exact law's error
    budget and κ_d), ``"curve"`` (a method's bound at every ε of a grid) on a
    :class:`Closeness` ``obj``, or ``"clopper_pearson"`` (the intervals of the counts
    ``obj`` out of ``args[0]`` paths at confidence ``args[1]``).
    """
    if what == "entry":
        method, norm, eps, p_abs = args
        entry = _method_entry(obj, "", method, norm, eps, p_abs)
        ok = "closeness_bound" in entry
        return entry, _smallest_eps(obj, 1.0 - 1e-6, method, norm) if ok else None
    if what == "smallest_eps":
        return _smallest_eps(obj, *args)
    if what == "budget":
        out: dict[str, Any] = {}
        try:
            out["budget"] = obj.budget()
        except CtabsError as exc:
            out["budget_error"] = f"{type(exc).__name__}: {exc}"
        try:
            out["kappa_d"] = float(obj.cert.kappa_d)
        except CtabsError as exc:
            out["kappa_d_error"] = f"{type(exc).__name__}: {exc}"
        return out
    if what == "curve":
        method, norm, grid = args
        try:
            return np.array([obj.bound(e, method, norm) for e in grid])
        except CtabsError:
            return None
    if what == "clopper_pearson":
        n, conf = args
        return np.array([clopper_pearson(int(k), n, conf) for k in obj]).reshape(-1, 2)
    raise InvalidArgumentError(f"what: unknown closeness query {what!r}", "what")


def _stage(
    client: Any,
    progress: Progress,
    desc: str,
    name: str,
    fn: Any,
    args: list[tuple[Any, ...]],
) -> list[Any]:
    """``[fn(*a) for a in args]`` under one progress bar counting the finished tasks: in
    order here, or as tasks on ``client`` (``ctabs.app.distributed.map_tasks``). ``fn`` is
    pure, so both give the same results."""
    with progress.bar(desc, total=len(args), unit="task") as bar:
        if client is not None:
            from ctabs.app.distributed import map_tasks

            return map_tasks(client, fn, args, bar, name)
        out = []
        for a in args:
            out.append(fn(*a))
            bar.update(1)
            _interrupt.check()
        return out


# --------------------------------------------------------------------------- the run


def _certify(
    model: Model, classes: list[_Class], modes: list[str], progress: Progress, client: Any = None
) -> tuple[Any, dict[str, Any], dict[str, str], dict[str, float]]:
    """Certificates per class and mode (tasks on ``client`` when given), network
    composition per mode (here: one small SDP/LP)."""
    timings: dict[str, float] = {}
    nets: dict[str, Any] = {}
    net_errors: dict[str, str] = {}
    subsystems: list[Any] = [None] * model.N
    for c in classes:
        sm = c.model
        c.subsystem = AffineSubsystem(sm.A, sm.B, sm.C1, sm.C2, sm.D, sm.G, sm.b)
        for i in c.members:
            subsystems[i] = c.subsystem
        c.grid = _make_grid(sm)
        c.delta_grid = float(c.grid.delta)
        c.delta, c.delta_reason = _effective_delta(c, model)
    network = Network(subsystems, model.M)
    for mode in modes:
        t0 = time.perf_counter()
        with progress.bar(f"certificates ({mode})", total=len(classes), unit="class") as bar:
            if client is not None:
                from ctabs.app.distributed import map_tasks

                got = map_tasks(
                    client,
                    _synthesize,
                    [(c, model, mode) for c in classes],
                    bar,
                    f"certificate-{mode}",
                    errors=CtabsError,
                )
            for k, c in enumerate(classes):
                try:
                    if client is None:
                        c.certificates[mode] = _synthesize(c, model, mode)
                    elif isinstance(got[k], CtabsError):
                        raise got[k]
                    else:
                        c.certificates[mode] = got[k]
                except CtabsError as exc:
                    if mode == modes[0]:
                        raise
                    c.cert_errors[mode] = f"{type(exc).__name__}: {exc}"
                if client is None:
                    bar.update(1)
        if all(mode in c.certificates for c in classes):
            certs: list[Any] = [None] * model.N
            for c in classes:
                for i in c.members:
                    certs[i] = c.certificates[mode]
            mu = model.mu
            if mu is None and model.M.shape[1] == 0:
                # no internal signals: the joint SDP's optimum is μ_i = 1/c_i (its
                # normalization min μ_i c_i ≥ 1 with nothing else to trade off)
                mu = np.array([1.0 / cert.alpha_gain for cert in certs])
            try:
                nets[mode] = compose(network, certs, mu=mu)
            except CtabsError as exc:
                if mode == modes[0]:
                    raise
                net_errors[mode] = f"{type(exc).__name__}: {exc}"
        timings[f"certificates_{mode}"] = time.perf_counter() - t0
    return network, nets, net_errors, timings


def _V0(model: Model, classes: list[_Class], netcert: Any, mode: str, x_hat0: list[Any]) -> float:
    mu = np.asarray(getattr(netcert, "mu", np.ones(model.N)), dtype=float).reshape(-1)
    if mu.size == 1:
        mu = np.full(model.N, float(mu[0]))
    v = 0.0
    for c in classes:
        cert = c.certificates[mode]
        x0 = np.stack([model.subsystems[i].x0 for i in c.members])
        xh = np.stack([x_hat0[i] for i in c.members])
        v += float(np.dot(mu[c.members], np.asarray(cert.storage(x0, xh), dtype=float)))
    return v


def _noise_kw(ab: Any) -> dict[str, Any]:
    """``build_mdp``'s noise argument for the abstraction options: ``R_tilde`` when R̃R̃ᵀ
    is not diagonal (correlated noise), ``noise_std`` when there is noise, else none."""
    if ab.noise_std is None or not np.any(ab.noise_std > 0):
        return {}
    if ab.R_tilde is not None:
        from ctabs.abstraction.mdp import correlation_blocks

        if any(len(b) > 1 for b in correlation_blocks(ab.R_tilde @ ab.R_tilde.T)):
            return {"R_tilde": ab.R_tilde}
    return {"noise_std": ab.noise_std}


def _abstract_spec(c: _Class, eps: float, kind: str) -> tuple[Box, Box | None]:
    safe = c.model.safe.shrink(eps)
    target = c.model.target.shrink(eps) if (kind == "reach_avoid" and c.model.target) else None
    return safe, target


def _masks(c: _Class, P: np.ndarray, safe: Box, target: Box | None) -> tuple[Any, ...]:
    centers = np.asarray(c.grid.centers(), dtype=float)
    y = centers @ (c.model.C1 @ P).T
    n_states = c.grid.n_cells + 1
    safe_mask = np.zeros(n_states, dtype=bool)
    if not safe.empty:
        safe_mask[:-1] = safe.contains(y)
    tmask = None
    if target is not None:
        tmask = np.zeros(n_states, dtype=bool)
        if not target.empty:
            tmask[:-1] = target.contains(y)
    return safe_mask, tmask


#: Paths whose distance traces over time the run keeps for the figures (every path's sup
#: over time is kept for the statistics).
TRACE_PATHS = 10_000


def _check_run_args(
    model: Any,
    mode: Any,
    simulate: Any,
    paths: Any,
    seed: Any,
    quiet: Any,
    engine: Any,
    memory_limit: Any = None,
) -> None:
    """The arguments of :func:`run_model`, and the Monte Carlo's memory, checked before
    any work."""
    from ctabs import _validation as v
    from ctabs.simulation.simulate import check_monte_carlo_memory

    if not isinstance(model, Model):
        raise InvalidArgumentError(
            f"model: need a ctabs.Model (from ctabs.load_model), got {type(model).__name__}",
            "model",
        )
    if mode is not None:
        mode_of(mode)  # a bad name is refused before any work
    for name, flag in (("simulate", simulate), ("quiet", quiet)):
        if not isinstance(flag, bool | np.bool_):
            raise InvalidArgumentError(f"{name}: need True or False, got {flag!r}", name)
    if paths is not None:
        paths = v.integer(paths, "paths", minimum=1)
    v.seed(seed)
    v.choice(engine, "engine", ("auto", "sparse", "structured"))
    if memory_limit is not None:
        from ctabs.abstraction.mdp import _memory_limit

        memory_limit = _memory_limit(memory_limit)
    if simulate:
        check_monte_carlo_memory(memory_limit, **_monte_carlo_sizes(model, paths))


def _policy_store(store: Any, client: Any) -> Any:
    """The run's :class:`~ctabs.app.policy_store.PolicyStore`: in ``store`` when given, else
    (with ``client``) a temporary one; None for an in-process run without ``store``.
    With ``client`` every worker must see it."""
    from ctabs.app.policy_store import PolicyStore

    if store is None and client is None:
        return None
    if isinstance(store, PolicyStore):
        st = store
    else:
        st = PolicyStore.temporary_in() if store is None else PolicyStore(store)
    if client is not None:
        from ctabs.app.distributed import check_store

        try:
            check_store(client, st)
        except BaseException:
            st.discard()
            raise
    return st


def _monte_carlo_sizes(model: Model, paths: int | None = None) -> dict[str, int]:
    """The sizes of the model's closed-loop Monte Carlo that its memory estimate needs
    (:func:`ctabs.simulation.simulate.chunk_sizes`,
    :func:`ctabs.simulation.simulate.check_monte_carlo_memory`): the paths (the model file's
    unless given), the traced paths, the network's dimensions."""
    so = model.simulation
    subs = model.subsystems
    rep_sub = subs[min(so.representative, len(subs) - 1)]
    return {
        "trace_paths": max(so.plot_paths, TRACE_PATHS),
        "paths": so.paths if paths is None else int(paths),
        "horizon": model.spec.horizon,
        "substeps": so.substeps,
        "n_states": sum(s.n for s in subs),
        "n_noise": sum(s.G.shape[1] for s in subs),
        "n_coupling": sum(s.q2 for s in subs),
        "n_inputs": sum(s.m for s in subs),
        "n_subsystems": len(subs),
        "n_record": so.plot_paths,
        "record_dim": rep_sub.n,
    }


def _spec_monitor(spec: Any, c: _Class, eps: float) -> Any:
    """The simulation's automaton monitor of a class (None unless ``kind = "automaton"``)."""
    if spec.automaton is None:
        return None
    from ctabs.control.automaton import SpecMonitor, dfa_of

    dfa = dfa_of(spec.automaton, c.model.propositions or {})
    return SpecMonitor(dfa, float(eps))


def _solve_class(
    c: _Class,
    mode: str,
    eps: float,
    kind: str,
    T: int,
    w_set: dict[str, Any] | None,
    x_hat0_members: np.ndarray,
    engine: str,
    model_automaton: Any = None,
    store: str | None = None,
) -> dict[str, Any]:
    """One class's MDP build, value iteration and reachable ``||ν̂||`` (a pure task).

    ``store``: a policy store's directory (:class:`ctabs.app.policy_store.PolicyStore`); the
    task then writes its policy there (``class<c>.npy``, atomically) and returns its
    :class:`~ctabs.app.policy_store.PolicyRef` instead of the array.

    ``model_automaton`` (``kind = "automaton"``): the model's
    :class:`~ctabs.app.modelfile.AutomatonOptions`; the policy then depends on the automaton
    state too (T × n_states × n_q).

    Returns only what the run needs: the policy (T × n_states, the smallest unsigned
    int holding the input indices), the values at the members' starts, their reachable
    input sups and the MDP's sizes; the kernel and the value arrays are dropped here.
    """
    ab = c.model.abstraction
    cert = c.certificates[mode]
    t1 = time.perf_counter()
    kw: dict[str, Any] = {"cutoff": ab.cutoff}
    kw.update(_noise_kw(ab))
    if ab.D_tilde is not None:
        kw["D_tilde"] = ab.D_tilde
        kw["w_points"] = w_set["points"] if w_set is not None else None
    # extra (unreachable) given points only lower the min over ŵ: check the reachable
    _check_face_ties(c, w_set["reachable"] if w_set is not None else None)
    mdp = build_mdp(c.grid, ab.inputs, **kw)
    t_build = time.perf_counter() - t1
    safe, target = _abstract_spec(c, eps, kind)
    safe_mask, target_mask = _masks(c, cert.P, safe, target)
    t1 = time.perf_counter()
    aut_info = None
    vi: Any
    if kind == "automaton":
        # product with the automaton, robust labels at ε (docs/guarantees.md)
        from ctabs.control.automaton import solve_model_class

        y = np.asarray(c.grid.centers(), dtype=float) @ (c.model.C1 @ cert.P).T
        assert c.model.propositions is not None and model_automaton is not None
        vi, values0, nu_of, aut_info = solve_model_class(
            mdp, y, model_automaton, c.model.propositions, eps, T, ab.inputs
        )
    elif kind == "safety":
        vi = safety(mdp, safe_mask, T, engine=cast(Engine, engine))
    else:
        vi = reach_avoid(mdp, target_mask, safe_mask, T, engine=cast(Engine, engine))
    t_vi = time.perf_counter() - t1
    policy = np.asarray(vi.policy)
    if aut_info is None:
        values0 = np.asarray(vi.values)[0]
    s0s = np.asarray(c.grid.index_of(x_hat0_members), dtype=np.int64)
    nu = np.zeros(len(c.members))
    t1 = time.perf_counter()
    for s0 in np.unique(s0s):
        nu[s0s == s0] = (
            reachable_input_sup(mdp, policy, ab.inputs, int(s0))
            if aut_info is None
            else nu_of(int(s0))
        )
    t_reach = time.perf_counter() - t1
    extra = {} if aut_info is None else {"automaton": aut_info}
    kept: Any = policy
    if store is not None:
        from ctabs.app.policy_store import write_policy

        kept = write_policy(store, c.index, policy)
    return {
        **extra,
        "policy": kept,
        "p_abs": values0[s0s],
        "nu_hat_sup": nu,
        "noisy": "noise_std" in kw or "R_tilde" in kw,
        "mdp": {
            "n_states": int(mdp.n_states),
            "n_choices": int(mdp.n_choices),
            "nnz": int(mdp.nnz),
            "dropped_mass": float(mdp.dropped_mass),
        },
        "engine": str(getattr(vi, "engine", engine)),
        "n_safe_states": int(safe_mask.sum()),
        "seconds_build": t_build,
        "seconds_value_iteration": t_vi,
        "seconds_reachable": t_reach,
    }


def _solve_classes(
    classes: list[_Class],
    mode: str,
    eps: float,
    kind: str,
    T: int,
    w_sets: dict[int, dict[str, Any]],
    x_hat0: list[Any],
    engine: str,
    progress: Progress,
    client: Any = None,
    automaton: Any = None,
    store: Any = None,
) -> list[dict[str, Any]]:
    """:func:`_solve_class` for every class: in order here, or as tasks on ``client``;
    with a :class:`~ctabs.app.policy_store.PolicyStore` each task writes its policy there
    and the client gets references (held by the store: a temporary one lives as long)."""
    path = None if store is None else str(store.path)
    args = [
        (
            c,
            mode,
            eps,
            kind,
            T,
            w_sets.get(c.index),
            np.stack([x_hat0[i] for i in c.members]),
            engine,
            automaton,
            path,
        )
        for c in classes
    ]
    with progress.bar("MDPs + controllers", total=len(classes), unit="class") as bar:
        if client is not None:
            from ctabs.app.distributed import check_mdp_memory, map_tasks

            n_w = {k: len(w["points"]) for k, w in w_sets.items()}
            n_q = 1 if automaton is None else len(automaton.states)
            check_mdp_memory(client, classes, T, n_w, n_q=n_q)
            out = map_tasks(client, _solve_class, args, bar, "mdp")
        else:
            out = []
            for a in args:
                out.append(_solve_class(*a))
                bar.update(1)
    if store is not None:
        store.remove_partial()  # left by a task whose worker died mid-write
        for r in out:
            r["policy"] = store.own(r["policy"])
    return out


@dataclass(frozen=True)
class Certified:
    """The certify stage's result: the network, its composed certificate per mode (and
    the modes whose composition failed), ξ̂(0) per subsystem, and per mode V(ξ(0), ξ̂(0))
    and the stacked initial error and cell widths the closeness bound takes."""

    network: Any
    nets: dict[str, Any]
    net_errors: dict[str, str]
    x_hat0: list[Any]
    V0: dict[str, float]
    err_data: dict[str, tuple[np.ndarray, np.ndarray]]
    seconds: dict[str, float]


def _certify_stage(
    model: Model, classes: list[_Class], modes: list[str], progress: Progress, client: Any = None
) -> Certified:
    """:func:`_certify` (storage certificates per class, composition per mode) and the
    initial data the bounds need."""
    network, nets, net_errors, seconds = _certify(model, classes, modes, progress, client)
    x_hat0: list[Any] = [None] * model.N
    for c in classes:
        xs = _x_hat0_batch([model.subsystems[i] for i in c.members], c.grid)
        for i, x in zip(c.members, xs, strict=True):
            x_hat0[i] = x
    V0 = {m: _V0(model, classes, nets[m], m, x_hat0) for m in nets}
    err_data = {m: _stacked_error_data(model, classes, m, x_hat0) for m in nets}
    return Certified(network, nets, net_errors, x_hat0, V0, err_data, seconds)


@dataclass(frozen=True)
class Epsilon:
    """The closeness radius ε and where it came from."""

    value: float
    source: str


def _choose_eps(
    model: Model,
    mode: str,
    classes: list[_Class],
    netcert: Any,
    V0: float,
    err: tuple[np.ndarray, np.ndarray],
    progress: Progress,
    client: Any = None,
) -> Epsilon:
    """ε: ``spec.eps``, else the smallest ε whose closeness bound (in ``mode``, for any
    policy on the input lattice) meets ``spec.closeness_target``."""
    spec = model.spec
    T = spec.horizon
    # a priori ||ν̂||∞ (every input of the lattice) for the inverse query
    nu_prior = _network_nu_hat(
        np.concatenate(
            [
                np.full(
                    len(c.members), float(np.linalg.norm(c.model.abstraction.inputs, axis=1).max())
                )
                for c in classes
            ]
        )
    )
    nu_prior_sub = np.zeros(model.N)
    for c in classes:
        nu_prior_sub[c.members] = float(np.linalg.norm(c.model.abstraction.inputs, axis=1).max())
    stated = mode_of(mode).stated_closeness
    if spec.eps is not None:
        eps = float(spec.eps)
        eps_source = "spec.eps"
    else:
        target_p = float(spec.closeness_target or 0.0)
        e0_m, eta_m = err
        cl_prior = Closeness(netcert, T, nu_prior_sub, V0, e0=e0_m, eta=eta_m)
        (e,) = _stage(
            client,
            progress,
            "smallest ε for the closeness target (inverse query)",
            "eps-target",
            _query,
            [("smallest_eps", cl_prior, target_p, *stated)],
        )
        if e is None:
            raise CtabsError(
                f"spec.closeness_target = {spec.closeness_target}: no ε reaches it "
                f"({mode} mode, ||ν̂||∞ ≤ {nu_prior:.4g})"
            )
        eps = float(e)
        eps_source = (
            f"smallest ε with closeness bound ≤ {spec.closeness_target} for any policy on "
            f"the input lattice (||ν̂||∞ ≤ {nu_prior:.4g})"
        )

    return Epsilon(eps, eps_source)


def _class_result(
    c: _Class,
    mode: str,
    r: dict[str, Any],
    w_set: dict[str, Any] | None,
    safe: Box,
    target: Box | None,
    p_abs_sub: np.ndarray,
    nu_sub: np.ndarray,
) -> ClassResult:
    """One class's numbers from its solved MDP ``r`` (:func:`_solve_class`)."""
    ab = c.model.abstraction
    g = c.grid
    return ClassResult(
        members=int(len(c.members)),
        member_indices=c.members.tolist(),
        reduced_order=ReducedOrder(**_reduced_order_info(c, c.certificates[mode])),
        grid=GridInfo(
            lower=np.asarray(g.lower).tolist(),
            upper=np.asarray(g.upper).tolist(),
            widths=np.asarray(g.widths).tolist(),
            counts=np.asarray(g.counts).tolist(),
            n_cells=int(g.n_cells),
            delta_grid=c.delta_grid,
        ),
        delta=c.delta,
        delta_reason=c.delta_reason,
        n_inputs=int(ab.inputs.shape[0]),
        input_max_norm=float(np.linalg.norm(ab.inputs, axis=1).max()),
        noise_std=None if ab.noise_std is None else ab.noise_std.tolist(),
        D_tilde=None if ab.D_tilde is None else ab.D_tilde.tolist(),
        w_hat=None
        if w_set is None
        else InternalInputs(
            n_points=int(w_set["points"].shape[0]),
            n_reachable=w_set["n_reachable"],
            source=w_set["source"],
            min=w_set["points"].min(axis=0).tolist(),
            max=w_set["points"].max(axis=0).tolist(),
        ),
        mdp=MdpSize(**r["mdp"], cutoff=ab.cutoff),
        engine=r["engine"],
        safe_abstract=safe,
        safe_abstract_empty=bool(safe.empty),
        target_abstract=target,
        n_safe_states=r["n_safe_states"],
        p_abs=sorted({float(p_abs_sub[i]) for i in c.members}),
        nu_hat_sup=sorted({float(nu_sub[i]) for i in c.members}),
        seconds_build=r["seconds_build"],
        seconds_value_iteration=r["seconds_value_iteration"],
        automaton=jsonable(r.get("automaton")),
        certificates=dict(c.certificates),
        certificate_errors=dict(c.cert_errors),
    )


@dataclass(frozen=True)
class Control:
    """The abstraction and control stage's result: per class the abstract and the
    refined controller, per subsystem its ``P_i`` and reachable ``sup ||ν̂_i||``, and
    the network's ``P_abs`` and ``||ν̂||∞``."""

    controllers: list[AbstractController]
    refined: list[Controller]
    classes: list[ClassResult]
    w_sets: dict[int, dict[str, Any]]
    p_abs_sub: np.ndarray
    nu_sub: np.ndarray
    p_abs: float
    p_abs_rule: str
    nu_hat: float
    coupled_abs: bool
    seconds: dict[str, float]


def _abstract_and_control(
    model: Model,
    mode: str,
    classes: list[_Class],
    eps: float,
    x_hat0: list[Any],
    engine: str,
    progress: Progress,
    client: Any = None,
    store: Any = None,
) -> Control:
    """Each class's finite MDP, its controller (value iteration) and the reachable
    ``||ν̂||`` (tasks on ``client`` when given; policies in ``store`` when given), and
    each class's :class:`ClassResult`."""
    spec = model.spec
    T = spec.horizon
    # finite MDPs and controllers, one per class
    t0 = time.perf_counter()
    w_sets = _internal_inputs(model, classes, mode)
    seconds = {"internal_inputs": time.perf_counter() - t0}
    controllers: list[AbstractController] = []
    refined: list[Controller] = []
    results: list[ClassResult] = []
    p_abs_sub = np.zeros(model.N)
    nu_sub = np.zeros(model.N)
    solved = _solve_classes(
        classes,
        mode,
        eps,
        spec.kind,
        T,
        w_sets,
        x_hat0,
        engine,
        progress,
        client,
        automaton=spec.automaton,
        store=store,
    )
    for c, r in zip(classes, solved, strict=True):
        ab = c.model.abstraction
        cert = c.certificates[mode]
        kw = {"noise_std": ab.noise_std} if r["noisy"] else {}
        t_build, t_vi = r["seconds_build"], r["seconds_value_iteration"]
        safe, target = _abstract_spec(c, eps, spec.kind)
        policy = r["policy"]
        p_abs_sub[c.members] = r["p_abs"]
        nu_sub[c.members] = r["nu_hat_sup"]
        controllers.append(
            AbstractController(
                grid=c.grid,
                inputs=ab.inputs,
                policy=policy,
                noise_std=ab.noise_std if kw.get("noise_std") is not None else None,
                R_tilde=_noise_kw(ab).get("R_tilde"),
                D_tilde=ab.D_tilde,
            )
        )
        _log.debug(
            "class %d: MDP %d states, %d choices, %d nonzeros (build %.3g s); "
            "%s value iteration %.3g s",
            c.index,
            r["mdp"]["n_states"],
            r["mdp"]["n_choices"],
            r["mdp"]["nnz"],
            t_build,
            r["engine"],
            t_vi,
        )
        refined.append(
            Controller(
                abstract=controllers[-1],
                interface=Interface(K=cert.K, P=cert.P, Q=cert.Q, H=cert.H, F=cert.F),
                members=c.members.copy(),
                tau=float(model.tau),
                info={
                    "model": model.name,
                    "class": c.index,
                    "mode": mode,
                    "spec": spec.kind,
                    "eps": float(eps),
                },
            )
        )
        results.append(
            _class_result(c, mode, r, w_sets.get(c.index), safe, target, p_abs_sub, nu_sub)
        )
    seconds["mdp_and_controllers"] = time.perf_counter() - t0

    coupled_abs = any(c.model.abstraction.D_tilde is not None for c in classes)
    if coupled_abs:
        p_abs = max(0.0, 1.0 - float(np.sum(1.0 - p_abs_sub)))
        p_abs_rule = (
            "union bound 1 − Σ(1 − P_i) (D̃ ≠ 0: the abstractions interact through ŵ; "
            "each P_i holds against every value ŵ_i can take over the neighbours' cell "
            "centres, all of which the MDP's internal inputs cover)"
        )
    else:
        p_abs = float(np.prod(p_abs_sub))
        p_abs_rule = "product of the subsystems' probabilities (D̃ = 0: they decouple)"
    nu_hat = _network_nu_hat(nu_sub)
    return Control(
        controllers=controllers,
        refined=refined,
        classes=results,
        w_sets=w_sets,
        p_abs_sub=p_abs_sub,
        nu_sub=nu_sub,
        p_abs=p_abs,
        p_abs_rule=p_abs_rule,
        nu_hat=nu_hat,
        coupled_abs=coupled_abs,
        seconds=seconds,
    )


@dataclass(frozen=True)
class Bounds:
    """The bound stage's result: per mode the closeness bound of every method and the
    end-to-end guarantee (``bounds``, as in results.json), the :class:`Closeness` objects
    (for the bound-vs-ε curve), each one's ε for closeness 0.9 (``e90``) and the paper
    reference."""

    bounds: dict[str, ModeBounds]
    closeness: dict[str, Closeness]
    e90: list[Any]
    paper_reference: PaperReference | None
    seconds: dict[str, float]


def _bound(
    model: Model,
    classes: list[_Class],
    network: Any,
    nets: dict[str, Any],
    V0: dict[str, float],
    err_data: dict[str, tuple[np.ndarray, np.ndarray]],
    eps: float,
    ctl: Control,
    simulate: bool,
    progress: Progress,
    client: Any = None,
) -> Bounds:
    """Closeness (``Thm_1a``) and end-to-end bounds in every mode, the sound error budget
    and, when a larger κ̃ would help a vacuous sound bound, the κ̃ it needs."""
    T = model.spec.horizon
    p_abs, nu_sub, nu_hat = ctl.p_abs, ctl.nu_sub, ctl.nu_hat
    # closeness and end-to-end, both modes; every sound method, the smallest stated. The
    # queries (bounds at ε, the inverse queries for ε, the error budget) are pure tasks.
    t1 = time.perf_counter()
    closeness: dict[str, Closeness] = {}
    for m, nc in nets.items():
        e0_m, eta_m = err_data[m]
        closeness[m] = Closeness(nc, T, nu_sub, V0[m], e0=e0_m, eta=eta_m)
    if "paper" in nets and model.paper_nu_hat_sup is not None:
        closeness["paper_reference"] = Closeness(
            nets["paper"], T, model.paper_nu_hat_sup, V0["paper"]
        )
    tables = {
        m: SOUND_METHODS if mode_of(m).exact_law else (("kushner", "kushner", "2"),) for m in nets
    }
    queries: list[tuple[Any, ...]] = [
        ("entry", closeness[m], me, no, eps, p_abs) for m in nets for _, me, no in tables[m]
    ]
    if "sound" in nets:
        queries.append(("budget", closeness["sound"]))
    if simulate:
        # where the bound-vs-ε curve ends: past every closeness' ε for 0.9
        queries += [("smallest_eps", cl, 0.1, "best", "2") for cl in closeness.values()]
    answers = iter(
        _stage(client, progress, "closeness bounds, smallest ε", "closeness", _query, queries)
    )
    bounds: dict[str, ModeBounds] = {}
    for m, nc in nets.items():
        table = tables[m]
        got = {nm: next(answers) for nm, _, _ in table}
        methods = {nm: e for nm, (e, _) in got.items()}
        ok = {k: v for k, v in methods.items() if "closeness_bound" in v}
        best = min(ok, key=lambda k: ok[k]["closeness_bound"])
        pc = ok[best]["closeness_bound"]
        bounds[m] = ModeBounds(
            mode=m,
            network=nc,
            V0=V0[m],
            psi_hat=float(nc.rho_gain * nu_hat + nc.psi),
            closeness_method=best,
            closeness_norm="inf",
            closeness_bound=pc,
            closeness_probability_lower=1.0 - pc,
            end_to_end_lower=max(0.0, p_abs - pc),
            vacuous=bool(p_abs - pc <= 0.0),
            eps_for_closeness_09=ok[best]["eps_for_closeness_0.9"],
            eps_for_nonvacuous_closeness=got[best][1],
            methods={k: MethodBound.of(jsonable(e)) for k, e in methods.items()},
        )
    budget = None
    if "sound" in nets:
        sbq = next(answers)
        vacuous = bounds["sound"].vacuous
        if "budget" in sbq:
            advice, gain_helps = _advice(sbq["budget"], eps) if vacuous else ([], False)
            terms = BudgetTerms.of(jsonable(sbq["budget"]))
            budget = ErrorBudget(terms, None, advice, gain_helps, sbq.get("kappa_d"))
        else:
            budget = ErrorBudget(None, sbq["budget_error"], [], None, sbq.get("kappa_d"))
        budget = replace(budget, kappa_d_error=sbq.get("kappa_d_error"))
    e90 = [e for e in answers]
    seconds = {"closeness": time.perf_counter() - t1}
    if budget is not None and bounds["sound"].vacuous and budget.larger_kappa_tilde_helps:
        t1 = time.perf_counter()
        e0_s, eta_s = err_data["sound"]
        args = (model, classes, network, eps, T, nu_sub, V0["sound"], 0.9, e0_s, eta_s)
        (kt,) = _stage(
            client,
            progress,
            "κ̃ a sound 0.9 closeness needs (inverse query)",
            "kappa-tilde",
            _kappa_tilde_needed,
            [args],
        )
        budget = replace(budget, kappa_tilde_for_closeness_09=kt, kappa_tilde_queried=True)
        seconds["kappa_tilde_query"] = time.perf_counter() - t1
    if budget is not None:
        bounds["sound"] = replace(bounds["sound"], budget=budget)
    paper_ref = None
    if "paper_reference" in closeness and model.paper_nu_hat_sup is not None:
        nc = nets["paper"]
        pc = closeness["paper_reference"].bound(eps, "kushner", "2")
        paper_ref = PaperReference(
            nu_hat_sup=model.paper_nu_hat_sup,
            psi_hat=float(nc.rho_gain * model.paper_nu_hat_sup + nc.psi),
            closeness_bound=pc,
            closeness_probability_lower=1.0 - pc,
            note="paper mode with the ||ν̂||∞ given in [paper] (not a guarantee)",
        )

    return Bounds(bounds, closeness, e90, paper_ref, seconds)


@dataclass(frozen=True)
class Simulated:
    """The simulation check's result: the closed-loop Monte Carlo, the bound-vs-ε curve
    and the Monte Carlo summary against the bounds."""

    simulation: SimulationResult
    curve: dict[str, Any]
    monte_carlo: MonteCarlo
    seconds: dict[str, float]


def _check_by_simulation(
    model: Model,
    mode: str,
    classes: list[_Class],
    eps: float,
    x_hat0: list[Any],
    ctl: Control,
    bd: Bounds,
    paths: int | None,
    seed: int | None,
    memory_limit: int | None,
    progress: Progress,
    client: Any = None,
) -> Simulated:
    """The refined controllers in closed loop (Monte Carlo with Clopper–Pearson
    intervals) against the bounds, and the bound-vs-ε curve."""
    spec = model.spec
    T = spec.horizon
    controllers, bounds, closeness, e90 = ctl.controllers, bd.bounds, bd.closeness, bd.e90
    p_abs = ctl.p_abs
    t0 = time.perf_counter()
    groups = []
    for c, ctrl in zip(classes, controllers, strict=True):
        cert = c.certificates[mode]
        itf = Interface(K=cert.K, P=cert.P, Q=cert.Q, H=cert.H, F=cert.F)
        safe, target = _abstract_spec(c, eps, spec.kind)
        groups.append(
            GroupSpec(
                subsystem=c.subsystem,
                interface=itf,
                controller=ctrl,
                members=c.members,
                safe=c.model.safe.as_tuple(),
                X=c.model.X.as_tuple(),
                safe_abs=safe.as_tuple(),
                target=None if c.model.target is None else c.model.target.as_tuple(),
                target_abs=None if target is None else target.as_tuple(),
                monitor=_spec_monitor(spec, c, eps),
            )
        )
    so = model.simulation
    n_paths = paths if paths is not None else so.paths
    mc_limit = memory_limit
    min_chunks = 1
    if client is not None:
        from ctabs.app.distributed import (
            automaton_states,
            policy_row_bytes,
            worker_budget,
            worker_threads,
        )

        # the policies are in the store: a chunk maps one class's row of one step at a
        # time (as check_plan counts)
        held = policy_row_bytes(classes, automaton_states(model))
        mc_limit = worker_budget(client, memory_limit) - held
        # a chunk for every worker thread (blocks of paths carry the seeds, so the
        # chunking changes no number)
        min_chunks = worker_threads(client)
    plan = plan_monte_carlo(
        groups,
        model.M,
        [s.x0 for s in model.subsystems],
        x_hat0,
        tau=model.tau,
        horizon=T,
        paths=n_paths,
        seed=so.seed if seed is None else seed,
        substeps=so.substeps,
        kind=spec.kind,
        n_record=so.plot_paths,
        representative=so.representative,
        trace_paths=max(so.plot_paths, TRACE_PATHS),
        memory_limit=mc_limit,
        min_chunks=min_chunks,
    )
    if client is None:
        with progress.bar("closed-loop Monte Carlo", total=T * plan.n_chunks, unit="step") as bar:
            sim = run_monte_carlo(plan, progress=bar.update)
    else:
        from ctabs.app.distributed import monte_carlo

        with progress.bar("closed-loop Monte Carlo", total=plan.n_chunks, unit="chunk") as bar:
            sim = monte_carlo(client, plan, bar)
    sim.seconds = time.perf_counter() - t0
    seconds = {"simulation": time.perf_counter() - t0}
    t1 = time.perf_counter()
    curve = _bound_curve(closeness, sim, eps, e90, client, progress)
    seconds["bound_curve"] = time.perf_counter() - t1
    mc = _mc_summary(sim, eps, bounds, p_abs, curve_checks(curve))
    return Simulated(sim, curve, mc, seconds)


def _guarantee(
    model: Model, mode: str, classes: list[_Class], chosen: Epsilon, ctl: Control, bd: Bounds
) -> Guarantee:
    """The end-to-end lower bound in ``mode`` with the rules
    that combine it and the assumptions it carries (docs/guarantees.md)."""
    spec = model.spec
    T = spec.horizon
    eps, eps_source, bounds = chosen.value, chosen.source, bd.bounds
    p_abs, p_abs_rule, nu_hat, coupled_abs = ctl.p_abs, ctl.p_abs_rule, ctl.nu_hat, ctl.coupled_abs
    assumptions = (
        f"{mode} mode; at the sampling instants kτ (τ = {model.tau:g}, k = 0..{T}) only; "
        "for trajectories that stay in the compact sets X (concrete) and X̂ (abstract)"
        + (" and Ŵ" if coupled_abs else "")
        + "; the refined controller is the interface Eq_405a with the certificate's K, P, Q, "
        "H, F and the synthesized abstract policies"
    )
    reduced = [c for c in classes if c.certificates[mode].n_hat < c.model.n]
    if reduced:
        assumptions += (
            "; reduced-order abstractions (P is n × n̂, n̂ < n) in "
            + ", ".join(
                f"class {c.index} (n̂ = {c.certificates[mode].n_hat} of n = {c.model.n})"
                for c in reduced
            )
            + ": the abstracted-away directions are part of the error ξ − Pξ̂ that the "
            "closeness bound covers"
        )
    assumptions = mode_of(mode).guarantee_words + assumptions
    b = bounds[mode]
    automaton_rule = automaton_labels = None
    if spec.automaton is not None:
        assumptions += (
            f"; automaton labels robust at ε = {eps:g} (∞-norm) and read at the sampling "
            "instants; the network's specification is the conjunction of the subsystems' "
            "automata"
        )
        automaton_rule = (
            "P(network accepted) ≥ Π_i P_i − P_close: each P_i is the worst case over "
            "the valuations the robust labels at ε allow (∞-norm; the sink UNKNOWN), "
            "the policy runs on the automaton state of the concrete outputs, which on "
            "the closeness event is one the labels allow; the product over subsystems "
            "is exact for D̃ = 0, where the abstractions decouple"
        )
        automaton_labels = "robust, ∞-norm, at ε"
    return Guarantee(
        mode=mode,
        eps=eps,
        eps_source=eps_source,
        horizon=T,
        kind=spec.kind,
        p_abs=p_abs,
        p_abs_rule=p_abs_rule,
        closeness_bound=b.closeness_bound,
        closeness_method=b.closeness_method,
        closeness_norm=b.closeness_norm,
        end_to_end_lower=b.end_to_end_lower,
        vacuous=b.vacuous,
        nu_hat_sup=nu_hat,
        nu_hat_sup_rule="sqrt(Σ_i (max ||ν̂_i|| over the states reachable under the policy)²)",
        assumptions=assumptions,
        automaton_rule=automaton_rule,
        automaton_labels=automaton_labels,
    )


@_interrupt.guarded
def run_model(
    model: Model,
    *,
    mode: str | None = None,
    simulate: bool = True,
    paths: int | None = None,
    seed: int | None = None,
    quiet: bool = True,
    engine: str = "auto",
    client: Any = None,
    memory_limit: int | None = None,
    store: Any = None,
) -> RunResult:
    """Run the whole pipeline on a model (see the module docstring).

    Parameters
    ----------
    model : Model
        From :func:`ctabs.load_model`.
    mode : {"sound", "paper"}, optional
        Which constants drive the guarantee; default the model's ``options.mode``. The
        other mode is computed too and reported beside it.
    simulate : bool
        Run the closed-loop Monte Carlo check.
    paths, seed : int, optional
        Override ``simulation.paths`` / ``simulation.seed``.
    quiet : bool
        No progress bars.
    engine : str
        Value-iteration engine (``"auto"``, ``"sparse"``, ``"structured"``).
    client : dask.distributed.Client, optional
        Run the independent tasks (certificates, each class's MDP and controller, the
        Monte Carlo chunks, the closeness queries and the bound-vs-ε curves) on this Dask
        cluster (docs/distributed.md). The numbers are
        identical to the in-process run; a plan whose tasks do not fit the workers'
        memory is refused before anything runs.
    memory_limit : int, optional
        Bytes the Monte Carlo may hold at once (default 80 % of the machine's memory;
        with ``client``, also at most a worker's limit per thread): sets its chunk size,
        which changes no number.
    store : path-like or ctabs.app.policy_store.PolicyStore, optional
        A directory for the per-class policies (docs/distributed.md, "What is kept
        where"): each class's MDP task writes its policy to a fresh ``run-<id>/``
        subdirectory of it, kept after the run, and the controllers map these files
        read-only. With ``client`` and no ``store``, a temporary directory, removed once
        the run's controllers are gone; with ``client`` every worker must see the store
        (checked before the first task). In-process without it the policies stay in
        memory. The numbers are the same either way.

    Returns
    -------
    RunResult
        ``to_dict()`` is the content of ``results.json``.

    Raises
    ------
    MemoryLimitError
        A Monte Carlo of which not even one chunk fits, or (with ``client``) a task
        whose estimate exceeds a worker's memory.
    InvalidArgumentError
        Naming ``store``: it cannot be created, or a worker cannot see it.
    """
    _check_run_args(model, mode, simulate, paths, seed, quiet, engine, memory_limit)
    if client is not None:
        from ctabs.app.distributed import check_plan

        check_plan(client, model, paths=paths, simulate=simulate, memory_limit=memory_limit)
    pstore = _policy_store(store, client)
    try:
        progress = Progress(quiet)
        t_all = time.perf_counter()
        mode = mode or model.mode
        other = mode_of(mode).other.name
        classes = _classes(model)
        timings: dict[str, float] = {}

        cd = _certify_stage(model, classes, [mode, other], progress, client)
        timings.update(cd.seconds)
        network, nets, net_errors, x_hat0 = cd.network, cd.nets, cd.net_errors, cd.x_hat0
        V0, err_data = cd.V0, cd.err_data
        netcert = nets[mode]
        chosen = _choose_eps(
            model, mode, classes, netcert, V0[mode], err_data[mode], progress, client
        )
        eps = chosen.value

        ctl = _abstract_and_control(
            model, mode, classes, eps, x_hat0, engine, progress, client, store=pstore
        )
        timings.update(ctl.seconds)

        bd = _bound(
            model, classes, network, nets, V0, err_data, eps, ctl, simulate, progress, client
        )
        timings.update(bd.seconds)

        guarantee = _guarantee(model, mode, classes, chosen, ctl, bd)

        sim = None
        curve = None
        mc = None
        if simulate:
            checked = _check_by_simulation(
                model,
                mode,
                classes,
                eps,
                x_hat0,
                ctl,
                bd,
                paths,
                seed,
                memory_limit,
                progress,
                client,
            )
            sim, curve, mc = checked.simulation, checked.curve, checked.monte_carlo
            timings.update(checked.seconds)
        timings["total"] = time.perf_counter() - t_all
        return RunResult(
            model=_model_summary(model, classes),
            mode=mode,
            classes=ctl.classes,
            network_errors=net_errors,
            bounds=bd.bounds,
            paper_reference=bd.paper_reference,
            guarantee=guarantee,
            monte_carlo=mc,
            timings=timings,
            provenance=provenance(
                model, None if not simulate else (model.simulation.seed if seed is None else seed)
            ),
            simulation=sim,
            bound_curve=curve,
            controllers=ctl.refined,
        )
    except BaseException:
        # a failed or interrupted run keeps no half-written store (a kept store's
        # run-<id>/ directory included): its controllers were never returned
        if pstore is not None:
            pstore.discard()
        raise


def _model_summary(model: Model, classes: list[_Class]) -> ModelSummary:
    """results.json's ``model``: what the run read."""
    spec = model.spec
    aut = spec.automaton
    return ModelSummary(
        name=model.name,
        path=model.path,
        description=model.description,
        N=model.N,
        classes=len(classes),
        coupling=model.coupling_kind,
        coupling_nnz=int(model.M.nnz),
        tau=model.tau,
        spec={
            "kind": spec.kind,
            "horizon": spec.horizon,
            "eps": spec.eps,
            "closeness_target": spec.closeness_target,
            "safe": classes[0].model.safe.to_dict(),
            "target": None
            if classes[0].model.target is None
            else classes[0].model.target.to_dict(),
            **(
                {}
                if aut is None
                else {
                    "automaton": {
                        "states": aut.states,
                        "initial": aut.initial,
                        "accepting": aut.accepting,
                        "transitions": [
                            {"from": a, "guard": g_, "to": b_} for a, g_, b_ in aut.transitions
                        ],
                    }
                }
            ),
        },
    )


def provenance(model: Model, seed: int | None) -> dict[str, Any]:
    """What produced a result: versions, platform, the seed and the model file's hash."""
    import hashlib
    import importlib.metadata as md
    import platform
    import sys

    def version(dist: str) -> str | None:
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            return None

    sha = None
    try:
        p = Path(model.path)
        if p.is_file():
            sha = hashlib.sha256(p.read_bytes()).hexdigest()
    except (OSError, ValueError):
        pass
    return {
        "ctabs": __version__,
        "python": sys.version.split()[0],
        "dependencies": {
            d: version(d) for d in ("numpy", "scipy", "cvxpy", "clarabel", "matplotlib")
        },
        "platform": platform.platform(),
        "machine": platform.machine(),
        "seed": seed,
        "model_file": model.path,
        "model_sha256": sha,
    }


def _mc_summary(
    sim: SimulationResult,
    eps: float,
    bounds: dict[str, ModeBounds],
    p_abs: float,
    checks_of_curve: dict[str, Any],
) -> MonteCarlo:
    """The Monte Carlo frequencies with their intervals, and whether each bound lies below
    the upper end of its interval."""
    n = sim.paths
    k_close = sim.close_count_inf(eps)
    k_close2 = sim.close_count(eps)
    k_safe = int(sim.concrete_ok.sum())

    def est(k: int) -> Estimate:
        lo, hi = clopper_pearson(k, n, CONFIDENCE)
        return Estimate(successes=k, paths=n, estimate=k / n, ci95=(lo, hi))

    checks = {}
    for m, b in bounds.items():
        checks[m] = {
            "closeness_lower_le_mc_upper": bool(
                b.closeness_probability_lower <= clopper_pearson(k_close, n)[1]
            ),
            "end_to_end_lower_le_mc_upper": bool(
                b.end_to_end_lower <= clopper_pearson(k_safe, n)[1]
            ),
        }
        for name, e in b.methods.items():
            if e.closeness_probability_lower is not None:
                k = k_close if e.norm == "inf" else k_close2
                checks[m][f"{name}_lower_le_mc_upper"] = bool(
                    e.closeness_probability_lower <= clopper_pearson(k, n)[1]
                )
    sup = sim.sup("2")
    return MonteCarlo(
        paths=n,
        seed=sim.seed,
        substeps=sim.substeps,
        method=sim.method,
        closeness=est(k_close),
        closeness_norm="inf",
        closeness_2=est(k_close2),
        concrete_spec=est(k_safe),
        concrete_spec_continuous=est(int(sim.concrete_ok_continuous.sum())),
        abstract_spec=est(int(sim.abstract_ok.sum())),
        abstract_spec_formal=p_abs,
        abstract_left_X_hat=est(int(sim.abstract_sink.sum())),
        stayed_in_X=est(int(sim.in_X.sum())),
        distance_sup=DistanceSup(
            mean=float(sup.mean()),
            max=float(sup.max()),
            median=float(np.quantile(sup, 0.5)),
            q90=float(np.quantile(sup, 0.9)),
            q99=float(np.quantile(sup, 0.99)),
        ),
        inputs=[InputStats.of(x) for x in sim.nu_stats],
        inputs_warning=(
            "the paper bounds no input set: these are the concrete inputs ν(t) the interface "
            "Eq_405a needed (large κ̃ means a large gain K)"
        ),
        bound_checks=checks,
        curve_checks={k: CurveCheck.of(v) for k, v in checks_of_curve.items()},
        seconds=float(sim.seconds),
    )


def _bound_curve(
    closeness: dict[str, Closeness],
    sim: SimulationResult,
    eps: float,
    e90: list[float | None] | None = None,
    client: Any = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Every bound against ε next to the Monte Carlo estimates of both norms.

    Keys: ``sound`` (the smallest sound 2-norm bound), ``sound_inf`` (the smallest sound
    ∞-norm bound, the stated one), ``paper`` and ``paper_reference`` (Kushner with the
    paper's constants, 2-norm), ``methods`` (each sound method), ``mc*`` (2-norm) and
    ``mc_inf*`` (∞-norm) with pointwise 95 % Clopper–Pearson intervals, and
    ``mc*_lo_simultaneous`` (the lower ends simultaneous over the grid that
    :func:`curve_checks` uses). ``e90`` is each closeness' smallest ε for a bound of 0.1
    (best method, 2-norm), in the order of ``closeness``. Each curve and each set of
    intervals is one task on ``client`` when given.
    """
    sup2 = sim.sup("2")
    supi = sim.sup("inf")
    hi = max(2.5 * eps, float(np.quantile(sup2, 0.999)) * 1.2)
    if e90 is None:
        e90 = [_smallest_eps(cl, 0.1, "best", "2") for cl in closeness.values()]
    for e in e90:
        if e is not None and e < 50 * eps:
            hi = max(hi, 1.3 * e)
    lo = min(eps, max(float(supi.min()), 1e-12)) / 3
    grid = np.geomspace(lo, hi, 240)
    out: dict[str, Any] = {"eps": grid, "eps_chosen": eps}
    curves: list[tuple[str, str, str, str]] = []
    if "sound" in closeness:
        curves += [("sound", name, me, no) for name, me, no in SOUND_METHODS]
    curves += [(k, k, "kushner", "2") for k in ("paper", "paper_reference") if k in closeness]
    queries: list[tuple[Any, ...]] = [
        ("curve", closeness[k], me, no, grid) for k, _, me, no in curves
    ]
    conf = _simultaneous_confidence(grid.size)
    far = {}
    for key, sup in (("mc", sup2), ("mc_inf", supi)):
        far[key] = np.array([int(np.sum(sup >= e)) for e in grid])
        queries += [("clopper_pearson", far[key], sim.paths, c) for c in (CONFIDENCE, conf)]
    answers = iter(
        _stage(client, progress or Progress(True), "bound-vs-ε curve", "curve", _query, queries)
    )
    methods = {}
    for k, name, _, _ in curves:
        values = next(answers)
        if values is None:
            continue
        if k == "sound":
            methods[name] = values
        else:
            out[k] = values
    if "sound" in closeness:
        out["methods"] = methods
        two = [v for k, v in methods.items() if k != "gaussian_inf"]
        if two:
            out["sound"] = np.minimum.reduce(two)
            out["sound_inf"] = np.minimum.reduce(list(methods.values()))
    if "paper_reference" in closeness:
        out["paper_reference_nu"] = closeness["paper_reference"].nu_net
    for key in ("mc", "mc_inf"):
        ci, ci_sim = next(answers), next(answers)
        out[key] = far[key] / sim.paths
        out[f"{key}_lo"] = ci[:, 0]
        out[f"{key}_hi"] = ci[:, 1]
        out[f"{key}_count"] = far[key]
        out[f"{key}_lo_simultaneous"] = ci_sim[:, 0]
    out["paths"] = sim.paths
    return out


def _simultaneous_confidence(n_eps: int) -> float:
    """Per-ε confidence of intervals simultaneous at 95 % over ``n_eps`` values of ε
    (Bonferroni)."""
    return 1.0 - 0.05 / max(n_eps, 1)


def curve_checks(curve: dict[str, Any]) -> dict[str, Any]:
    """Where along the bound-vs-ε curve the Monte Carlo data contradicts an upper bound.

    Each curve is an upper bound on ``P(sup_k ||ζ(kτ) − ζ̂(k)|| ≥ ε)`` in its norm; it is
    contradicted at ε when it lies below the lower end of the 95 % Clopper–Pearson
    interval of that probability, simultaneous over the ε grid (Bonferroni): a sound
    bound is contradicted somewhere with at most 5 % chance, however tight it is. The
    paper-mode bounds are, wherever its errors bite (docs/soundness.md).
    """
    eps = np.asarray(curve["eps"], dtype=float)
    n = int(curve["paths"])
    conf = _simultaneous_confidence(eps.size)
    lows = {}
    for key in ("mc", "mc_inf"):
        if f"{key}_lo_simultaneous" in curve:
            lows[key] = np.asarray(curve[f"{key}_lo_simultaneous"], dtype=float)
        elif f"{key}_count" in curve:
            lows[key] = np.array(
                [clopper_pearson(int(k), n, conf)[0] for k in curve[f"{key}_count"]]
            )
    named: list[tuple[str, Any, str]] = [
        (k, curve[k], "mc_inf" if k == "sound_inf" else "mc")
        for k in ("sound", "sound_inf", "paper", "paper_reference")
        if k in curve
    ]
    for k, v in (curve.get("methods") or {}).items():
        named.append((k, v, "mc_inf" if k == "gaussian_inf" else "mc"))
    out: dict[str, Any] = {}
    for name, values, mc in named:
        bound = np.asarray(values, dtype=float)
        lo = lows[mc]
        bad = bound < lo - 1e-12
        ranges: list[list[float]] = []
        idx = np.nonzero(bad)[0]
        if idx.size:
            splits = np.nonzero(np.diff(idx) > 1)[0] + 1
            for run_ in np.split(idx, splits):
                ranges.append([float(eps[run_[0]]), float(eps[run_[-1]])])
        pick = idx[np.linspace(0, idx.size - 1, min(6, idx.size)).round().astype(int)]
        out[name] = {
            "norm": "inf" if mc == "mc_inf" else "2",
            "contradicted": bool(idx.size),
            "n_contradicted": int(idx.size),
            "n_eps": int(eps.size),
            "confidence_simultaneous": conf,
            "eps_ranges": ranges,
            "largest_shortfall": float((lo - bound)[idx].max()) if idx.size else 0.0,
            "examples": [
                {
                    "eps": float(eps[k]),
                    "bound": float(bound[k]),
                    "mc_estimate": float(curve[mc][k]),
                    "mc_ci_simultaneous": [float(lo[k]), float(curve[f"{mc}_hi"][k])],
                }
                for k in pick
            ],
        }
    if "paper_reference" in out:
        out["paper_reference"]["nu_hat_sup"] = curve.get("paper_reference_nu")
    return out


@_interrupt.guarded
def run(
    path_or_model: str | Path | Model,
    *,
    out: str | Path | None = None,
    mode: str | None = None,
    quiet: bool = True,
    **kw: Any,
) -> RunResult:
    """Load a model file (or take a Model), run the pipeline, optionally write ``out``.

    With ``out``, ``results.json``, ``report.md`` and the figures are written into a
    temporary directory next to ``out`` and renamed into place at the end, so ``out``
    never holds a half-written result.
    """
    if not isinstance(path_or_model, str | Path | Model):
        raise InvalidArgumentError(
            "path_or_model: need a model file path or a ctabs.Model, got "
            f"{type(path_or_model).__name__}",
            "path_or_model",
        )
    model = path_or_model if isinstance(path_or_model, Model) else load_model(path_or_model)
    if out is not None:
        from ctabs.app.report import prepare_output

        # An unwritable or unsafe --out must fail now, not after the whole run.
        out = prepare_output(out)
        if kw.get("client") is not None and kw.get("store") is None:
            import os

            from ctabs.app.policy_store import PolicyStore

            # next to out: on its disk (the system's temporary directory may be in
            # memory), hidden, and removed by a later run if this process dies
            kw["store"] = PolicyStore.temporary_in(
                out.parent, prefix=f".{out.name}.tmp-{os.getpid()}-policies-"
            )
    result = run_model(model, mode=mode, quiet=quiet, **kw)
    _interrupt.check()  # a Ctrl-C the run could not see: write nothing
    if out is not None:
        from ctabs.app.report import write_outputs

        with Progress(quiet).bar("results.json, report.md, figures"):
            write_outputs(result, model, out)
    return result


@_interrupt.guarded
def check_model(model: Model, *, quiet: bool = True) -> dict[str, Any]:
    """Validate a model and compute the certificates and composition (no MDPs)."""
    classes = _classes(model)
    progress = Progress(quiet)
    _, nets, net_errors, timings = _certify(
        model, classes, [model.mode, mode_of(model.mode).other.name], progress
    )
    # the internal inputs ŵ the MDPs would range over (refusals surface here already)
    w_sets = _internal_inputs(model, classes, model.mode)
    return jsonable(
        {
            "model": model.name,
            "N": model.N,
            "classes": [
                {
                    "members": int(len(c.members)),
                    "delta": c.delta,
                    "delta_reason": c.delta_reason,
                    "certificates": {m: c.certificates[m].to_dict() for m in c.certificates},
                    "certificate_errors": c.cert_errors,
                    "w_hat": None
                    if c.index not in w_sets
                    else {
                        "n_points": int(w_sets[c.index]["points"].shape[0]),
                        "n_reachable": w_sets[c.index]["n_reachable"],
                        "source": w_sets[c.index]["source"],
                    },
                }
                for c in classes
            ],
            "network": {m: network_info(nc) for m, nc in nets.items()},
            "network_errors": net_errors,
            "timings": timings,
        }
    )


EXPORT_FORMATS = ("prism", "storm", "drn")


def export_model(
    model: Model,
    directory: str | Path,
    *,
    format: str = "prism",
    eps: float | None = None,
) -> list[str]:
    """Write each distinct subsystem's finite MDP for an established model checker.

    ``format``:

    - ``"prism"``: ``DIR/class<c>.tra, .sta, .lab`` in PRISM's explicit format
      (``prism -importtrans class0.tra -importlabels class0.lab -mdp``); ``.sta`` gives
      each state's cell multi-index and centre.
    - ``"storm"``: ``DIR/class<c>.tra, .lab`` in Storm's explicit format
      (``stormpy.build_model_from_explicit``, ``storm --explicit``).
    - ``"drn"``: ``DIR/class<c>.drn`` (``stormpy.build_model_from_drn``, ``storm
      --explicit-drn``).

    Labels: ``safe`` marks the ε-deflated safe states (ε from the spec; with a
    closeness target, the undeflated box unless ``eps`` is given), ``target`` the
    deflated target (reach-avoid), ``init`` the members' initial states.

    A class with internal inputs (D̃ ≠ 0) has max–min values that none of these
    formats expresses; its file is the worst case over ŵ of the controller ctabs
    synthesizes on it (horizon T_d, the same labels), time-unrolled
    (:meth:`FiniteMDP.unrolled_for_policy`): check it with ``Pmin`` over choices.
    """
    if format not in EXPORT_FORMATS:
        raise InvalidArgumentError(
            f"format: {format!r} is not one of {', '.join(EXPORT_FORMATS)}", "format"
        )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    if model.spec.automaton is not None:
        raise InvalidArgumentError(
            "model: exporting a model with kind = 'automaton' is not supported (the files "
            "label safe/target states); build the product with ctabs.control.automaton.product_mdp "
            "and export that",
            "model",
        )
    e = eps if eps is not None else (model.spec.eps or 0.0)
    classes = _classes(model)
    for c in classes:
        c.grid = _make_grid(c.model)
    w_sets = _internal_inputs(model, classes, model.mode)
    for c in classes:
        ab = c.model.abstraction
        kw: dict[str, Any] = {"cutoff": ab.cutoff}
        kw.update(_noise_kw(ab))
        if ab.D_tilde is not None:
            kw["D_tilde"] = ab.D_tilde
            kw["w_points"] = w_sets[c.index]["points"]
        mdp = build_mdp(c.grid, ab.inputs, **kw)
        P = c.model.certificate.P if c.model.certificate.P is not None else np.eye(c.model.n)
        safe, target = _abstract_spec(c, e, model.spec.kind)
        safe_mask, tmask = _masks(c, P, safe, target)
        init = np.zeros(mdp.n_states, dtype=bool)
        starts = _x_hat0_batch([model.subsystems[i] for i in c.members], c.grid)
        init[np.asarray(c.grid.index_of(starts), dtype=np.int64)] = True
        policy = None
        if mdp.n_internal > 1:
            T = model.spec.horizon
            if model.spec.kind == "safety":
                vi = safety(mdp, safe_mask, T)
            else:
                vi = reach_avoid(mdp, tmask, safe_mask, T)
            policy = np.asarray(vi.policy)
            _log.info(
                "class %d has internal inputs: exporting the worst case over ŵ of its "
                "synthesized controller, time-unrolled over %d steps (check with Pmin)",
                c.index,
                T,
            )
        prefix = directory / f"class{c.index}"
        lab = {"safe": safe_mask, "target": tmask, "init": init, "policy": policy}
        if format == "prism":
            files: Any = mdp.to_prism(str(prefix), **lab)
        elif format == "storm":
            files = mdp.to_storm(str(prefix), **lab)
        else:
            files = [mdp.to_drn(str(prefix) + ".drn", **lab)]
        _log.debug(
            "class %d: %d states, %d choices, %d transitions -> %s",
            c.index,
            mdp.n_states,
            mdp.n_choices,
            mdp.nnz,
            ", ".join(str(f) for f in files),
        )
        written.extend(str(f) for f in files)
    return written


def export_prism(model: Model, directory: str | Path, *, eps: float | None = None) -> list[str]:
    """``export_model(model, directory, format="prism", eps=eps)`` (the older name)."""
    return export_model(model, directory, format="prism", eps=eps)
