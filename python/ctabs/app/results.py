"""What a run computed, as typed records (docs/guarantees.md says what each number means).

:class:`RunResult` holds one record per section of ``results.json``: the
:class:`Guarantee`, the :class:`ModeBounds` of every mode, one :class:`ClassResult` per
class of identical subsystems and the :class:`MonteCarlo` summary. Each record's
``to_dict()`` is its section of ``results.json`` (plain floats, lists and strings, the
keys in the file's order); the report and the command line read the attributes.
Fields typed ``dict`` are pass-through blobs of another module's numbers (the closeness
methods' entries, the error budget, the curve checks), written as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from ctabs.boxes import Box
from ctabs.exceptions import InvalidArgumentError

__all__ = [
    "BudgetTerms",
    "ClassResult",
    "CurveCheck",
    "ErrorBudget",
    "Estimate",
    "Guarantee",
    "InputStats",
    "MethodBound",
    "ModeBounds",
    "ModelSummary",
    "MonteCarlo",
    "PaperReference",
    "RunResult",
]

CURVE_KEYS = (
    "eps",
    "sound",
    "sound_inf",
    "paper",
    "paper_reference",
    "methods",
    "mc",
    "mc_lo",
    "mc_hi",
    "mc_inf",
    "mc_inf_lo",
    "mc_inf_hi",
)
"""The bound-vs-ε curve's entries that results.json keeps (``bound_curve``)."""


def jsonable(x: Any) -> Any:
    """``x`` with numpy values as Python ones, tuples as lists and non-finite floats as
    JSON can hold them (NaN as null, ±inf as the strings "inf" / "-inf")."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        v = float(x)
        return v if math.isfinite(v) else (None if math.isnan(v) else str(v))
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def network_info(netcert: Any) -> dict[str, Any]:
    """results.json's entry of a composed network certificate (a long μ as its range)."""
    if hasattr(netcert, "to_dict"):
        d = dict(netcert.to_dict())
    else:
        d = {}
    for k in ("kappa", "psi", "rho_gain", "alpha_gain", "holds", "margin", "mode"):
        if hasattr(netcert, k):
            d[k] = getattr(netcert, k)
    if "mu" in d and isinstance(d["mu"], np.ndarray) and d["mu"].size > 20:
        mu = np.asarray(d["mu"])
        d["mu"] = {"min": float(mu.min()), "max": float(mu.max()), "n": int(mu.size)}
    return d


class _Section:
    """``record["key"]`` reads the key of ``to_dict()`` (the results.json spelling)."""

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def __getitem__(self, key: str) -> Any:
        return self.to_dict()[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.to_dict().get(key, default)

    def __contains__(self, key: object) -> bool:
        return key in self.to_dict()


@dataclass(frozen=True)
class Guarantee(_Section):
    """The end-to-end lower bound in the run's mode, the rules that combine it and the
    assumptions it carries (results.json's ``guarantee``)."""

    mode: str
    eps: float
    eps_source: str
    horizon: int
    kind: str
    p_abs: float
    p_abs_rule: str
    closeness_bound: float
    closeness_method: str
    closeness_norm: str
    end_to_end_lower: float
    vacuous: bool
    nu_hat_sup: float
    nu_hat_sup_rule: str
    assumptions: str
    automaton_rule: str | None = None
    """How the automaton's probability combines (only for ``kind = "automaton"``)."""
    automaton_labels: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "mode": self.mode,
            "eps": self.eps,
            "eps_source": self.eps_source,
            "horizon": self.horizon,
            "kind": self.kind,
            "p_abs": self.p_abs,
            "p_abs_rule": self.p_abs_rule,
            "closeness_bound": self.closeness_bound,
            "closeness_method": self.closeness_method,
            "closeness_norm": self.closeness_norm,
            "end_to_end_lower": self.end_to_end_lower,
            "vacuous": self.vacuous,
            "nu_hat_sup": self.nu_hat_sup,
            "nu_hat_sup_rule": self.nu_hat_sup_rule,
            "assumptions": self.assumptions,
        }
        if self.automaton_rule is not None:
            d["automaton_rule"] = self.automaton_rule
            d["automaton_labels"] = self.automaton_labels
        return jsonable(d)


@dataclass(frozen=True)
class BudgetTerms(_Section):
    """What the sampled output error is made of, at the worst output coordinate after
    ``horizon`` steps (:func:`ctabs.certificates.exact.error_budget`): the noise standard deviations
    and the bounded and deterministic parts."""

    horizon: int
    noise_sd_concrete: float
    """Through the concrete noise G (Σ)."""
    noise_sd_abstraction: float
    """Through the abstraction's noise R̃."""
    noise_sd_total: float
    """Both noises together, as the bound uses them."""
    bounded_nu_hat: float
    bounded_w_hat: float
    bounded_quantization: float
    """The quantization, η/2 per axis."""
    deterministic_b_and_e0: float
    """From the drift b and the initial error e(0)."""
    bounded_total: float
    """The bounded and deterministic parts together, as the bound uses them at the last
    instant: at most the sum of the four lines above."""

    @classmethod
    def of(cls, entry: dict[str, Any]) -> BudgetTerms:
        """From :func:`ctabs.certificates.exact.error_budget`'s dictionary."""
        return cls(**entry)

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "horizon": self.horizon,
                "noise_sd_concrete": self.noise_sd_concrete,
                "noise_sd_abstraction": self.noise_sd_abstraction,
                "noise_sd_total": self.noise_sd_total,
                "bounded_nu_hat": self.bounded_nu_hat,
                "bounded_w_hat": self.bounded_w_hat,
                "bounded_quantization": self.bounded_quantization,
                "deterministic_b_and_e0": self.deterministic_b_and_e0,
                "bounded_total": self.bounded_total,
            }
        )


@dataclass(frozen=True)
class ErrorBudget(_Section):
    """The sound mode's error budget of the exact law and what it says: the advice when
    the guarantee is vacuous and, when a larger κ̃ helps, the κ̃ a 0.9 closeness needs."""

    terms: BudgetTerms | None
    """None when the budget could not be computed (``budget_error`` says why)."""
    budget_error: str | None
    advice: list[str]
    larger_kappa_tilde_helps: bool | None
    """None when the budget could not be computed (then not written)."""
    kappa_d: float | None
    kappa_d_error: str | None = None
    kappa_tilde_for_closeness_09: float | None = None
    kappa_tilde_queried: bool = False
    """Whether the κ̃ query ran (its answer, None when out of reach, is written then)."""

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "error_budget": {"error": self.budget_error}
            if self.terms is None
            else self.terms.to_dict(),
            "advice": self.advice,
        }
        if self.larger_kappa_tilde_helps is not None:
            d["larger_kappa_tilde_helps"] = self.larger_kappa_tilde_helps
        d["kappa_d"] = self.kappa_d
        if self.kappa_d_error is not None:
            d["kappa_d_error"] = self.kappa_d_error
        if self.kappa_tilde_queried:
            d["kappa_tilde_for_closeness_0.9"] = self.kappa_tilde_for_closeness_09
        return jsonable(d)


@dataclass(frozen=True)
class MethodBound(_Section):
    """One closeness method's bound at ε, its end-to-end bound and its ε for closeness
    0.9, or the error that stopped it (then the numbers are None and not written)."""

    method: str
    norm: str
    closeness_bound: float | None = None
    closeness_probability_lower: float | None = None
    end_to_end_lower: float | None = None
    eps_for_closeness_09: float | None = None
    error: str | None = None

    @classmethod
    def of(cls, entry: dict[str, Any]) -> MethodBound:
        """From the pipeline's entry (results.json's spelling)."""
        if "error" in entry:
            return cls(entry["method"], entry["norm"], error=entry["error"])
        return cls(
            entry["method"],
            entry["norm"],
            entry["closeness_bound"],
            entry["closeness_probability_lower"],
            entry["end_to_end_lower"],
            entry["eps_for_closeness_0.9"],
        )

    def to_dict(self) -> dict[str, Any]:
        if self.error is not None:
            return jsonable({"method": self.method, "norm": self.norm, "error": self.error})
        return jsonable(
            {
                "method": self.method,
                "norm": self.norm,
                "closeness_bound": self.closeness_bound,
                "closeness_probability_lower": self.closeness_probability_lower,
                "end_to_end_lower": self.end_to_end_lower,
                "eps_for_closeness_0.9": self.eps_for_closeness_09,
            }
        )


@dataclass(frozen=True)
class ModeBounds(_Section):
    """One mode's closeness bound (the smallest of its methods) and end-to-end bound
    (results.json's ``bounds[mode]``)."""

    mode: str
    network: Any
    """The composed network certificate (:class:`ctabs.NetworkCertificate`)."""
    V0: float
    psi_hat: float
    closeness_method: str
    closeness_norm: str
    closeness_bound: float
    closeness_probability_lower: float
    end_to_end_lower: float
    vacuous: bool
    eps_for_closeness_09: float | None
    eps_for_nonvacuous_closeness: float | None
    methods: dict[str, MethodBound]
    """Each closeness method's bound (by name: ``gaussian_inf``, ``gaussian_2``,
    ``kushner``)."""
    budget: ErrorBudget | None = None
    """The error budget (sound mode only)."""

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "mode": self.mode,
            "network": network_info(self.network),
            "V0": self.V0,
            "psi_hat": self.psi_hat,
            "closeness_method": self.closeness_method,
            "closeness_norm": self.closeness_norm,
            "closeness_bound": self.closeness_bound,
            "closeness_probability_lower": self.closeness_probability_lower,
            "end_to_end_lower": self.end_to_end_lower,
            "vacuous": self.vacuous,
            "eps_for_closeness_0.9": self.eps_for_closeness_09,
            "eps_for_nonvacuous_closeness": self.eps_for_nonvacuous_closeness,
            "methods": {k: v.to_dict() for k, v in self.methods.items()},
        }
        if self.budget is not None:
            d.update(self.budget.to_dict())
        return jsonable(d)


@dataclass(frozen=True)
class PaperReference(_Section):
    """The paper-mode closeness bound with the ``[paper]`` table's ||ν̂||∞ (not a
    guarantee)."""

    nu_hat_sup: float
    psi_hat: float
    closeness_bound: float
    closeness_probability_lower: float
    note: str

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "nu_hat_sup": self.nu_hat_sup,
                "psi_hat": self.psi_hat,
                "closeness_bound": self.closeness_bound,
                "closeness_probability_lower": self.closeness_probability_lower,
                "note": self.note,
            }
        )


@dataclass(frozen=True)
class GridInfo(_Section):
    """A class's abstraction grid on X̂."""

    lower: list[float]
    upper: list[float]
    widths: list[float]
    counts: list[int]
    n_cells: int
    delta_grid: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "lower": self.lower,
                "upper": self.upper,
                "widths": self.widths,
                "counts": self.counts,
                "n_cells": self.n_cells,
                "delta_grid": self.delta_grid,
            }
        )


@dataclass(frozen=True)
class ReducedOrder(_Section):
    """n, n̂, where P came from and the directions the abstraction keeps and leaves out,
    in words."""

    n: int
    n_hat: int
    P_source: str
    abstracted_away: list[str]
    abstracted_away_vectors: list[list[float]]
    abstract_coordinates: list[str]

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "n": self.n,
                "n_hat": self.n_hat,
                "P_source": self.P_source,
                "abstracted_away": self.abstracted_away,
                "abstracted_away_vectors": self.abstracted_away_vectors,
                "abstract_coordinates": self.abstract_coordinates,
            }
        )


@dataclass(frozen=True)
class InternalInputs(_Section):
    """The internal inputs ŵ a class's MDP ranges over (D̃ ≠ 0)."""

    n_points: int
    n_reachable: int
    source: str
    min: list[float]
    max: list[float]

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "n_points": self.n_points,
                "n_reachable": self.n_reachable,
                "source": self.source,
                "min": self.min,
                "max": self.max,
            }
        )


@dataclass(frozen=True)
class MdpSize(_Section):
    """A class's finite MDP: states, choices, nonzeros, the largest dropped mass and the
    kernel's cutoff."""

    n_states: int
    n_choices: int
    nnz: int
    dropped_mass: float
    cutoff: float | None

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "n_states": self.n_states,
                "n_choices": self.n_choices,
                "nnz": self.nnz,
                "dropped_mass": self.dropped_mass,
                "cutoff": self.cutoff,
            }
        )


@dataclass(frozen=True)
class ClassResult(_Section):
    """One class of identical subsystems: its abstraction, MDP, controller's numbers and
    certificates (results.json's ``classes[i]``)."""

    members: int
    member_indices: list[int]
    reduced_order: ReducedOrder
    grid: GridInfo
    delta: float
    delta_reason: str
    n_inputs: int
    input_max_norm: float
    noise_std: list[float] | None
    D_tilde: list[list[float]] | None
    w_hat: InternalInputs | None
    mdp: MdpSize
    engine: str
    safe_abstract: Box
    safe_abstract_empty: bool
    target_abstract: Box | None
    n_safe_states: int
    p_abs: list[float]
    """The distinct P_abs,i over the class's members."""
    nu_hat_sup: list[float]
    """The distinct max ||ν̂_i|| over the states reachable under the policy."""
    seconds_build: float
    seconds_value_iteration: float
    automaton: dict[str, Any] | None
    """The product with the specification automaton (``kind = "automaton"`` only)."""
    certificates: dict[str, Any]
    """The storage certificate per mode (:class:`ctabs.StorageCertificate`)."""
    certificate_errors: dict[str, str]

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "members": self.members,
            "member_indices": self.member_indices,
            "reduced_order": self.reduced_order.to_dict(),
            "grid": self.grid.to_dict(),
            "delta": self.delta,
            "delta_reason": self.delta_reason,
            "n_inputs": self.n_inputs,
            "input_max_norm": self.input_max_norm,
            "noise_std": self.noise_std,
            "D_tilde": self.D_tilde,
            "w_hat": None if self.w_hat is None else self.w_hat.to_dict(),
            "mdp": self.mdp.to_dict(),
            "engine": self.engine,
            "safe_abstract": self.safe_abstract.to_dict(),
            "safe_abstract_empty": self.safe_abstract_empty,
            "target_abstract": None
            if self.target_abstract is None
            else self.target_abstract.to_dict(),
            "n_safe_states": self.n_safe_states,
            "p_abs": self.p_abs,
            "nu_hat_sup": self.nu_hat_sup,
            "seconds_build": self.seconds_build,
            "seconds_value_iteration": self.seconds_value_iteration,
        }
        if self.automaton is not None:
            d["automaton"] = self.automaton
        d["certificates"] = {m: c.to_dict() for m, c in self.certificates.items()}
        d["certificate_errors"] = self.certificate_errors
        return jsonable(d)


@dataclass(frozen=True)
class Estimate(_Section):
    """A Monte Carlo frequency with its 95 % Clopper–Pearson interval."""

    successes: int
    paths: int
    estimate: float
    ci95: tuple[float, float]

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "successes": self.successes,
                "paths": self.paths,
                "estimate": self.estimate,
                "ci95": list(self.ci95),
            }
        )


@dataclass(frozen=True)
class DistanceSup(_Section):
    """``sup_k ||ζ(kτ) − ζ̂(k)||₂`` over the paths: mean, max and quantiles."""

    mean: float
    max: float
    median: float
    q90: float
    q99: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "mean": self.mean,
                "max": self.max,
                "quantiles": {"0.5": self.median, "0.9": self.q90, "0.99": self.q99},
            }
        )


@dataclass(frozen=True)
class CurveCheck(_Section):
    """Where along the bound-vs-ε curve the Monte Carlo data contradicts one bound
    (:func:`ctabs.app.pipeline.curve_checks`)."""

    norm: str
    contradicted: bool
    n_contradicted: int
    n_eps: int
    confidence_simultaneous: float
    eps_ranges: list[list[float]]
    """The ranges of ε where it is contradicted, ``[first, last]`` each."""
    largest_shortfall: float
    examples: list[dict[str, Any]]
    """A few contradicted points: ε, the bound, the estimate and its interval."""
    nu_hat_sup: float | None = None
    """The ||ν̂||∞ of the ``[paper]`` table (``paper_reference`` only, then written)."""

    @classmethod
    def of(cls, entry: dict[str, Any]) -> CurveCheck:
        """From :func:`ctabs.app.pipeline.curve_checks`' entry."""
        return cls(**jsonable(entry))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "norm": self.norm,
            "contradicted": self.contradicted,
            "n_contradicted": self.n_contradicted,
            "n_eps": self.n_eps,
            "confidence_simultaneous": self.confidence_simultaneous,
            "eps_ranges": self.eps_ranges,
            "largest_shortfall": self.largest_shortfall,
            "examples": self.examples,
        }
        if self.nu_hat_sup is not None:
            d["nu_hat_sup"] = self.nu_hat_sup
        return jsonable(d)


@dataclass(frozen=True)
class InputStats(_Section):
    """One class's concrete inputs ν(t) over the Monte Carlo (the interface ``Eq_405a``
    bounds no input set)."""

    members: int
    min: list[float]
    max: list[float]
    max_norm: float
    percentiles: dict[str, list[float]]
    """Per percentile ("0.1", "1", "5", "50", "95", "99", "99.9") the per-axis value."""
    percentile_paths: int
    """The paths the percentiles are taken over."""

    @classmethod
    def of(cls, entry: dict[str, Any]) -> InputStats:
        """From an entry of :attr:`ctabs.SimulationResult.nu_stats`."""
        return cls(**jsonable(entry))

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "members": self.members,
                "min": self.min,
                "max": self.max,
                "max_norm": self.max_norm,
                "percentiles": self.percentiles,
                "percentile_paths": self.percentile_paths,
            }
        )


@dataclass(frozen=True)
class MonteCarlo(_Section):
    """The closed-loop Monte Carlo against the bounds (results.json's ``monte_carlo``)."""

    paths: int
    seed: int | None
    substeps: int
    method: str
    closeness: Estimate
    """P(sup_k ||ζ − ζ̂||∞ < ε)."""
    closeness_norm: str
    closeness_2: Estimate
    """P(sup_k ||ζ − ζ̂||₂ < ε)."""
    concrete_spec: Estimate
    concrete_spec_continuous: Estimate
    abstract_spec: Estimate
    abstract_spec_formal: float
    abstract_left_X_hat: Estimate
    stayed_in_X: Estimate
    distance_sup: DistanceSup
    inputs: list[InputStats]
    """Per class."""
    inputs_warning: str
    bound_checks: dict[str, dict[str, bool]]
    """Per mode, whether each bound lies below the upper end of its interval."""
    curve_checks: dict[str, CurveCheck]
    """Per curve of the bound-vs-ε figure (``sound``, ``sound_inf``, each method,
    ``paper``, ``paper_reference``)."""
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "paths": self.paths,
                "seed": self.seed,
                "substeps": self.substeps,
                "method": self.method,
                "closeness": self.closeness.to_dict(),
                "closeness_norm": self.closeness_norm,
                "closeness_2": self.closeness_2.to_dict(),
                "concrete_spec": self.concrete_spec.to_dict(),
                "concrete_spec_continuous": self.concrete_spec_continuous.to_dict(),
                "abstract_spec": self.abstract_spec.to_dict(),
                "abstract_spec_formal": self.abstract_spec_formal,
                "abstract_left_X_hat": self.abstract_left_X_hat.to_dict(),
                "stayed_in_X": self.stayed_in_X.to_dict(),
                "distance_sup": self.distance_sup.to_dict(),
                "inputs": [x.to_dict() for x in self.inputs],
                "inputs_warning": self.inputs_warning,
                "bound_checks": self.bound_checks,
                "seconds": self.seconds,
                "curve_checks": {k: v.to_dict() for k, v in self.curve_checks.items()},
            }
        )


@dataclass(frozen=True)
class ModelSummary(_Section):
    """The model the run read (results.json's ``model``)."""

    name: str
    path: str
    description: str | None
    N: int
    classes: int
    coupling: str
    coupling_nnz: int
    tau: float
    spec: dict[str, Any]
    """The specification as the model file gave it."""

    def to_dict(self) -> dict[str, Any]:
        return jsonable(
            {
                "name": self.name,
                "path": self.path,
                "description": self.description,
                "N": self.N,
                "classes": self.classes,
                "coupling": self.coupling,
                "coupling_nnz": self.coupling_nnz,
                "tau": self.tau,
                "spec": self.spec,
            }
        )


@dataclass(frozen=True)
class RunResult:
    """Everything a run computed; ``to_dict()`` is ``results.json``.

    ``result["key"]`` reads a section of ``to_dict()``; the attributes are the typed
    sections (``guarantee``, ``bounds`` per mode, ``classes``, ``monte_carlo``, ...).
    """

    model: ModelSummary
    mode: str
    classes: list[ClassResult]
    network_errors: dict[str, str]
    """The modes whose composition failed, with the reason."""
    bounds: dict[str, ModeBounds]
    """Per mode (the run's and the other, when its composition succeeded)."""
    paper_reference: PaperReference | None
    guarantee: Guarantee
    monte_carlo: MonteCarlo | None
    timings: dict[str, float]
    provenance: dict[str, Any]
    simulation: Any = None
    """The closed-loop :class:`ctabs.SimulationResult` (None without simulation)."""
    bound_curve: dict[str, Any] | None = None
    """Every bound against ε next to the Monte Carlo estimates (in memory; results.json
    keeps the entries of ``CURVE_KEYS``)."""
    controllers: list[Any] = field(default_factory=list)
    """The refined :class:`ctabs.Controller` of each class."""

    @cached_property
    def _dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "model": self.model.to_dict(),
            "mode": self.mode,
            "classes": [c.to_dict() for c in self.classes],
            "network": {m: network_info(b.network) for m, b in self.bounds.items()},
            "network_errors": self.network_errors,
            "bounds": {m: b.to_dict() for m, b in self.bounds.items()},
            "paper_reference": None
            if self.paper_reference is None
            else self.paper_reference.to_dict(),
            "guarantee": self.guarantee.to_dict(),
        }
        if self.monte_carlo is not None:
            d["monte_carlo"] = self.monte_carlo.to_dict()
            d["bound_curve"] = {
                k: v for k, v in (self.bound_curve or {}).items() if k in CURVE_KEYS
            }
        d["timings"] = self.timings
        d["provenance"] = self.provenance
        return jsonable(d)

    def to_dict(self) -> dict[str, Any]:
        """``results.json`` (without the files ``write_outputs`` adds: figures,
        controllers); built once, the same dictionary on every call."""
        return self._dict

    @property
    def data(self) -> dict[str, Any]:
        """``to_dict()``."""
        return self._dict

    def __getitem__(self, key: str) -> Any:
        return self._dict[key]

    def __repr__(self) -> str:
        g = self.guarantee

        def num(x: Any) -> str:
            return f"{x:.4g}" if isinstance(x, int | float) else repr(x)

        return (
            f"RunResult(model={self.model.name!r}, N={self.model.N}, mode={g.mode!r}, "
            f"eps={num(g.eps)}, p_abs={num(g.p_abs)}, "
            f"end_to_end_lower={num(g.end_to_end_lower)}, "
            f"classes={len(self.controllers)}, simulated={self.simulation is not None})"
        )

    def controller(self, index: int = 0) -> Any:
        """The refined controller of class ``index`` (classes of identical subsystems, in
        the order of ``to_dict()["classes"]``; ``.members`` lists its subsystems)."""
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise InvalidArgumentError(f"index: need a class index, got {index!r}", "index")
        if not 0 <= int(index) < len(self.controllers):
            raise InvalidArgumentError(
                f"index: class {index} does not exist ({len(self.controllers)} classes)",
                "index",
            )
        return self.controllers[int(index)]

    def controller_of(self, subsystem: int) -> Any:
        """The refined controller that drives subsystem ``subsystem`` of the network."""
        for c in self.controllers:
            if int(subsystem) in c.members:
                return c
        raise InvalidArgumentError(
            f"subsystem: {subsystem!r} is not a subsystem of the network", "subsystem"
        )
