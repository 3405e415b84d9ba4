"""The tables of a model file as declarative schemas (docs/model-file.md).

Each table is a frozen dataclass whose fields are its keys: the allowed keys, the
"unknown key (allowed: ...)" messages and the key tables of docs/model-file.md (checked by
tests/test_model_schema.py) all come from these fields. A field may carry

- ``check(fail, value, key)``: converts and validates a value that needs no other key
  (a number's range, an integer, a choice of words);
- ``missing``: the key is required, and this is the reason given when it is absent.

What depends on other keys (the shape of a matrix depends on n, "exactly one of eps or
closeness_target") is checked by the section builders of :mod:`ctabs.app.modelfile`, which
read the raw values from the instance :meth:`Table.read` returns. Absent keys are None
(TOML has no null). Nothing read here is executed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from ctabs import _validation as _v
from ctabs.certificates.modes import MODE_NAMES

Check = Callable[[_v.Fail, Any, str], Any]
T = TypeVar("T", bound="Table")


def key(
    check: Check | None = None,
    *,
    missing: str | None = None,
    toml: str | None = None,
    group: str = "",
) -> Any:
    """A key of a table.

    Parameters
    ----------
    check : callable, optional
        ``check(fail, value, key)`` returns the converted value or raises ``fail(key, why)``.
    missing : str, optional
        Given: the key is required; ``"missing " + missing`` is the message without it.
    toml : str, optional
        The key's name in the file when it is not a Python name (``from``).
    group : str
        A name for keys that belong together (``"automaton"``: only with that kind).
    """
    return dataclasses.field(
        default=None, metadata={"check": check, "missing": missing, "toml": toml, "group": group}
    )


@dataclass(frozen=True)
class Table:
    """A model-file table; the subclasses' fields are its keys."""

    # The keys of another table accepted here as they are, e.g. an override's template
    # keys (merged over the template's and checked with it).
    MERGES: ClassVar[type[Table] | None] = None

    @classmethod
    def keys(cls, group: str | None = None) -> tuple[str, ...]:
        """The keys in the file (``group``: only that group's), in declaration order."""
        own = tuple(
            f.metadata["toml"] or f.name
            for f in dataclasses.fields(cls)
            if group is None or f.metadata["group"] == group
        )
        return own + (cls.MERGES.keys() if cls.MERGES is not None and group is None else ())

    @classmethod
    def check_keys(cls, fail: _v.Fail, table: Any, where: str) -> dict[str, Any]:
        """``table`` itself, once it is a table holding only allowed keys."""
        if not isinstance(table, dict):
            raise fail(where, f"must be a table, got {type(table).__name__}")
        allowed = cls.keys()
        for k in table:
            if k not in allowed:
                full = f"{where}.{k}" if where else k
                raise fail(full, f"unknown key (allowed: {', '.join(sorted(allowed))})")
        return table

    @classmethod
    def read(cls: type[T], fail: _v.Fail, table: Any, where: str) -> T:
        """Check the keys of ``table`` at dotted key ``where``, then each present key's
        ``check`` in declaration order (a missing required key fails at its turn)."""
        cls.check_keys(fail, table, where)
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            name = f.metadata["toml"] or f.name
            full = f"{where}.{name}" if where else name
            if name not in table:
                if f.metadata["missing"] is not None:
                    raise fail(full, " ".join(("missing", f.metadata["missing"])).rstrip())
                continue
            check = f.metadata["check"]
            values[f.name] = table[name] if check is None else check(fail, table[name], full)
        return cls(**values)

    def given(self, name: str) -> bool:
        """Whether the file gives the key ``name`` (a field name)."""
        return getattr(self, name) is not None


# --------------------------------------------------------------------------- checks


def _text(fail: _v.Fail, value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise fail(key, "must be a string")
    return value


def _short_text(fail: _v.Fail, value: Any, key: str) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > 20:
        raise fail(key, 'must be a short non-empty string, e.g. "min"')
    return value


def _string(fail: _v.Fail, value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise fail(key, f"must be a string, got {value!r}")
    return value


def _table(fail: _v.Fail, value: Any, key: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise fail(key, f"must be a table, got {type(value).__name__}")
    return value


def _one_of(*words: str) -> Check:
    """One of ``words``: "must be 'a', 'b' or 'c', got ..."."""
    listed = ", ".join(repr(w) for w in words[:-1]) + f" or {words[-1]!r}"

    def check(fail: _v.Fail, value: Any, key: str) -> str:
        if value not in words:
            raise fail(key, f"must be {listed}, got {value!r}")
        return str(value)

    return check


def _integer(minimum: int) -> Check:
    def check(fail: _v.Fail, value: Any, key: str) -> int:
        return _v.toml_integer(fail, value, key, minimum)

    return check


def _nonnegative(fail: _v.Fail, value: Any, key: str) -> float:
    v = _v.toml_number(fail, value, key)
    if v < 0:
        raise fail(key, "must be >= 0")
    return v


def _below_one(fail: _v.Fail, value: Any, key: str) -> float:
    v = _v.toml_positive(fail, value, key)
    if v >= 1:
        raise fail(key, f"must be < 1, got {v}")
    return v


def _cutoff(fail: _v.Fail, value: Any, key: str) -> float:
    v = _v.toml_number(fail, value, key)
    if not 0 <= v < 1:
        raise fail(key, f"must be in [0, 1), got {v}")
    return v


def _closeness_target(fail: _v.Fail, value: Any, key: str) -> float:
    v = _v.toml_number(fail, value, key)
    if not 0 < v < 1:
        raise fail(key, f"must be in (0, 1) (an upper bound on P(sup ||ζ-ζ̂|| >= ε)), got {v}")
    return v


COUPLING_KINDS = ("none", "ring", "line", "grid", "entries")


def _coupling_kind(fail: _v.Fail, value: Any, key: str) -> str:
    if value not in COUPLING_KINDS:
        raise fail(key, f"unknown kind {value!r} (allowed: {', '.join(sorted(COUPLING_KINDS))})")
    return str(value)


# --------------------------------------------------------------------------- tables


@dataclass(frozen=True)
class Document(Table):
    """The file's top level."""

    model: Any = key()
    options: Any = key()
    subsystems: Any = key()
    network: Any = key()
    abstraction: Any = key()
    certificate: Any = key()
    spec: Any = key()
    simulation: Any = key()
    paper: Any = key()


@dataclass(frozen=True)
class ModelTable(Table):
    """``[model]``."""

    name: str | None = key(_text)
    description: str | None = key(_text)


@dataclass(frozen=True)
class OptionsTable(Table):
    """``[options]`` (``mu`` is checked against the number of subsystems)."""

    mode: str | None = key(_one_of(*MODE_NAMES))
    tau: float | None = key(_v.toml_positive, missing="(the sampling time)")
    time_unit: str | None = key(_short_text)
    mu: Any = key()


@dataclass(frozen=True)
class BoxTable(Table):
    """A box ``{ lower = [...], upper = [...] }``."""

    lower: Any = key(missing="")
    upper: Any = key(missing="")


@dataclass(frozen=True)
class TemplateSpecTable(Table):
    """``[subsystems.NAME.spec]``: the spec keys a template may set for itself."""

    safe: Any = key()
    target: Any = key()
    propositions: Any = key()


@dataclass(frozen=True)
class TemplateTable(Table):
    """``[subsystems.NAME]`` (its shapes are checked with n, m, p, q1, q2, n̂)."""

    A: Any = key(missing="")
    B: Any = key(missing="")
    C1: Any = key(missing="")
    C2: Any = key()
    D: Any = key()
    G: Any = key()
    b: Any = key()
    X: Any = key(missing="")
    X_hat: Any = key(missing="")
    x0: Any = key(missing="")
    x_hat0: Any = key()
    states: Any = key()
    abstraction: dict[str, Any] | None = key(_table)
    certificate: dict[str, Any] | None = key(_table)
    spec: dict[str, Any] | None = key(_table)


@dataclass(frozen=True)
class OverrideTable(Table):
    """``[[network.override]]``: ``index`` and any template key."""

    MERGES: ClassVar[type[Table] | None] = TemplateTable

    index: int | None = key(missing="")


@dataclass(frozen=True)
class MemberTable(Table):
    """An entry of ``network.members``."""

    template: Any = key()
    count: Any = key()


@dataclass(frozen=True)
class CouplingTable(Table):
    """``network.coupling``."""

    kind: str | None = key(_coupling_kind)
    weight: Any = key()
    shape: Any = key()
    entries: Any = key()


@dataclass(frozen=True)
class NetworkTable(Table):
    """``[network]``."""

    members: Any = key()
    coupling: Any = key()
    override: Any = key()


@dataclass(frozen=True)
class InputsTable(Table):
    """``abstraction.inputs`` (per axis of R^n̂)."""

    step: Any = key()
    max: Any = key()
    points: Any = key()


@dataclass(frozen=True)
class AbstractionTable(Table):
    """``[abstraction]`` (every key but ``cutoff`` is checked with n̂ and p)."""

    widths: Any = key()
    counts: Any = key()
    inputs: Any = key(missing="(the abstract input lattice)")
    noise_std: Any = key()
    R_tilde: Any = key()
    D_tilde: Any = key()
    W_hat: Any = key()
    w_points: Any = key()
    cutoff: float | None = key(_cutoff)


@dataclass(frozen=True)
class CertificateTable(Table):
    """``[certificate]`` (``M_bar``, ``K``, ``P`` and ``F`` are checked with n and m)."""

    kappa_tilde: float | None = key(_v.toml_positive)
    k_max: float | None = key(_v.toml_positive)
    pi: float | None = key(_v.toml_positive)
    kappa_bar: float | None = key(_below_one)
    M_bar: Any = key()
    K: Any = key()
    P: Any = key()
    F: Any = key()


@dataclass(frozen=True)
class TransitionTable(Table):
    """An entry of ``spec.transitions``."""

    from_: str | None = key(_string, missing="", toml="from")
    guard: str | None = key(_string, missing="")
    to: str | None = key(_string, missing="")


@dataclass(frozen=True)
class SpecTable(Table):
    """``[spec]`` (the boxes are checked per subsystem, on its q1 outputs)."""

    kind: str | None = key(_one_of("safety", "reach_avoid", "automaton"))
    safe: Any = key()
    target: Any = key()
    horizon: int | None = key(_integer(1), missing="(the horizon T_d in sampling steps)")
    eps: float | None = key(_v.toml_positive)
    closeness_target: float | None = key(_closeness_target)
    # kind = "automaton" only (docs/model-file.md#automaton-specifications); "formula" is
    # refused with the reason (no LTLf translator from PyPI alone)
    propositions: Any = key(group="automaton")
    states: Any = key(group="automaton")
    initial: Any = key(group="automaton")
    accepting: Any = key(group="automaton")
    transitions: Any = key(group="automaton")
    formula: Any = key(group="automaton")


@dataclass(frozen=True)
class SimulationTable(Table):
    """``[simulation]`` (``representative`` is checked against the number of subsystems)."""

    paths: int | None = key(_integer(1))
    seed: int | None = key(_integer(0))
    substeps: int | None = key(_integer(1))
    plot_paths: int | None = key(_integer(0))
    representative: int | None = key(_integer(0))


@dataclass(frozen=True)
class PaperTable(Table):
    """``[paper]``."""

    nu_hat_sup: float | None = key(_nonnegative)


# Every table, for the documentation test.
TABLES: tuple[type[Table], ...] = (
    Document,
    ModelTable,
    OptionsTable,
    TemplateTable,
    TemplateSpecTable,
    BoxTable,
    NetworkTable,
    MemberTable,
    CouplingTable,
    OverrideTable,
    AbstractionTable,
    InputsTable,
    CertificateTable,
    SpecTable,
    TransitionTable,
    SimulationTable,
    PaperTable,
)
