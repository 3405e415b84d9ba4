"""Specifications as deterministic finite automata over box propositions (LTLf / co-safe).

A :class:`DFA` reads, at every sampling instant ``k = 0..T_d``, the valuation of its atomic
propositions; each proposition is a closed box on ONE subsystem's external outputs ζ1
(:class:`Proposition`). The finite trace of length ``T_d + 1`` is accepted when the
automaton ends in an accepting state. Reachability-type (co-safe) specifications, such as
"visit A, then B, avoiding C", make their accepting states absorbing, so that "ends in" and
"reaches" coincide; safety and reach-avoid are special cases (:meth:`DFA.safety`,
:meth:`DFA.reach_avoid`).

Robust labels (docs/guarantees.md, "Automaton specifications"). The abstraction's outputs
ζ̂ are only known to lie within ε of the concrete ones, in the ∞-norm (every output
coordinate within ε: the norm of the pipeline's closeness bound ``gaussian_inf``). At an
abstract state with output ζ̂ a proposition with box ``[l, u]`` is

* TRUE where the closed ε-ball around ζ̂ lies inside the box: ``l + ε <= ζ̂ <= u − ε``;
* FALSE where the closed ε-ball misses the box: ``ζ̂_j < l_j − ε`` or ``ζ̂_j > u_j + ε``
  for some coordinate j;
* UNKNOWN otherwise.

On the event that every coordinate stays within ε (``|ζ_j − ζ̂_j| < ε``), the concrete
valuation is one of those consistent with the three-valued labels. The sink (every
successor outside X̂) is UNKNOWN for every proposition: the closeness bound says nothing
about the outputs of a run that left X̂, so any valuation must be allowed there. Labelling
it "outside every box" would be unsound for a guard such as ``!C``.

Synthesis on the product (:func:`synthesize`), labels read at the successor::

    V_T(x, q) = 1[q accepting],
    V_k(x, q) = max_u min_ŵ Σ_x' T(x' | x, u, ŵ) · min_{q' ∈ δ(q, L(x'))} V_{k+1}(x', q'),

where ``δ(q, L(x'))`` is the set of automaton states reached from q under the valuations
consistent with the labels of x'. ``values[k, x, q]`` is the value at step k in cell x
after the automaton has read x and is in q; the probability from a start x0 is
``min_{q ∈ δ(q0, L(x0))} V_0(x0, q)`` (:meth:`AutomatonResult.initial_values`). The
minimum is a sound worst case: the policy is applied with the automaton state that the
concrete outputs drive (:class:`SpecMonitor`), which on the closeness event is one of the
consistent ones, so ``P(concrete accepts) >= V − P(far)`` (docs/guarantees.md).

Guards are Boolean formulas over the proposition names with ``!``, ``&``, ``|``,
parentheses, ``true`` and ``false``, parsed here (never evaluated as code).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from ctabs import _validation as _v
from ctabs.abstraction.mdp import FiniteMDP, default_memory_limit
from ctabs.boxes import Box
from ctabs.control.synthesis import TIE_TOL
from ctabs.exceptions import InvalidArgumentError, MemoryLimitError

__all__ = [
    "DFA",
    "Proposition",
    "Labels",
    "AutomatonResult",
    "SpecMonitor",
    "parse_guard",
    "robust_labels",
    "synthesize",
    "product_mdp",
    "dfa_of",
    "reachable_input_sup",
    "solve_model_class",
    "MAX_PROPOSITIONS",
]

#: At most this many propositions per automaton: every guard is evaluated on all 2**n
#: valuations, and the determinism check names the failing valuation.
MAX_PROPOSITIONS = 12

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_TOKEN = re.compile(r"\s*(?:([A-Za-z_][A-Za-z0-9_]*)|(\S))")
_RESERVED = {"true", "false"}


# ----------------------------------------------------------------------- propositions


@dataclass(frozen=True, eq=False)
class Proposition:
    """An atomic proposition: a closed box ``[lower, upper]`` on one subsystem's outputs ζ1.

    Parameters
    ----------
    name : str
        An identifier (letters, digits, ``_``; not ``true``/``false``).
    lower, upper : array_like of float, shape (q1,)
        The box; ``lower <= upper`` on every coordinate.
    subsystem : int or sequence of int, optional
        The subsystem whose outputs the box is on. A proposition on the outputs of two
        subsystems is refused: the network's specification is the conjunction of
        per-subsystem ones (docs/guarantees.md).
    """

    name: str
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]
    subsystem: int | None = None

    def __init__(
        self,
        name: str,
        lower: ArrayLike,
        upper: ArrayLike,
        subsystem: int | Sequence[int] | None = None,
    ) -> None:
        if not isinstance(name, str) or not _NAME.match(name) or name in _RESERVED:
            raise InvalidArgumentError(
                f"name: a proposition needs an identifier (letters, digits, _; not "
                f"true/false), got {name!r}",
                "name",
            )
        try:
            lo = np.array(lower, dtype=np.float64).reshape(-1)
            hi = np.array(upper, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InvalidArgumentError(
                f"proposition {name!r}: lower and upper must be arrays of numbers", "lower"
            ) from None
        try:
            b = _v.box(lo, hi, "", degenerate=True)
        except InvalidArgumentError as e:
            raise InvalidArgumentError(f"proposition {name!r}: {e}", e.argument) from None
        sub: int | None
        if subsystem is None:
            sub = None
        elif isinstance(subsystem, int | np.integer) and not isinstance(subsystem, bool):
            sub = int(subsystem)
        else:
            subs = sorted({int(s) for s in np.asarray(subsystem).reshape(-1)})
            if len(subs) != 1:
                raise InvalidArgumentError(
                    f"proposition {name!r}: spans subsystems {subs}; a proposition is a box "
                    "on one subsystem's outputs (the network's specification is the "
                    "conjunction of per-subsystem ones, docs/guarantees.md)",
                    "subsystem",
                )
            sub = subs[0]
        if sub is not None and sub < 0:
            raise InvalidArgumentError(
                f"proposition {name!r}: subsystem must be >= 0, got {sub}", "subsystem"
            )
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "lower", b.lower)
        object.__setattr__(self, "upper", b.upper)
        object.__setattr__(self, "subsystem", sub)

    @property
    def dim(self) -> int:
        return int(self.lower.shape[0])

    @property
    def box(self) -> Box:
        """The proposition's box on the outputs ζ1."""
        return Box(self.lower, self.upper)

    def holds(self, y: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Exact truth on points ``y`` (last axis = output coordinates; closed box)."""
        return self.box.contains(y)

    def __repr__(self) -> str:
        return (
            f"Proposition({self.name!r}, lower={self.lower.tolist()}, "
            f"upper={self.upper.tolist()}, subsystem={self.subsystem})"
        )


# ----------------------------------------------------------------------- guards

# A parsed guard: ("const", bool) | ("var", index) | ("not", g) | ("and", g, h) | ("or", g, h)
Guard = tuple[Any, ...]


def parse_guard(text: str, names: Sequence[str], where: str = "guard") -> Guard:
    """Parse a Boolean guard over ``names``: identifiers, ``!``, ``&``, ``|``, ``(``,
    ``)``, ``true``, ``false`` (``!`` binds tightest, then ``&``, then ``|``).

    Raises
    ------
    InvalidArgumentError
        Naming ``where``, with the position and the reason (unknown name, unexpected
        symbol, unbalanced parenthesis, empty guard).
    """
    if not isinstance(text, str):
        raise InvalidArgumentError(
            f"{where}: need a string, got {type(text).__name__}", where.split(" ")[0]
        )
    if len(text) > 10_000:
        raise InvalidArgumentError(f"{where}: longer than 10000 characters", where)
    index = {n: i for i, n in enumerate(names)}
    toks: list[tuple[str, str, int]] = []  # (kind, text, position)
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:  # only trailing whitespace is left
            break
        if m.group(1) is not None:
            toks.append(("name", m.group(1), m.start(1)))
        else:
            ch = m.group(2)
            if ch not in "!&|()":
                raise InvalidArgumentError(
                    f"{where}: unexpected {ch!r} at position {m.start(2)} in {text!r} (allowed: "
                    "proposition names, !, &, |, parentheses, true, false)",
                    where,
                )
            toks.append(("op", ch, m.start(2)))
        pos = m.end()
    i = 0

    def peek() -> tuple[str, str, int] | None:
        return toks[i] if i < len(toks) else None

    def fail(why: str) -> InvalidArgumentError:
        return InvalidArgumentError(f"{where}: {why} in {text!r}", where)

    depth = 0

    def expr() -> Guard:
        nonlocal i
        g = term()
        while (t := peek()) is not None and t[1] == "|":
            i += 1
            g = ("or", g, term())
        return g

    def term() -> Guard:
        nonlocal i
        g = unary()
        while (t := peek()) is not None and t[1] == "&":
            i += 1
            g = ("and", g, unary())
        return g

    def unary() -> Guard:
        nonlocal i, depth
        t = peek()
        if t is None:
            raise fail("unexpected end (an operand is missing)")
        kind, s, p = t
        if s == "!":
            i += 1
            depth += 1
            if depth > 100:
                raise fail("more than 100 nested negations and parentheses")
            g = ("not", unary())
            depth -= 1
            return g
        if s == "(":
            i += 1
            depth += 1
            if depth > 100:
                raise fail("more than 100 nested negations and parentheses")
            g = expr()
            t = peek()
            if t is None or t[1] != ")":
                raise fail(f"'(' at position {p} is not closed")
            i += 1
            depth -= 1
            return g
        if kind == "name":
            i += 1
            if s == "true":
                return ("const", True)
            if s == "false":
                return ("const", False)
            if s not in index:
                known = ", ".join(names) if names else "none"
                raise fail(f"unknown proposition {s!r} at position {p} (known: {known})")
            return ("var", index[s])
        raise fail(f"unexpected {s!r} at position {p}")

    g = expr()
    if i != len(toks):
        raise fail(f"unexpected {toks[i][1]!r} at position {toks[i][2]}")
    return g


def _evaluate(g: Guard, bits: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The guard on every valuation (``bits``: (n_valuations, n_props))."""
    op = g[0]
    if op == "const":
        return np.full(bits.shape[0], bool(g[1]))
    if op == "var":
        return bits[:, g[1]].copy()
    if op == "not":
        return ~_evaluate(g[1], bits)
    a, b = _evaluate(g[1], bits), _evaluate(g[2], bits)
    return (a & b) if op == "and" else (a | b)


def _valuation_bits(n: int) -> NDArray[np.bool_]:
    """Row v: the truth of proposition p is bit p of v."""
    v = np.arange(1 << n, dtype=np.int64)
    return ((v[:, None] >> np.arange(n)) & 1).astype(bool)


# ----------------------------------------------------------------------- DFA


@dataclass(frozen=True, eq=False)
class DFA:
    """A deterministic, complete finite automaton over box propositions.

    Parameters
    ----------
    propositions : sequence of Proposition
        The atomic propositions, all on the same subsystem's outputs (same dimension;
        those with a ``subsystem`` must name the same one).
    states : sequence of str
        State names (distinct).
    initial : str
    accepting : sequence of str
    transitions : sequence of (source, guard, target)
        ``guard`` a Boolean formula over the proposition names (:func:`parse_guard`).
        For every state, every valuation of the propositions must satisfy exactly one
        guard of the state's transitions (checked; the error names the state and the
        valuation, and for an overlap the two transitions).

    Attributes
    ----------
    delta : ndarray of int64, shape (n_states, 2**n_props)
        ``delta[q, v]``: the successor of state q under valuation v (bit p of v = the
        truth of proposition p).
    """

    propositions: tuple[Proposition, ...]
    states: tuple[str, ...]
    initial: int
    accepting: NDArray[np.bool_]
    transitions: tuple[tuple[str, str, str], ...]
    delta: NDArray[np.int64] = field(repr=False)

    def __init__(
        self,
        propositions: Sequence[Proposition],
        states: Sequence[str],
        initial: str,
        accepting: Sequence[str],
        transitions: Sequence[tuple[str, str, str]],
    ) -> None:
        props = tuple(propositions)
        for k, p in enumerate(props):
            if not isinstance(p, Proposition):
                raise InvalidArgumentError(
                    f"propositions[{k}]: need a ctabs.control.automaton.Proposition, got "
                    f"{type(p).__name__}",
                    "propositions",
                )
        names = [p.name for p in props]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise InvalidArgumentError(f"propositions: {dup!r} is defined twice", "propositions")
        if len(props) > MAX_PROPOSITIONS:
            raise InvalidArgumentError(
                f"propositions: {len(props)} > {MAX_PROPOSITIONS} (every guard is checked on "
                "all 2**n valuations)",
                "propositions",
            )
        if props:
            d0 = props[0].dim
            for p in props:
                if p.dim != d0:
                    raise InvalidArgumentError(
                        f"proposition {p.name!r}: a box of dimension {p.dim}, but "
                        f"{props[0].name!r} has {d0}; all propositions of an automaton are on "
                        "the same subsystem's outputs",
                        "propositions",
                    )
            subs = {p.subsystem for p in props if p.subsystem is not None}
            if len(subs) > 1:
                first = next(p for p in props if p.subsystem is not None)
                other = next(
                    p for p in props if p.subsystem is not None and p.subsystem != first.subsystem
                )
                raise InvalidArgumentError(
                    f"proposition {other.name!r}: on subsystem {other.subsystem}, but "
                    f"{first.name!r} is on subsystem {first.subsystem}; an automaton's "
                    "propositions must be on one subsystem's outputs (the network's "
                    "specification is the conjunction of per-subsystem automata)",
                    "propositions",
                )
        st = tuple(states)
        if not st:
            raise InvalidArgumentError("states: need at least one state", "states")
        for s in st:
            if not isinstance(s, str) or not s:
                raise InvalidArgumentError(f"states: need non-empty strings, got {s!r}", "states")
        if len(set(st)) != len(st):
            dup = next(s for s in st if st.count(s) > 1)
            raise InvalidArgumentError(f"states: {dup!r} appears twice", "states")
        sidx = {s: i for i, s in enumerate(st)}
        if initial not in sidx:
            raise InvalidArgumentError(
                f"initial: {initial!r} is not a state (states: {', '.join(st)})", "initial"
            )
        acc = np.zeros(len(st), dtype=bool)
        for a in accepting:
            if a not in sidx:
                raise InvalidArgumentError(
                    f"accepting: {a!r} is not a state (states: {', '.join(st)})", "accepting"
                )
            acc[sidx[a]] = True
        bits = _valuation_bits(len(props))
        nv = bits.shape[0]
        delta = np.full((len(st), nv), -1, dtype=np.int64)
        owner = np.full((len(st), nv), -1, dtype=np.int64)
        trans = []
        for t, tr in enumerate(transitions):
            if not (isinstance(tr, tuple | list) and len(tr) == 3):
                raise InvalidArgumentError(
                    f"transitions[{t}]: need (source, guard, target), got {tr!r}", "transitions"
                )
            src, guard, dst = tr
            for what, s in (("source", src), ("target", dst)):
                if s not in sidx:
                    raise InvalidArgumentError(
                        f"transitions[{t}]: {what} {s!r} is not a state (states: {', '.join(st)})",
                        "transitions",
                    )
            g = parse_guard(guard, names, f"transitions[{t}] guard")
            sat = _evaluate(g, bits)
            q = sidx[src]
            clash = sat & (owner[q] >= 0)
            if np.any(clash):
                v = int(np.flatnonzero(clash)[0])
                o = int(owner[q, v])
                raise InvalidArgumentError(
                    f"transitions[{t}]: not deterministic: from state {src!r} both "
                    f"transitions[{o}] (guard {transitions[o][1]!r}) and transitions[{t}] "
                    f"(guard {guard!r}) apply when {_describe(v, names)}",
                    "transitions",
                )
            owner[q, sat] = t
            delta[q, sat] = sidx[dst]
            trans.append((str(src), str(guard), str(dst)))
        missing = np.argwhere(delta < 0)
        if missing.size:
            q, v = (int(a) for a in missing[0])
            raise InvalidArgumentError(
                f"transitions: not complete: state {st[q]!r} has no transition when "
                f"{_describe(v, names)}",
                "transitions",
            )
        delta.flags.writeable = False
        acc.flags.writeable = False
        object.__setattr__(self, "propositions", props)
        object.__setattr__(self, "states", st)
        object.__setattr__(self, "initial", sidx[initial])
        object.__setattr__(self, "accepting", acc)
        object.__setattr__(self, "transitions", tuple(trans))
        object.__setattr__(self, "delta", delta)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def proposition_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.propositions)

    @property
    def subsystem(self) -> int | None:
        """The subsystem the propositions name (None when none names one)."""
        subs = [p.subsystem for p in self.propositions if p.subsystem is not None]
        return subs[0] if subs else None

    @property
    def output_dim(self) -> int | None:
        return self.propositions[0].dim if self.propositions else None

    def valuation(self, y: ArrayLike) -> NDArray[np.int64]:
        """The exact valuation (bit p = proposition p holds) of outputs ``y`` (last axis
        = coordinates), as ints of shape ``y.shape[:-1]``."""
        yy = np.asarray(y, dtype=np.float64)
        v = np.zeros(yy.shape[:-1], dtype=np.int64)
        for p, prop in enumerate(self.propositions):
            v |= prop.holds(yy).astype(np.int64) << p
        return v

    def run(self, valuations: Sequence[int]) -> int:
        """The state after reading ``valuations`` from the initial state (index)."""
        q = self.initial
        for v in valuations:
            q = int(self.delta[q, int(v)])
        return q

    def __repr__(self) -> str:
        return (
            f"DFA(propositions={list(self.proposition_names)}, states={list(self.states)}, "
            f"initial={self.states[self.initial]!r}, accepting="
            f"{[s for s, a in zip(self.states, self.accepting, strict=True) if a]})"
        )

    # -------------------------------------------------------------- special cases

    @classmethod
    def safety(cls, safe: Proposition) -> DFA:
        """``G safe``: the trace stays in ``safe`` at every instant 0..T_d."""
        return cls(
            [safe],
            ["ok", "bad"],
            "ok",
            ["ok"],
            [("ok", safe.name, "ok"), ("ok", f"!{safe.name}", "bad"), ("bad", "true", "bad")],
        )

    @classmethod
    def reach_avoid(cls, target: Proposition, safe: Proposition) -> DFA:
        """``safe U target`` within T_d (as :func:`ctabs.reach_avoid`: reaching the
        target counts even outside ``safe``)."""
        t, s = target.name, safe.name
        return cls(
            [target, safe],
            ["run", "done", "bad"],
            "run",
            ["done"],
            [
                ("run", t, "done"),
                ("run", f"!{t} & {s}", "run"),
                ("run", f"!{t} & !{s}", "bad"),
                ("done", "true", "done"),
                ("bad", "true", "bad"),
            ],
        )

    @classmethod
    def sequence(cls, visits: Sequence[Proposition], avoid: Proposition) -> DFA:
        """Visit ``visits[0]``, then ``visits[1]``, …, never entering ``avoid`` before the
        last visit (accepting states absorbing: a co-safe specification)."""
        names = [p.name for p in visits]
        c = avoid.name
        n = len(names)
        if n == 0:
            raise InvalidArgumentError("visits: need at least one proposition", "visits")
        states = [f"seen{i}" for i in range(n)] + ["done", "bad"]
        tr: list[tuple[str, str, str]] = []
        for i, a in enumerate(names):
            nxt = "done" if i == n - 1 else f"seen{i + 1}"
            tr += [
                (f"seen{i}", c, "bad"),
                (f"seen{i}", f"!{c} & {a}", nxt),
                (f"seen{i}", f"!{c} & !{a}", f"seen{i}"),
            ]
        tr += [("done", "true", "done"), ("bad", "true", "bad")]
        return cls([*visits, avoid], states, "seen0", ["done"], tr)


def _describe(v: int, names: Sequence[str]) -> str:
    if not names:
        return "no proposition is given (the only valuation)"
    return ", ".join(f"{n}={'true' if (v >> p) & 1 else 'false'}" for p, n in enumerate(names))


# ----------------------------------------------------------------------- labels


@dataclass(frozen=True, eq=False)
class Labels:
    """Three-valued labels of an MDP's states: ``may_true[s, p]`` / ``may_false[s, p]``
    say whether proposition p may hold / may fail at state s (both: UNKNOWN).

    Attributes
    ----------
    may_true, may_false : ndarray of bool, shape (n_states, n_props)
    eps : float
        The closeness radius the labels are robust to (∞-norm).
    """

    may_true: NDArray[np.bool_]
    may_false: NDArray[np.bool_]
    eps: float = 0.0

    def __post_init__(self) -> None:
        if self.may_true.shape != self.may_false.shape or self.may_true.ndim != 2:
            raise InvalidArgumentError(
                f"labels: may_true {self.may_true.shape} and may_false {self.may_false.shape} "
                "need the same 2-D shape (n_states, n_props)",
                "labels",
            )
        bad = ~(self.may_true | self.may_false)
        if np.any(bad):
            s, p = (int(a) for a in np.argwhere(bad)[0])
            raise InvalidArgumentError(
                f"labels: proposition {p} at state {s} can be neither true nor false", "labels"
            )

    @property
    def unknown(self) -> NDArray[np.bool_]:
        return self.may_true & self.may_false

    def consistent(self, n_props: int) -> NDArray[np.bool_]:
        """``(n_states, 2**n_props)``: valuation v is consistent with the labels of s."""
        bits = _valuation_bits(n_props)
        ok = np.ones((self.may_true.shape[0], bits.shape[0]), dtype=bool)
        for p in range(n_props):
            ok &= np.where(bits[None, :, p], self.may_true[:, p, None], self.may_false[:, p, None])
        return ok

    def fixed(
        self, unknown_as: Mapping[str, bool] | None, names: Sequence[str]
    ) -> NDArray[np.int64]:
        """One valuation per state: the labels where they are known, ``unknown_as[name]``
        where UNKNOWN (refused when a proposition is UNKNOWN somewhere and not given)."""
        v = np.zeros(self.may_true.shape[0], dtype=np.int64)
        unk = self.unknown
        for p, n in enumerate(names):
            col = self.may_true[:, p] & ~self.may_false[:, p]
            if np.any(unk[:, p]):
                if unknown_as is None or n not in unknown_as:
                    s = int(np.flatnonzero(unk[:, p])[0])
                    raise InvalidArgumentError(
                        f"unknown_as: proposition {n!r} is UNKNOWN at state {s}; say how to "
                        "label it",
                        "unknown_as",
                    )
                if unknown_as[n]:
                    col = col | unk[:, p]
            v |= col.astype(np.int64) << p
        return v


def robust_labels(
    dfa: DFA,
    outputs: ArrayLike,
    eps: float,
    *,
    n_states: int | None = None,
    sink: int | None = None,
) -> Labels:
    """Three-valued labels of abstract states from their outputs ζ̂, robust to ε.

    Parameters
    ----------
    dfa : DFA
    outputs : array_like, shape (n, q1)
        The abstract outputs ``Ĉ1 x̂`` of the states other than the sink, in state order.
    eps : float
        Closeness radius (∞-norm: every output coordinate within ε), ``>= 0``.
    n_states, sink : int, optional
        With ``sink`` (e.g. ``mdp.sink`` of :func:`ctabs.build_mdp`, the last state), the
        labels have ``n_states = n + 1`` rows and the sink is UNKNOWN for every
        proposition (nothing is known about a run that left X̂).

    Returns
    -------
    Labels
        TRUE where ``l + ε <= ζ̂ <= u − ε``, FALSE where some ``ζ̂_j < l_j − ε`` or
        ``ζ̂_j > u_j + ε``, UNKNOWN elsewhere.
    """
    if not isinstance(dfa, DFA):
        raise InvalidArgumentError(
            f"dfa: need a ctabs.control.automaton.DFA, got {type(dfa).__name__}", "dfa"
        )
    e = _v.real(eps, "eps", lo=0.0)
    y = np.asarray(outputs, dtype=np.float64)
    if y.ndim != 2 or (dfa.output_dim is not None and y.shape[1] != dfa.output_dim):
        raise InvalidArgumentError(
            f"outputs: need shape (n, {dfa.output_dim}) (the propositions' dimension), got "
            f"{y.shape}",
            "outputs",
        )
    n_props = len(dfa.propositions)
    mt = np.zeros((y.shape[0], n_props), dtype=bool)
    mf = np.zeros((y.shape[0], n_props), dtype=bool)
    for p, prop in enumerate(dfa.propositions):
        inside = np.all((y >= prop.lower + e) & (y <= prop.upper - e), axis=1)
        outside = np.any((y < prop.lower - e) | (y > prop.upper + e), axis=1)
        mt[:, p] = ~outside
        mf[:, p] = ~inside
    if sink is None:
        return Labels(mt, mf, e)
    n = y.shape[0] + 1 if n_states is None else int(n_states)
    if n != y.shape[0] + 1 or not 0 <= int(sink) < n:
        raise InvalidArgumentError(
            f"sink: need the index of the one state without outputs ({y.shape[0]} outputs for "
            f"{n} states), got {sink}",
            "sink",
        )
    keep = np.ones(n, dtype=bool)
    keep[int(sink)] = False
    MT = np.ones((n, n_props), dtype=bool)
    MF = np.ones((n, n_props), dtype=bool)
    MT[keep], MF[keep] = mt, mf
    return Labels(MT, MF, e)


# ----------------------------------------------------------------------- synthesis


@dataclass(frozen=True, eq=False)
class AutomatonResult:
    """Values and policy of the product of an MDP and a DFA.

    Attributes
    ----------
    values : ndarray of float64, shape (horizon + 1, n_states, n_q), or (1, n_states, n_q)
        ``values[k, x, q]``: the maximal worst-case probability of acceptance from step k
        in state x, the automaton having read x's labels and being in q (``values[T]`` is
        ``1[q accepting]``). ``keep == "initial"`` keeps step 0 only.
    policy : ndarray of unsigned int, shape (horizon, n_states, n_q)
        The input index to apply at step k in state x with automaton state q (the smallest
        within :data:`ctabs.control.synthesis.TIE_TOL` of the best).
    horizon : int
    keep : str
    dfa : DFA
    labels : Labels
    """

    values: NDArray[np.float64]
    policy: NDArray[np.unsignedinteger]
    horizon: int
    keep: str
    dfa: DFA
    labels: Labels

    @property
    def engine(self) -> str:
        """Always ``"sparse"``: the stored kernel through ``scipy.sparse``."""
        return "sparse"

    def initial_values(self) -> NDArray[np.float64]:
        """``(n_states,)``: ``min_{q ∈ δ(q0, L(x))} V_0(x, q)``, the guaranteed value of a
        run started in x (the automaton reads x's labels first)."""
        cons = self.labels.consistent(len(self.dfa.propositions))
        succ = self.dfa.delta[self.dfa.initial]  # (n_valuations,)
        v0 = self.values[0]  # (n_states, n_q)
        cand = np.where(cons, v0[:, succ], np.inf)
        return np.asarray(cand.min(axis=1), dtype=np.float64)

    def __repr__(self) -> str:
        return (
            f"AutomatonResult(horizon={self.horizon}, n_states={self.values.shape[1]}, "
            f"n_q={self.values.shape[2]}, keep={self.keep!r})"
        )


def _successor_sets(
    dfa: DFA, labels: Labels
) -> tuple[NDArray[np.int64], list[list[NDArray[np.int64]]]]:
    """Per state its label pattern, and per pattern and automaton state q the distinct
    successors ``δ(q, v)`` over the consistent valuations v."""
    n_props = len(dfa.propositions)
    code = np.concatenate([labels.may_true, labels.may_false], axis=1)
    pats, inv = np.unique(code, axis=0, return_inverse=True)
    pat_labels = Labels(pats[:, :n_props].copy(), pats[:, n_props:].copy())
    cons = pat_labels.consistent(n_props)  # (n_patterns, n_valuations)
    succ = [
        [np.unique(dfa.delta[q, cons[k]]) for q in range(dfa.n_states)]
        for k in range(pats.shape[0])
    ]
    return np.asarray(inv, dtype=np.int64).reshape(-1), succ


def synthesize(
    mdp: FiniteMDP,
    dfa: DFA,
    labels: Labels,
    horizon: int,
    *,
    keep: str = "all",
) -> AutomatonResult:
    """Maximal worst-case probability of acceptance on the product of ``mdp`` and ``dfa``
    over ``horizon`` steps, and a policy on (step, state, automaton state).

    Runs on the stored kernel (``scipy.sparse`` products, one column per automaton state,
    exact float64). An MDP built with ``materialize=False`` is refused: the structured
    engine serves safety and reach-avoid only, and building the kernel here could exceed
    the memory the caller chose to save. With internal inputs ŵ the values are max over
    inputs of min over ŵ, as in :func:`ctabs.safety`.

    Parameters
    ----------
    mdp : FiniteMDP
    dfa : DFA
    labels : Labels
        One row per MDP state (:func:`robust_labels`).
    horizon : int
        T_d >= 1.
    keep : {"all", "initial"}

    Returns
    -------
    AutomatonResult
    """
    from ctabs import _validation as _v

    if not isinstance(mdp, FiniteMDP):
        raise InvalidArgumentError(f"mdp: need a ctabs.FiniteMDP, got {type(mdp).__name__}", "mdp")
    if not isinstance(dfa, DFA):
        raise InvalidArgumentError(
            f"dfa: need a ctabs.control.automaton.DFA, got {type(dfa).__name__}", "dfa"
        )
    if not isinstance(labels, Labels):
        raise InvalidArgumentError(
            f"labels: need a ctabs.automaton.Labels (robust_labels), got {type(labels).__name__}",
            "labels",
        )
    T = _v.horizon(horizon)
    if keep not in ("all", "initial"):
        raise InvalidArgumentError(f"keep: need 'all' or 'initial', got {keep!r}", "keep")
    if labels.may_true.shape != (mdp.n_states, len(dfa.propositions)):
        raise InvalidArgumentError(
            f"labels: need shape ({mdp.n_states}, {len(dfa.propositions)}) (MDP states × "
            f"propositions), got {labels.may_true.shape}",
            "labels",
        )
    if not mdp.materialized:
        raise InvalidArgumentError(
            "mdp: automaton specifications run on the stored kernel, and this MDP was built "
            "with materialize=False (build it with materialize=True)",
            "mdp",
        )
    n, nq, n_w = mdp.n_states, dfa.n_states, mdp.n_internal
    rg = mdp.row_groups
    n_inputs = np.diff(rg) // n_w
    n_u_max = int(n_inputs.max())
    pdt = np.uint8 if n_u_max <= 1 << 8 else np.uint16 if n_u_max <= 1 << 16 else np.uint32
    rows = T + 1 if keep == "all" else 1
    # kept values and policy, plus the per-step work arrays (choices × automaton states)
    need = (
        rows * n * nq * 8
        + T * n * nq * np.dtype(pdt).itemsize
        + 3 * mdp.n_choices * nq * 8
        + 4 * n * nq * 8
    )
    limit = default_memory_limit()
    if need > limit:
        raise MemoryLimitError(
            f"horizon: the product values and policy ({T} steps × {n} states × {nq} automaton "
            f"states) need about {need / 2**30:.3g} GiB, above the memory limit of "
            f"{limit / 2**30:.3g} GiB",
            need,
            limit,
        )
    K, _ = mdp.to_scipy()
    K = sp.csr_array(K, dtype=np.float64)
    pattern, succ = _successor_sets(dfa, labels)
    groups = [np.flatnonzero(pattern == k) for k in range(len(succ))]

    input_start = (rg[:-1] // n_w).astype(np.int64)  # first input row of each state
    owner = np.repeat(np.arange(n), n_inputs)
    local = (np.arange(int(n_inputs.sum())) - input_start[owner]).astype(np.int64)

    values = np.zeros((rows, n, nq))
    policy = np.zeros((T, n, nq), dtype=pdt)
    V = np.broadcast_to(dfa.accepting.astype(np.float64), (n, nq)).copy()
    if keep == "all":
        values[T] = V
    W = np.empty((n, nq))
    for k in range(T - 1, -1, -1):
        for g, states in enumerate(groups):
            if states.size == 0:
                continue
            Vg = V[states]
            for q in range(nq):
                s = succ[g][q]
                W[states, q] = Vg[:, s[0]] if s.size == 1 else Vg[:, s].min(axis=1)
        Qc = K @ W  # (n_choices, nq): Σ_x' T(x'|x,u,ŵ) · min_q' V(x', q')
        Qu = Qc.reshape(-1, n_w, nq).min(axis=1) if n_w > 1 else Qc
        best = np.maximum.reduceat(Qu, input_start, axis=0)
        ok = Qu >= best[owner] - TIE_TOL
        pol = np.minimum.reduceat(np.where(ok, local[:, None], n_u_max), input_start, axis=0)
        policy[k] = pol.astype(pdt)
        V = best
        if keep == "all" or k == 0:
            values[k if keep == "all" else 0] = V
    values.flags.writeable = False
    policy.flags.writeable = False
    return AutomatonResult(
        values=values, policy=policy, horizon=T, keep=keep, dfa=dfa, labels=labels
    )


def product_mdp(
    mdp: FiniteMDP, dfa: DFA, valuation: ArrayLike
) -> tuple[FiniteMDP, NDArray[np.bool_]]:
    """The product MDP for a fixed labelling (one valuation per state), for export.

    State ``x * n_q + q`` is (x, q); a choice of x leads with ``T(x' | x, u)`` to
    ``(x', δ(q, valuation[x']))``. Returns the product and its ``accept`` mask (q
    accepting). With absorbing accepting states (co-safe specifications) Storm's
    ``Pmax=? [F<=k "accept"]`` at (x, q) equals ``values[T − k, x, q]`` of
    :func:`synthesize` with labels that have no UNKNOWN state.
    """
    val = np.asarray(valuation, dtype=np.int64).reshape(-1)
    n, nq = mdp.n_states, dfa.n_states
    if val.shape[0] != n or np.any(val < 0) or np.any(val >= dfa.delta.shape[1]):
        raise InvalidArgumentError(
            f"valuation: need {n} valuations in [0, {dfa.delta.shape[1]})", "valuation"
        )
    rg, ip, idx, dat = mdp.row_groups, mdp.indptr, mdp.indices, mdp.data
    lens = np.diff(ip)
    # rows of (x, q): the rows of x, once per q, x-major
    n_rows_x = np.diff(rg)
    per_x = n_rows_x * nq
    x_of = np.repeat(np.arange(n), per_x)
    off = np.arange(int(per_x.sum())) - np.repeat(np.cumsum(per_x) - per_x, per_x)
    q_of_row = off // n_rows_x[x_of]
    row_src = rg[:-1][x_of] + off % n_rows_x[x_of]
    rlen = lens[row_src]
    starts = np.repeat(ip[row_src], rlen)
    offs = np.arange(int(rlen.sum())) - np.repeat(np.cumsum(rlen) - rlen, rlen)
    src = starts + offs
    xs = idx[src].astype(np.int64)
    qs = dfa.delta[np.repeat(q_of_row, rlen), val[xs]]
    indices = xs * nq + qs
    indptr = np.concatenate([[0], np.cumsum(rlen)])
    row_groups = np.concatenate([[0], np.cumsum(np.repeat(n_rows_x, nq))])
    prod = FiniteMDP.from_csr(indptr, indices, dat[src], row_groups, n_internal=mdp.n_internal)
    accept = np.tile(dfa.accepting, n)
    return prod, accept


# ----------------------------------------------------------------------- monitor


@dataclass(frozen=True, eq=False)
class SpecMonitor:
    """Carries automaton states along a simulation (docs/guarantees.md).

    The automaton state is driven by the concrete outputs with exact labels
    (:meth:`start`, :meth:`step`); the refined controller applies the product policy at
    that state. :meth:`abstract_consistent` gives the valuations the abstraction's robust
    labels allow, with which the simulation checks that the concrete valuation was
    allowed at every instant (the event the guarantee's argument rests on).

    Parameters
    ----------
    dfa : DFA
    eps : float
        The robust labels' radius (∞-norm).
    """

    dfa: DFA
    eps: float

    def start(self, y: NDArray[np.float64]) -> NDArray[np.int64]:
        """The automaton state after reading the concrete outputs ``y`` at step 0."""
        return np.asarray(self.dfa.delta[self.dfa.initial][self.dfa.valuation(y)], np.int64)

    def step(self, q: NDArray[np.int64], y: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.asarray(self.dfa.delta[q, self.dfa.valuation(y)], dtype=np.int64)

    def abstract_consistent(
        self, y: NDArray[np.float64], inside: NDArray[np.bool_]
    ) -> NDArray[np.bool_]:
        """``(..., 2**n_props)``: valuations consistent with the robust labels of the
        abstract outputs ``y``; where ``inside`` is False (the sink) every valuation."""
        shp = y.shape[:-1]
        lab = robust_labels(self.dfa, y.reshape(-1, y.shape[-1]), self.eps)
        cons = lab.consistent(len(self.dfa.propositions))
        cons[~np.asarray(inside).reshape(-1)] = True
        return cons.reshape(*shp, -1)

    def accepted(self, q: NDArray[np.int64]) -> NDArray[np.bool_]:
        return np.asarray(self.dfa.accepting[q])


def dfa_of(automaton: Any, propositions: Mapping[str, Any], subsystem: int | None = None) -> DFA:
    """The DFA of a model file's ``[spec]`` (``kind = "automaton"``) on one subsystem.

    Parameters
    ----------
    automaton : ctabs.app.modelfile.AutomatonOptions
    propositions : mapping of name to ctabs.app.modelfile.Box
        The subsystem's boxes (``SubsystemModel.propositions``), in file order.
    subsystem : int, optional
    """
    props = [Proposition(n, b.lower, b.upper, subsystem) for n, b in propositions.items()]
    return DFA(
        props,
        automaton.states,
        automaton.initial,
        automaton.accepting,
        [tuple(t) for t in automaton.transitions],
    )


def reachable_input_sup(
    mdp: FiniteMDP,
    policy: NDArray[np.unsignedinteger],
    inputs: NDArray[np.float64],
    start: int,
    dfa: DFA,
) -> float:
    """Largest ``||ν̂||`` the product policy applies along the (state, automaton state)
    pairs it can reach from ``start``.

    The automaton state is driven by the concrete outputs, which off the closeness event
    can take any valuation, so every successor ``δ(q, v)`` over all valuations v is
    followed (the closeness bound that uses this sup must hold on every path); every
    internal-input choice is followed too.
    """
    T = int(policy.shape[0])
    nq = dfa.n_states
    norms = np.linalg.norm(np.asarray(inputs, dtype=float), axis=1)
    K, rg = mdp.to_scipy()
    K = K.tocsr()
    n_w = mdp.n_internal
    n = mdp.n_states
    succ = [np.unique(dfa.delta[q]) for q in range(nq)]
    reach = np.zeros((n, nq), dtype=bool)
    reach[start, np.unique(dfa.delta[dfa.initial])] = True
    sup = 0.0
    for k in range(T):
        nxt = np.zeros((n, nq), dtype=bool)
        for q in range(nq):
            states = np.flatnonzero(reach[:, q])
            if states.size == 0:
                continue
            u = np.asarray(policy[k], dtype=np.int64)[states, q]
            sup = max(sup, float(norms[u].max()))
            base = rg[states] + u * n_w
            rows = (base[:, None] + np.arange(n_w)).reshape(-1)
            sub = K[rows]
            hit = np.zeros(n, dtype=bool)
            hit[sub.indices[sub.data > 0]] = True
            for q2 in succ[q]:
                nxt[:, q2] |= hit
        reach = nxt
    return sup


def solve_model_class(
    mdp: FiniteMDP,
    outputs: NDArray[np.float64],
    automaton: Any,
    propositions: Mapping[str, Any],
    eps: float,
    horizon: int,
    inputs: NDArray[np.float64],
) -> tuple[AutomatonResult, NDArray[np.float64], Any, dict[str, Any]]:
    """One class of the pipeline (``kind = "automaton"``): robust labels at ε on the cell
    outputs ``Ĉ1 x̂`` (the sink UNKNOWN), product synthesis, the start values, a function
    ``start -> reachable ||ν̂|| sup`` and a summary for ``results.json``."""
    dfa = dfa_of(automaton, propositions)
    labels = robust_labels(dfa, outputs, eps, n_states=mdp.n_states, sink=mdp.sink)
    res = synthesize(mdp, dfa, labels, horizon, keep="initial")
    cells = labels.may_true.shape[0] - 1
    info = {
        "states": list(dfa.states),
        "initial": dfa.states[dfa.initial],
        "accepting": [s for s, a in zip(dfa.states, dfa.accepting, strict=True) if a],
        "propositions": {
            p.name: {
                "lower": p.lower.tolist(),
                "upper": p.upper.tolist(),
                "cells_true": int((labels.may_true[:-1, i] & ~labels.may_false[:-1, i]).sum()),
                "cells_false": int((labels.may_false[:-1, i] & ~labels.may_true[:-1, i]).sum()),
                "cells_unknown": int(labels.unknown[:-1, i].sum()),
            }
            for i, p in enumerate(dfa.propositions)
        },
        "cells": cells,
        "robust_labels": (
            f"∞-norm ε = {eps:g}: TRUE where the ε-box around the abstract output lies in the "
            "proposition's box, FALSE where it misses it, else UNKNOWN; the sink (outside X̂) "
            "UNKNOWN for every proposition; worst case over the valuations the labels allow"
        ),
        "policy_shape": list(res.policy.shape),
    }

    def nu_of(start: int) -> float:
        return reachable_input_sup(mdp, res.policy, inputs, start, dfa)

    return res, res.initial_values(), nu_of, info
