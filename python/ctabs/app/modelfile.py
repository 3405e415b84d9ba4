"""Model files: a network of stochastic affine subsystems described in TOML.

The file is data only (read with :mod:`tomllib`, nothing in it is executed). Every
problem is reported as a :class:`~ctabs.exceptions.ModelFileError` whose one-line message
names the file and the dotted key that is wrong, and says why. The format is documented
in docs/model-file.md.

The tables and their keys are declared once, in :mod:`ctabs.app._modelschema`; the section
builders below check what depends on several keys or on the dimensions.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from ctabs import _validation as _v
from ctabs.app import _modelschema as _s
from ctabs.boxes import Box
from ctabs.certificates.modes import MODE_NAMES
from ctabs.exceptions import ModelFileError
from ctabs.systems import _SubsystemDims

__all__ = [
    "Box",
    "AbstractionOptions",
    "CertificateOptions",
    "SpecOptions",
    "SimulationOptions",
    "SubsystemModel",
    "Model",
    "load_model",
    "parse_model",
]

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


@dataclass
class AbstractionOptions:
    """How the finite MDP of one subsystem is built (eq. ``Eq:1``)."""

    widths: np.ndarray | None
    counts: np.ndarray | None
    inputs: np.ndarray  # (n_u, n), sorted by increasing 2-norm
    noise_std: np.ndarray | None  # per axis: the marginal σ_j = √(R̃R̃ᵀ)_jj
    R_tilde: np.ndarray | None
    D_tilde: np.ndarray | None
    W_hat: Box | None
    w_points: np.ndarray | None  # user-given ŵ points (None: enumerated by the pipeline)
    cutoff: float
    key: str = "abstraction"  # the dotted key of this table, for error messages


@dataclass
class CertificateOptions:
    """Options of the storage-function synthesis (``Con_1``–``Con_3``, ``Eq_8a``)."""

    kappa_tilde: float | None = None
    k_max: float | None = None
    pi: float = 1.0
    kappa_bar: float | None = None
    M_bar: np.ndarray | None = None
    K: np.ndarray | None = None
    P: np.ndarray | None = None  # n × n̂ (resolved at load time when the file says "auto")
    F: np.ndarray | None = None
    P_auto: bool = False  # the file says P = "auto" (ctabs.certificates.storage.con2_basis)


@dataclass
class AutomatonOptions:
    """The automaton of ``kind = "automaton"`` (its propositions are per subsystem, in
    :attr:`SubsystemModel.propositions`)."""

    states: list[str]
    initial: str
    accepting: list[str]
    transitions: list[tuple[str, str, str]]  # (from, guard, to)


@dataclass
class SpecOptions:
    """The specification: safety, reach-avoid or an automaton on the external outputs ζ1."""

    kind: str
    safe: Box
    target: Box | None
    horizon: int
    eps: float | None
    closeness_target: float | None
    automaton: AutomatonOptions | None = None


@dataclass
class SimulationOptions:
    paths: int = 1000
    seed: int = 0
    substeps: int = 10
    plot_paths: int = 20
    representative: int = 0


@dataclass
class SubsystemModel(_SubsystemDims):
    """One subsystem of the network with everything needed to treat it.

    ``key`` is a canonical text of all its data: two subsystems with equal keys are
    identical and share one certificate, one MDP and one controller.
    """

    template: str
    A: np.ndarray
    B: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    D: np.ndarray
    G: np.ndarray
    b: np.ndarray
    X: Box
    X_hat: Box
    x0: np.ndarray
    x_hat0: np.ndarray | None
    abstraction: AbstractionOptions
    certificate: CertificateOptions
    safe: Box
    target: Box | None
    key: str = ""
    # the key without x0 / x_hat0: subsystems that differ only in their initial state
    # share certificate, MDP and controller.
    class_key: str = ""
    # kind = "automaton": the propositions' boxes on this subsystem's ζ1, in file order
    propositions: dict[str, Box] | None = None
    state_names: list[str] | None = None  # the template's optional `states`, for reports

    @property
    def n_hat(self) -> int:
        """The abstraction's dimension n̂ (P is n × n̂; n̂ = n unless reduced order)."""
        return self.X_hat.dim

    def __repr__(self) -> str:
        return (
            f"SubsystemModel(template={self.template!r}, n={self.n}, m={self.m}, p={self.p}, "
            f"q1={self.q1}, q2={self.q2}, x0={np.array2string(self.x0, threshold=6)})"
        )


@dataclass
class Model:
    """A parsed, validated model file."""

    path: str
    name: str
    description: str
    mode: str
    tau: float
    mu: np.ndarray | None
    subsystems: list[SubsystemModel]
    M: sp.csr_matrix
    coupling_kind: str
    spec: SpecOptions
    simulation: SimulationOptions
    paper_nu_hat_sup: float | None
    raw: dict[str, Any] = field(default_factory=dict)
    time_unit: str | None = None  # the unit of τ and t, for the figures' time axes

    def __repr__(self) -> str:
        return (
            f"Model(name={self.name!r}, path={self.path!r}, N={self.N}, "
            f"classes={len({s.class_key for s in self.subsystems})}, mode={self.mode!r}, "
            f"tau={self.tau:g}, spec={self.spec.kind!r}, horizon={self.spec.horizon}, "
            f"coupling={self.coupling_kind!r})"
        )

    @property
    def N(self) -> int:
        return len(self.subsystems)


# --------------------------------------------------------------------------- helpers


class _Ctx:
    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, key: str, why: str) -> ModelFileError:
        return ModelFileError(f"{self.path}: {key}: {why}", path=self.path, key=key)


def _box(ctx: _Ctx, value: Any, key: str, dim: int) -> Box:
    t = _s.BoxTable.read(ctx.fail, value, key)
    return _v.toml_box(ctx.fail, t.lower, t.upper, key, dim)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _canonical(obj: Any) -> str:
    def conv(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            return {"shape": list(o.shape), "data": o.ravel().tolist()}
        if isinstance(o, Box):
            return {"box": [o.lower.tolist(), o.upper.tolist()]}
        if isinstance(o, dict):
            return {k: conv(v) for k, v in sorted(o.items())}
        if isinstance(o, list | tuple):
            return [conv(v) for v in o]
        if hasattr(o, "__dataclass_fields__"):
            return {k: conv(getattr(o, k)) for k in sorted(o.__dataclass_fields__)}
        return o

    return json.dumps(conv(obj), sort_keys=True)


# --------------------------------------------------------------------------- sections


def _input_lattice(ctx: _Ctx, t: Any, key: str, n: int, widths: np.ndarray) -> np.ndarray:
    u = _s.InputsTable.read(ctx.fail, t, key)
    if u.given("points"):
        if u.given("step") or u.given("max"):
            raise ctx.fail(key, "give either points or step/max, not both")
        pts = _v.toml_array(ctx.fail, u.points, f"{key}.points")
        if pts.ndim == 1 and n == 1:
            pts = pts[:, None]
        if pts.ndim != 2 or pts.shape[1] != n or pts.shape[0] == 0:
            raise ctx.fail(f"{key}.points", f"must be a non-empty list of length-{n} points")
    else:
        if not u.given("max"):
            raise ctx.fail(f"{key}.max", "missing (the largest |input| per axis)")
        mx = _v.toml_per_axis(ctx.fail, u.max, f"{key}.max", n)
        if np.any(mx < 0):
            raise ctx.fail(f"{key}.max", "must be >= 0")
        if u.given("step"):
            st = _v.toml_per_axis(ctx.fail, u.step, f"{key}.step", n)
            if np.any(st <= 0):
                raise ctx.fail(f"{key}.step", "must be > 0")
        else:
            st = widths  # aligned with the state lattice: x + u lands on cell centres
        axes = []
        for j in range(n):
            with np.errstate(over="ignore"):
                ratio = mx[j] / st[j]
            if not ratio <= 10_000:
                raise ctx.fail(
                    f"{key}.max", f"axis {j}: {float(ratio):.4g} steps per side is too many"
                )
            k = int(np.floor(ratio + 1e-9))
            if k > 10_000:
                raise ctx.fail(f"{key}.max", f"axis {j}: {2 * k + 1} input values is too many")
            axes.append(np.arange(-k, k + 1) * st[j])
        mesh = np.meshgrid(*axes, indexing="ij")
        pts = np.stack([g.ravel() for g in mesh], axis=1)
    # smallest inputs first: the value iteration's tie rule picks the smallest index, so
    # among equally good inputs the policy uses the smallest one, which keeps ||ν̂||∞ and
    # hence the closeness bound small.
    order = np.argsort(np.linalg.norm(pts, axis=1), kind="stable")
    return np.ascontiguousarray(pts[order])


def _abstraction(
    ctx: _Ctx, t: dict[str, Any], key: str, n: int, p: int, X_hat: Box
) -> AbstractionOptions:
    a = _s.AbstractionTable.read(ctx.fail, t, key)
    widths = counts = None
    if a.given("widths") == a.given("counts"):
        raise ctx.fail(f"{key}.widths", "give exactly one of widths or counts")
    span = X_hat.upper - X_hat.lower
    if a.given("widths"):
        widths = _v.toml_per_axis(ctx.fail, a.widths, f"{key}.widths", n)
        if np.any(widths <= 0):
            raise ctx.fail(f"{key}.widths", "must be > 0")
        with np.errstate(over="ignore", invalid="ignore"):
            cnt = span / widths
        if not np.all(cnt < 2**32):
            j = int(np.flatnonzero(~(cnt < 2**32))[0])
            raise ctx.fail(
                f"{key}.widths", f"axis {j}: {float(cnt[j]):.4g} cells, more than a grid indexes"
            )
        if np.any(np.abs(cnt - np.round(cnt)) > 1e-6 * np.maximum(1, cnt)):
            raise ctx.fail(f"{key}.widths", "must divide the X_hat box evenly on every axis")
        eff_widths = widths
    else:
        c = a.counts
        c = [c] * n if isinstance(c, int) and not isinstance(c, bool) else c
        if not isinstance(c, list) or len(c) != n:
            raise ctx.fail(f"{key}.counts", f"must be a list of {n} integers")
        counts = np.array(
            [_v.toml_integer(ctx.fail, v, f"{key}.counts", 1) for v in c], dtype=np.int64
        )
        eff_widths = span / counts
        if np.any(eff_widths <= 0):
            raise ctx.fail("X_hat", "has zero width on an axis")
    inputs = _input_lattice(ctx, a.inputs, f"{key}.inputs", n, eff_widths)
    noise_std = R_tilde = None
    if a.given("noise_std") and a.given("R_tilde"):
        raise ctx.fail(f"{key}.noise_std", "give either noise_std or R_tilde, not both")
    if a.given("noise_std"):
        noise_std = _v.toml_vector(ctx.fail, a.noise_std, f"{key}.noise_std", None)
        if noise_std.shape[0] == 1 and n > 1:
            noise_std = np.repeat(noise_std, n)
        if noise_std.shape[0] != n or np.any(noise_std < 0):
            raise ctx.fail(f"{key}.noise_std", f"must be {n} numbers >= 0")
        R_tilde = np.diag(noise_std)
    elif a.given("R_tilde"):
        R_tilde = _v.toml_matrix(ctx.fail, a.R_tilde, f"{key}.R_tilde", n, None)
        from ctabs.abstraction.mdp import correlation_blocks

        cov = R_tilde @ R_tilde.T
        big = [b for b in correlation_blocks(cov) if len(b) > 3]
        if big:
            raise ctx.fail(
                f"{key}.R_tilde",
                f"the noise correlates {len(big[0])} axes {big[0]}; correlated abstraction "
                "noise is integrated for blocks of at most 3 mutually correlated axes",
            )
        noise_std = np.sqrt(np.diag(cov))
    D_tilde = W_hat = w_points = None
    if a.given("D_tilde"):
        D_tilde = _v.toml_matrix(ctx.fail, a.D_tilde, f"{key}.D_tilde", n, p)
        if np.any(D_tilde != 0):
            if not a.given("W_hat"):
                raise ctx.fail(f"{key}.W_hat", "missing (needed when D_tilde != 0)")
            W_hat = _box(ctx, a.W_hat, f"{key}.W_hat", p)
            # optional: by default the pipeline enumerates the exact set of values ŵ can
            # take (the neighbours' cell centres through M̂ Ĉ2); given points are checked
            # to contain that set (ctabs.abstraction._inputs.internal_input_values)
            if a.given("w_points"):
                w_points = _v.toml_array(ctx.fail, a.w_points, f"{key}.w_points")
                if w_points.ndim == 1 and p == 1:
                    w_points = w_points[:, None]
                if w_points.ndim != 2 or w_points.shape[1] != p or w_points.shape[0] == 0:
                    raise ctx.fail(f"{key}.w_points", f"must be a list of length-{p} points")
                if not np.all(W_hat.contains(w_points)):
                    raise ctx.fail(f"{key}.w_points", "points must lie in W_hat")
        else:
            D_tilde = None
    for k in ("W_hat", "w_points"):
        if a.given(k) and D_tilde is None:
            raise ctx.fail(f"{key}.{k}", "only meaningful with a nonzero D_tilde")
    cutoff = 1e-12 if a.cutoff is None else a.cutoff
    return AbstractionOptions(
        widths=widths,
        counts=counts,
        inputs=inputs,
        noise_std=noise_std,
        R_tilde=R_tilde,
        D_tilde=D_tilde,
        W_hat=W_hat,
        w_points=w_points,
        cutoff=cutoff,
        key=key,
    )


def _P(ctx: _Ctx, value: Any, key: str, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, bool]:
    """certificate.P: "auto" (resolved here: the largest P with Con_2), or an n × n̂ matrix
    with 1 ≤ n̂ ≤ n (a list of n numbers is one column, n̂ = 1)."""
    from ctabs.certificates.storage import _con2_remedy, con2_basis

    n = A.shape[0]
    if isinstance(value, str):
        if value != "auto":
            raise ctx.fail(key, f'must be "auto" or an n × n̂ matrix (n = {n}), got {value!r}')
        Pm, _ = con2_basis(A, B)
        if Pm.shape[1] == 0:
            raise ctx.fail(key, '"auto": ' + _con2_remedy(A, B))
        return Pm, True
    arr = _v.toml_array(ctx.fail, value, key)
    if arr.ndim == 1 and arr.shape[0] == n:
        arr = arr.reshape(n, 1) if n > 1 else arr.reshape(1, 1)
    if arr.ndim != 2 or arr.shape[0] != n or not 1 <= arr.shape[1] <= n:
        raise ctx.fail(
            key,
            f"wrong shape {arr.shape}, expected (n, n̂) = ({n}, n̂) with 1 <= n̂ <= {n} "
            '(n rows: the state dimension), or "auto"',
        )
    if arr.shape[1] < n and np.linalg.matrix_rank(arr) < arr.shape[1]:
        raise ctx.fail(key, f"the {arr.shape[1]} columns must be independent")
    return arr, False


def _certificate(
    ctx: _Ctx, t: dict[str, Any], key: str, n: int, m: int, A: np.ndarray, B: np.ndarray
) -> CertificateOptions:
    c = _s.CertificateTable.read(ctx.fail, t, key)
    o = CertificateOptions()
    if c.given("kappa_tilde") and c.given("k_max"):
        raise ctx.fail(f"{key}.kappa_tilde", "give either kappa_tilde or k_max, not both")
    o.kappa_tilde, o.k_max, o.kappa_bar = c.kappa_tilde, c.k_max, c.kappa_bar
    if o.kappa_tilde is None and o.k_max is None and not c.given("K"):
        raise ctx.fail(f"{key}.kappa_tilde", "missing (give kappa_tilde, k_max, or M_bar and K)")
    if c.pi is not None:
        o.pi = c.pi
    if c.given("M_bar"):
        o.M_bar = _v.toml_matrix(ctx.fail, c.M_bar, f"{key}.M_bar", n, n)
        if not np.allclose(o.M_bar, o.M_bar.T) or np.linalg.eigvalsh(o.M_bar).min() <= 0:
            raise ctx.fail(f"{key}.M_bar", "must be symmetric positive definite")
    if c.given("K"):
        o.K = _v.toml_matrix(ctx.fail, c.K, f"{key}.K", m, n)
        if o.M_bar is None:
            raise ctx.fail(f"{key}.M_bar", "missing (needed with a given K)")
    if c.given("P"):
        o.P, o.P_auto = _P(ctx, c.P, f"{key}.P", A, B)
    if c.given("F"):
        f = c.F
        if isinstance(f, int | float) and not isinstance(f, bool) and float(f) == 0.0:
            o.F = np.zeros((m, n))
        else:
            o.F = _v.toml_matrix(ctx.fail, f, f"{key}.F", m, n)
    return o


def _subsystem(
    ctx: _Ctx, raw: dict[str, Any], key: str, template: str, glob: dict[str, Any]
) -> SubsystemModel:
    t = _s.TemplateTable.read(ctx.fail, raw, key)
    A = _v.toml_matrix(ctx.fail, t.A, f"{key}.A", None, None)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ctx.fail(f"{key}.A", f"must be square, got shape {A.shape}")
    B = _v.toml_matrix(ctx.fail, t.B, f"{key}.B", n, None)
    m = B.shape[1]
    C1 = _v.toml_matrix(ctx.fail, t.C1, f"{key}.C1", None, n)
    if t.given("C2"):
        C2 = _v.toml_matrix(ctx.fail, t.C2, f"{key}.C2", None, n)
    else:
        C2 = np.zeros((0, n))
    if t.given("D"):
        D = _v.toml_matrix(ctx.fail, t.D, f"{key}.D", n, None)
    else:
        D = np.zeros((n, 0))
    G = _v.toml_matrix(ctx.fail, t.G, f"{key}.G", n, None) if t.given("G") else np.zeros((n, 1))
    b = _v.toml_vector(ctx.fail, t.b, f"{key}.b", n) if t.given("b") else np.zeros(n)
    X = _box(ctx, t.X, f"{key}.X", n)
    names = None
    if t.given("states"):
        names = t.states
        if (
            not isinstance(names, list)
            or len(names) != n
            or not all(isinstance(v, str) and v.strip() and len(v) <= 40 for v in names)
        ):
            raise ctx.fail(f"{key}.states", f"must be a list of {n} short state names")
    # the certificate first: its P (n × n̂) fixes the abstraction's dimension n̂
    cert_raw = _merge(glob.get("certificate", {}), t.certificate or {})
    cert_key = f"{key}.certificate" if t.given("certificate") else "certificate"
    certificate = _certificate(ctx, cert_raw, cert_key, n, m, A, B)
    nh = n if certificate.P is None else certificate.P.shape[1]
    reduced = nh < n

    def in_abstract_space(exc: ModelFileError) -> ModelFileError:
        """The error with the reason the expected length is n̂, not n."""
        return ModelFileError(
            f"{exc} (reduced order: the abstraction lives in R^{nh}, P being {n} × {nh}; "
            "its X_hat, x_hat0, widths, inputs, noise and D_tilde have n̂ entries per point "
            "or row)",
            path=exc.path,
            key=exc.key,
        )

    try:
        X_hat = _box(ctx, t.X_hat, f"{key}.X_hat", nh)
    except ModelFileError as exc:
        if not reduced:
            raise
        raise in_abstract_space(exc) from None
    if np.any(X_hat.upper <= X_hat.lower):
        raise ctx.fail(f"{key}.X_hat", "must have positive width on every axis")
    x0 = _v.toml_vector(ctx.fail, t.x0, f"{key}.x0", n)
    if not np.all(X.contains(x0)):
        raise ctx.fail(f"{key}.x0", f"must lie in X, got {x0.tolist()}")
    x_hat0 = None
    if t.given("x_hat0"):
        try:
            x_hat0 = _v.toml_vector(ctx.fail, t.x_hat0, f"{key}.x_hat0", nh)
        except ModelFileError as exc:
            if not reduced:
                raise
            raise in_abstract_space(exc) from None
        if not np.all(X_hat.contains(x_hat0)):
            raise ctx.fail(f"{key}.x_hat0", f"must lie in X_hat, got {x_hat0.tolist()}")
    elif reduced:
        # reduced order: the default ξ̂(0) is the abstract point P⁺ξ(0) nearest to ξ(0)
        assert certificate.P is not None
        x_hat0 = np.linalg.pinv(certificate.P) @ x0
        if not np.all(X_hat.contains(x_hat0)):
            raise ctx.fail(
                f"{key}.x0",
                f"its abstract coordinates P⁺x0 = {x_hat0.tolist()} lie outside X_hat: give "
                "x_hat0 explicitly",
            )
    elif not np.all(X_hat.contains(x0)):
        raise ctx.fail(f"{key}.x0", "lies outside X_hat: give x_hat0 explicitly")

    abs_raw = _merge(glob.get("abstraction", {}), t.abstraction or {})
    abs_key = f"{key}.abstraction" if t.given("abstraction") else "abstraction"
    try:
        abstraction = _abstraction(ctx, abs_raw, abs_key, nh, D.shape[1], X_hat)
    except ModelFileError as exc:
        if not reduced:
            raise
        raise in_abstract_space(exc) from None

    if t.spec is not None:
        _s.TemplateSpecTable.check_keys(ctx.fail, t.spec, f"{key}.spec")
    local = _s.TemplateSpecTable.keys()
    spec_raw = _merge({k: v for k, v in glob["spec"].items() if k in local}, t.spec or {})
    spec_key = f"{key}.spec" if t.given("spec") else "spec"
    q1 = C1.shape[0]
    automaton_kind = glob.get("spec", {}).get("kind") == "automaton"
    props = None
    if automaton_kind:
        props = _propositions(ctx, raw, glob, key, q1)
        if "safe" in spec_raw:
            raise ctx.fail(
                f"{spec_key}.safe",
                "not used with kind = 'automaton': give the safe set as a proposition and "
                "guard the transitions with it",
            )
        # no safe set: the output box of X, used by the figures only
        lo, hi = _output_box(C1, X)
        spec_raw["safe"] = {"lower": lo.tolist(), "upper": hi.tolist()}
    if "safe" not in spec_raw:
        raise ctx.fail(f"{spec_key}.safe", "missing")
    safe = _box(ctx, spec_raw["safe"], f"{spec_key}.safe", q1)
    target = None
    if "target" in spec_raw:
        target = _box(ctx, spec_raw["target"], f"{spec_key}.target", q1)
    sub = SubsystemModel(
        template=template,
        A=A,
        B=B,
        C1=C1,
        C2=C2,
        D=D,
        G=G,
        b=b,
        X=X,
        X_hat=X_hat,
        x0=x0,
        x_hat0=x_hat0,
        abstraction=abstraction,
        certificate=certificate,
        safe=safe,
        target=target,
        state_names=None if names is None else [str(v) for v in names],
    )
    sub.propositions = props
    fields = {
        k: getattr(sub, k)
        for k in ("A", "B", "C1", "C2", "D", "G", "b", "X", "X_hat", "safe", "target")
    }
    if props is not None:
        fields["propositions"] = props
    fields["abstraction"] = abstraction
    fields["certificate"] = certificate
    sub.class_key = _canonical(fields)
    sub.key = _canonical({"class": sub.class_key, "x0": x0, "x_hat0": x_hat0})
    return sub


def _output_box(C1: np.ndarray, X: Box) -> tuple[np.ndarray, np.ndarray]:
    """The smallest box holding C1 X (interval arithmetic, exact for a box X)."""
    mid, rad = (X.lower + X.upper) / 2, (X.upper - X.lower) / 2
    c, r = C1 @ mid, np.abs(C1) @ rad
    return c - r, c + r


def _propositions(
    ctx: _Ctx, raw: dict[str, Any], glob: dict[str, Any], key: str, q1: int
) -> dict[str, Box]:
    """The propositions' boxes of one subsystem: ``spec.propositions`` overridden name by
    name by ``<template>.spec.propositions``."""
    g = glob.get("spec", {}).get("propositions", {})
    spec_loc = raw.get("spec", {})
    loc = spec_loc.get("propositions", {}) if isinstance(spec_loc, dict) else {}
    for where, t in (("spec.propositions", g), (f"{key}.spec.propositions", loc)):
        if not isinstance(t, dict):
            raise ctx.fail(where, "must be a table of NAME = { lower = [...], upper = [...] }")
    if not g and not loc:
        raise ctx.fail("spec.propositions", "missing (kind = 'automaton' needs propositions)")
    out: dict[str, Box] = {}
    for name in list(g) + [n for n in loc if n not in g]:
        where = f"{key}.spec.propositions.{name}" if name in loc else f"spec.propositions.{name}"
        val = _merge(g.get(name, {}), loc[name]) if name in loc else g[name]
        if not _IDENT.match(name) or name in ("true", "false"):
            raise ctx.fail(
                where,
                "a proposition name must be an identifier (letters, digits, _; not "
                "true/false): the guards refer to it",
            )
        if isinstance(val, dict) and isinstance(val.get("lower"), list):
            d = len(val["lower"])
            if q1 and d > q1 and d % q1 == 0:
                raise ctx.fail(
                    where,
                    f"a box of dimension {d} spans the outputs of {d // q1} subsystems "
                    f"(each has q1 = {q1}); a proposition is a box on one subsystem's "
                    "outputs ζ1: the network's specification is the conjunction of the "
                    "subsystems' (exact for D_tilde = 0, docs/guarantees.md)",
                )
        out[name] = _box(ctx, val, where, q1)
    return out


def _automaton(ctx: _Ctx, spec: _s.SpecTable) -> AutomatonOptions:
    if spec.given("formula"):
        raise ctx.fail(
            "spec.formula",
            "LTLf formulas are not accepted: no well-kept LTLf-to-automaton translator "
            "installs from PyPI alone (docs/model-file.md#automaton-specifications); give "
            "the automaton as states, initial, accepting and transitions",
        )
    for k in ("states", "initial", "accepting", "transitions"):
        if not spec.given(k):
            raise ctx.fail(f"spec.{k}", "missing (needed for kind = 'automaton')")
    states = spec.states
    if (
        not isinstance(states, list)
        or not states
        or not all(isinstance(s, str) and s for s in states)
    ):
        raise ctx.fail("spec.states", "must be a non-empty list of state names (strings)")
    if len(states) > 1000:
        raise ctx.fail("spec.states", f"{len(states)} states is too many (at most 1000)")
    initial = spec.initial
    if not isinstance(initial, str):
        raise ctx.fail("spec.initial", "must be a state name (a string)")
    acc = spec.accepting
    if not isinstance(acc, list) or not all(isinstance(s, str) for s in acc):
        raise ctx.fail("spec.accepting", "must be a list of state names (strings)")
    tr = spec.transitions
    if not isinstance(tr, list) or not tr:
        raise ctx.fail("spec.transitions", "must be a non-empty array of tables {from, guard, to}")
    if len(tr) > 10_000:
        raise ctx.fail("spec.transitions", f"{len(tr)} transitions is too many (at most 10000)")
    trans: list[tuple[str, str, str]] = []
    for i, t in enumerate(tr):
        e = _s.TransitionTable.read(ctx.fail, t, f"spec.transitions[{i}]")
        trans.append((str(e.from_), str(e.guard), str(e.to)))  # all three required
    return AutomatonOptions(
        states=list(states), initial=initial, accepting=list(acc), transitions=trans
    )


def _check_automaton(ctx: _Ctx, aut: AutomatonOptions, sub: SubsystemModel) -> None:
    """Build the automaton once per class (determinism and completeness are checked
    there) and turn its complaints into model-file errors that name the key."""
    from ctabs.control.automaton import dfa_of
    from ctabs.exceptions import InvalidArgumentError

    try:
        dfa_of(aut, sub.propositions or {})
    except InvalidArgumentError as exc:
        msg = str(exc)
        m = re.match(r"transitions\[(\d+)\]( guard)?: ((source|target) )?", msg)
        if m:
            field = (
                ".guard"
                if m.group(2)
                else {"source": ".from", "target": ".to"}.get(m.group(4) or "", "")
            )
            key = f"spec.transitions[{m.group(1)}]{field}"
            msg = msg[m.end() - len(m.group(3) or "") :]
        else:
            keys = {"states": "spec.states", "initial": "spec.initial"}
            key = keys.get(exc.argument or "", "spec." + (exc.argument or "transitions"))
            msg = msg.split(": ", 1)[-1] if msg.startswith(exc.argument or "\0") else msg
        raise ctx.fail(key, msg) from None


def _coupling(ctx: _Ctx, table: Any, subs: list[SubsystemModel]) -> tuple[sp.csr_matrix, str]:
    t = _s.CouplingTable.read(ctx.fail, table, "network.coupling")
    kind = t.kind or "none"
    N = len(subs)
    p = [s.p for s in subs]
    q = [s.q2 for s in subs]
    row0 = np.concatenate([[0], np.cumsum(p)]).astype(int)
    col0 = np.concatenate([[0], np.cumsum(q)]).astype(int)
    shape = (int(row0[-1]), int(col0[-1]))
    if kind == "entries":
        for k in ("weight", "shape"):
            if t.given(k):
                raise ctx.fail(f"network.coupling.{k}", "not used with kind = 'entries'")
        if not t.given("entries"):
            raise ctx.fail("network.coupling.entries", "missing ([[row, col, value], ...])")
        ent = t.entries
        if not isinstance(ent, list):
            raise ctx.fail("network.coupling.entries", "must be a list of [row, col, value]")
        rows, cols, vals = [], [], []
        for i, e in enumerate(ent):
            k = f"network.coupling.entries[{i}]"
            if not isinstance(e, list) or len(e) != 3:
                raise ctx.fail(k, "must be [row, col, value]")
            r = _v.toml_integer(ctx.fail, e[0], k, 0)
            c = _v.toml_integer(ctx.fail, e[1], k, 0)
            if r >= shape[0] or c >= shape[1]:
                raise ctx.fail(k, f"index ({r}, {c}) outside M of shape {shape}")
            rows.append(r)
            cols.append(c)
            vals.append(_v.toml_number(ctx.fail, e[2], k))
        M = sp.csr_matrix((vals, (rows, cols)), shape=shape)
        return M, kind
    if t.given("entries"):
        raise ctx.fail("network.coupling.entries", f"not used with kind = {kind!r}")
    if kind == "none":
        return sp.csr_matrix(shape), kind
    weight = _v.toml_number(
        ctx.fail, 1.0 if t.weight is None else t.weight, "network.coupling.weight"
    )
    if kind == "ring":
        if N < 2:
            raise ctx.fail("network.coupling.kind", "a ring needs at least 2 subsystems")
        edges = {(i, j) for i in range(N) for j in ((i - 1) % N, (i + 1) % N) if j != i}
    elif kind == "line":
        edges = {(i, j) for i in range(N) for j in (i - 1, i + 1) if 0 <= j < N}
    else:  # grid
        if not t.given("shape"):
            raise ctx.fail("network.coupling.shape", "missing ([rows, cols] of the grid)")
        sh = t.shape
        if not isinstance(sh, list) or len(sh) != 2:
            raise ctx.fail("network.coupling.shape", "must be [rows, cols]")
        r_, c_ = (_v.toml_integer(ctx.fail, v, "network.coupling.shape", 1) for v in sh)
        if r_ * c_ != N:
            raise ctx.fail("network.coupling.shape", f"{r_}x{c_} != {N} subsystems")
        edges = set()
        for i in range(r_):
            for j in range(c_):
                for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                    a, bb = i + di, j + dj
                    if 0 <= a < r_ and 0 <= bb < c_:
                        edges.add((i * c_ + j, a * c_ + bb))
    if t.given("shape") and kind != "grid":
        raise ctx.fail("network.coupling.shape", f"not used with kind = {kind!r}")
    rows, cols, vals = [], [], []
    for i, j in sorted(edges):
        if p[i] != q[j]:
            raise ctx.fail(
                "network.coupling.kind",
                f"{kind} coupling needs p_i = q2_j: subsystem {i} has {p[i]} internal inputs, "
                f"its neighbour {j} has {q[j]} internal outputs",
            )
        for d in range(p[i]):
            rows.append(row0[i] + d)
            cols.append(col0[j] + d)
            vals.append(weight)
    return sp.csr_matrix((vals, (rows, cols)), shape=shape), kind


def parse_model(data: dict[str, Any], path: str = "<model>") -> Model:
    """Validate a parsed TOML document and build a :class:`Model`.

    Raises
    ------
    ModelFileError
        With ``key`` set to the dotted key that is wrong.
    """
    ctx = _Ctx(path)
    doc = _s.Document.read(ctx.fail, data, "")
    mdl = _s.ModelTable.read(ctx.fail, doc.model or {}, "model")
    name = Path(path).stem if mdl.name is None else mdl.name
    description = mdl.description or ""

    opts = _s.OptionsTable.read(ctx.fail, doc.options or {}, "options")
    mode = opts.mode or MODE_NAMES[0]  # the sound one
    tau = opts.tau
    assert tau is not None  # required: read() refuses a file without it
    time_unit = opts.time_unit

    # the global sections' keys now; their values are checked per template, merged with
    # the template's own tables
    glob: dict[str, Any] = {
        "abstraction": _s.AbstractionTable.check_keys(
            ctx.fail, doc.abstraction or {}, "abstraction"
        ),
        "certificate": _s.CertificateTable.check_keys(
            ctx.fail, doc.certificate or {}, "certificate"
        ),
        "spec": _s.SpecTable.check_keys(ctx.fail, doc.spec or {}, "spec"),
    }
    spec_t = _s.SpecTable.read(ctx.fail, glob["spec"], "spec")
    kind = spec_t.kind or "safety"
    automaton = None
    if kind == "automaton":
        automaton = _automaton(ctx, spec_t)
    else:
        for k in sorted(_s.SpecTable.keys(group="automaton")):
            if k in glob["spec"]:
                raise ctx.fail(f"spec.{k}", "only used with kind = 'automaton'")
    horizon = spec_t.horizon
    assert horizon is not None  # required
    if spec_t.given("eps") == spec_t.given("closeness_target"):
        raise ctx.fail("spec.eps", "give exactly one of eps or closeness_target")
    eps, closeness_target = spec_t.eps, spec_t.closeness_target

    templates = doc.subsystems
    if not isinstance(templates, dict) or not templates:
        raise ctx.fail("subsystems", "missing (at least one [subsystems.NAME] table)")
    net = _s.NetworkTable.read(ctx.fail, doc.network or {}, "network")
    members = net.members
    if members is None:
        if len(templates) != 1:
            raise ctx.fail("network.members", "missing (needed with several templates)")
        members = [{"template": next(iter(templates)), "count": 1}]
    if not isinstance(members, list) or not members:
        raise ctx.fail("network.members", "must be a non-empty list")
    order: list[str] = []
    for i, mem in enumerate(members):
        k = f"network.members[{i}]"
        entry = _s.MemberTable.read(ctx.fail, {"template": mem} if isinstance(mem, str) else mem, k)
        tname = entry.template
        if not isinstance(tname, str) or tname not in templates:
            raise ctx.fail(f"{k}.template", f"unknown template {tname!r}")
        count = _v.toml_integer(
            ctx.fail, 1 if entry.count is None else entry.count, f"{k}.count", 1
        )
        order.extend([tname] * count)
    if len(order) > 1_000_000:
        raise ctx.fail("network.members", f"{len(order)} subsystems is too many")

    overrides: dict[int, tuple[int, dict[str, Any]]] = {}
    ov = [] if net.override is None else net.override
    if not isinstance(ov, list):
        raise ctx.fail("network.override", "must be an array of tables [[network.override]]")
    for i, o in enumerate(ov):
        k = f"network.override[{i}]"
        idx_t = _s.OverrideTable.read(ctx.fail, o, k)
        idx = _v.toml_integer(ctx.fail, idx_t.index, f"{k}.index", 0)
        if idx >= len(order):
            raise ctx.fail(f"{k}.index", f"{idx} >= number of subsystems {len(order)}")
        if idx in overrides:
            raise ctx.fail(f"{k}.index", f"subsystem {idx} is overridden twice")
        overrides[idx] = (i, {kk: vv for kk, vv in o.items() if kk != "index"})

    cache: dict[str, SubsystemModel] = {}
    subs: list[SubsystemModel] = []
    for idx, tname in enumerate(order):
        if idx in overrides:
            oi, ov_t = overrides[idx]
            raw = _merge(templates[tname], ov_t)
            sub = _subsystem(ctx, raw, f"network.override[{oi}]", tname, glob)
        else:
            if tname not in cache:
                cache[tname] = _subsystem(ctx, templates[tname], f"subsystems.{tname}", tname, glob)
            sub = cache[tname]
        subs.append(sub)

    M, ckind = _coupling(ctx, {"kind": "none"} if net.coupling is None else net.coupling, subs)

    mu = None
    if opts.given("mu"):
        mu_v = opts.mu
        if isinstance(mu_v, int | float) and not isinstance(mu_v, bool):
            mu = np.full(len(subs), _v.toml_positive(ctx.fail, mu_v, "options.mu"))
        else:
            mu = _v.toml_vector(ctx.fail, mu_v, "options.mu", len(subs))
            if np.any(mu <= 0):
                raise ctx.fail("options.mu", "must be > 0")

    sim_t = _s.SimulationTable.read(ctx.fail, doc.simulation or {}, "simulation")
    sim = SimulationOptions(**{k: v for k, v in dataclasses.asdict(sim_t).items() if v is not None})
    if sim.representative >= len(subs):
        raise ctx.fail("simulation.representative", f">= number of subsystems {len(subs)}")

    paper_nu = _s.PaperTable.read(ctx.fail, doc.paper or {}, "paper").nu_hat_sup

    if kind == "reach_avoid" and any(s.target is None for s in subs):
        raise ctx.fail("spec.target", "missing (needed for kind = 'reach_avoid')")
    if kind == "safety" and any(s.target is not None for s in subs):
        raise ctx.fail("spec.target", "only meaningful for kind = 'reach_avoid'")
    if automaton is not None:
        if any(s.target is not None for s in subs):
            raise ctx.fail(
                "spec.target", "not used with kind = 'automaton' (give a proposition instead)"
            )
        seen: set[str] = set()
        for s in subs:
            if s.class_key not in seen:
                seen.add(s.class_key)
                _check_automaton(ctx, automaton, s)

    spec = SpecOptions(
        kind=kind,
        safe=subs[0].safe,
        target=subs[0].target,
        horizon=horizon,
        eps=eps,
        closeness_target=closeness_target,
        automaton=automaton,
    )
    return Model(
        path=path,
        name=name,
        description=description,
        mode=mode,
        tau=tau,
        mu=mu,
        subsystems=subs,
        M=M,
        coupling_kind=ckind,
        spec=spec,
        simulation=sim,
        paper_nu_hat_sup=paper_nu,
        raw=data,
        time_unit=time_unit,
    )


def load_model(path: str | Path) -> Model:
    """Read and validate a TOML model file.

    Parameters
    ----------
    path : str or Path
        The model file.

    Returns
    -------
    Model

    Raises
    ------
    ModelFileError
        The file is missing, not TOML, or a key is wrong; ``key`` names it.
    """
    p = str(path)
    try:
        with open(p, "rb") as fh:
            raw = fh.read(_MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ModelFileError(f"{p}: no such file", path=p, key="") from None
    except IsADirectoryError:
        raise ModelFileError(f"{p}: is a directory, not a model file", path=p, key="") from None
    except OSError as exc:
        raise ModelFileError(f"{p}: cannot read: {exc.strerror}", path=p, key="") from None
    if len(raw) > _MAX_FILE_BYTES:
        raise ModelFileError(
            f"{p}: larger than {_MAX_FILE_BYTES >> 20} MiB; not a model file", path=p, key=""
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ModelFileError(
            f"{p}: not UTF-8 text (byte 0x{raw[exc.start]:02x} on line {line}); TOML files "
            "are UTF-8",
            path=p,
            key="",
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelFileError(f"{p}: not valid TOML: {exc}", path=p, key="") from None
    except RecursionError:
        raise ModelFileError(
            f"{p}: arrays or tables nested too deeply for the TOML reader", path=p, key=""
        ) from None
    return parse_model(data, p)


# A model file is a few KB; a huge one is a mistake (and would be parsed into memory).
_MAX_FILE_BYTES = 64 << 20
