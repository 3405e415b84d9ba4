"""The exceptions ctabs raises.

Every error ctabs raises on purpose is a :class:`CtabsError`. Subclasses say what kind
of thing went wrong; their messages name the argument, file key or condition and the
numbers involved.
"""

from __future__ import annotations

__all__ = [
    "CtabsError",
    "InvalidArgumentError",
    "MemoryLimitError",
    "ConditionError",
    "InfeasibleError",
    "SolverError",
    "CompositionError",
    "ModelFileError",
]


class CtabsError(Exception):
    """Base class of every error raised by ctabs."""


class InvalidArgumentError(CtabsError, ValueError):
    """An argument has the wrong shape, type or value.

    Attributes
    ----------
    argument : str or None
        The name of the offending argument, as the caller spelled it.
    """

    def __init__(self, message: str, argument: str | None = None) -> None:
        super().__init__(message)
        self.argument = argument


class MemoryLimitError(CtabsError, MemoryError):
    """A computation would need more memory than the limit allows.

    Attributes
    ----------
    estimate_bytes, limit_bytes : int
        The estimated need and the limit in force.
    """

    def __init__(self, message: str, estimate_bytes: int = 0, limit_bytes: int = 0) -> None:
        super().__init__(message)
        self.estimate_bytes = estimate_bytes
        self.limit_bytes = limit_bytes


class ConditionError(CtabsError):
    """A mathematical condition of the method does not hold.

    Attributes
    ----------
    condition : str
        The paper's name of the condition (``"Con_1"``, ``"Con_2"``, ``"Eq_8a"``,
        ``"Con_1a"``, ``"kappa<1"``, ...).
    """

    def __init__(self, message: str, condition: str = "") -> None:
        super().__init__(message)
        self.condition = condition


class InfeasibleError(ConditionError):
    """An LMI has no solution (the solver proved infeasibility)."""


class SolverError(CtabsError):
    """The solver did not return an optimal answer, or its answer failed the a posteriori
    check."""


class CompositionError(ConditionError):
    """The compositionality condition (Con_1a, Con_2a or Con111) fails.

    Attributes
    ----------
    max_eigenvalue : float or None
        Largest eigenvalue (or a sound upper bound of it) of the Con_1a matrix.
    """

    def __init__(
        self, message: str, condition: str = "Con_1a", max_eigenvalue: float | None = None
    ) -> None:
        super().__init__(message, condition)
        self.max_eigenvalue = max_eigenvalue


class ModelFileError(CtabsError, ValueError):
    """A model file is malformed.

    Attributes
    ----------
    path : str
        The file.
    key : str
        The dotted key that is wrong (``"subsystems[0].A"``, ``"spec.horizon"``).
    """

    def __init__(self, message: str, path: str = "", key: str = "") -> None:
        super().__init__(message)
        self.path = path
        self.key = key
