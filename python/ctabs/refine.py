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

from dataclasses import dataclass
from typing import Any

import numpy as np

from ctabs.exceptions import InvalidArgumentError

__all__ = ["AbstractController", "Interface"]


@dataclass
class AbstractController:
    """A time-varying policy on the finite MDP of one subsystem.

    Parameters
    ----------
    grid : ctabs.Grid
        The quantization Π of ``X̂`` (cell centres are the abstract states).
    inputs : ndarray, (n_u, n)
        Abstract input shifts ν̂ (state dimension, ``time-discretized``).
    policy : ndarray of int, (T, n_cells + 1)
        Input index per step and state (the sink is the last state).
    noise_std : ndarray, (n,), optional
        Per-axis standard deviation of ``R̃ς`` (diagonal ``R̃``); None for R̃ = 0.
    D_tilde : ndarray, (n, p), optional
        Internal-input matrix of the abstraction; None for D̃ = 0.
    """

    grid: Any
    inputs: np.ndarray
    policy: np.ndarray
    noise_std: np.ndarray | None = None
    D_tilde: np.ndarray | None = None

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

    def centres(self, index: np.ndarray) -> np.ndarray:
        """Cell centres of flat indices inside the grid."""
        c = np.asarray(self.grid.center_of(index.reshape(-1)), dtype=float)
        return c.reshape(*index.shape, self.n)

    def quantize(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Π of the points: ``(values, index, in_grid)``.

        Outside ``X̂`` the MDP goes to the sink; the simulation keeps the unquantized
        point there (the abstraction's guarantee no longer covers that run).
        """
        idx = self.state_index(points)
        inside = idx < self.grid.n_cells
        out = points.copy()
        if np.any(inside):
            out[inside] = self.centres(idx[inside])
        return out, idx, inside

    def abstract_input(self, k: int, index: np.ndarray) -> np.ndarray:
        """ν̂(k) for states ``index`` (any shape); beyond the horizon the smallest input."""
        if k >= self.horizon:
            u = np.zeros(index.shape, dtype=np.int64)
        else:
            u = np.asarray(self.policy[k], dtype=np.int64)[index]
        return self.inputs[u]


@dataclass
class Interface:
    """The interface map ``Eq_405a`` of one subsystem (with the feedback F, docs/method.md §8).

    Parameters
    ----------
    K : ndarray, (m, n)
        Feedback gain of ``Con_1``.
    P : ndarray, (n, n)
        Storage-function matrix of ``Eq_7a``.
    Q : ndarray, (m, n)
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
        for name, arr, shape in (
            ("P", self.P, (n, n)),
            ("Q", self.Q, (m, n)),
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
