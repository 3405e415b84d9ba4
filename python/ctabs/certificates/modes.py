"""The two guarantee modes as strategy objects: one place for each mode's constant set.

ctabs computes every constant in one of two modes (docs/soundness.md, "The two modes in
one table"):

* ``"sound"`` (:class:`SoundMode`): the constants that hold. Gronwall factor
  ``φ = (1 − e^{−κ̂τ})/κ̂`` with the decay rate ``κ̂ = κ̃ − j/π`` Young's inequality
  leaves, ``ρ_ext(s) = L s``, the sound ψ, Kushner's ``κ_K = 1 − κ``, the exact law of
  the sampled error, and μ and X̄ chosen by the joint SDP.
* ``"paper"`` (:class:`PaperMode`): the constants exactly as the paper prints them
  (``τ e^{−κ̃τ}`` in place of φ, κ̃ in place of κ̂, the printed ρ_ext and ψ with η̄,
  ``κ_K = κ``, the case study's X̄ of ``Eq_22`` and μ_i = 1). They are *not* a
  guarantee; use them to compare with the paper.

The strings ``"sound"`` and ``"paper"`` stay the public spelling (API arguments,
``StorageCertificate.mode``, results.json, the CLI); :func:`mode_of` turns one into its
strategy object.

References
----------
The paper's ``Thm_3a`` (subsystem constants), ``Remark: Non-stochastic``, ``Eq_8a``,
``Eq_22`` (case study), ``Thm: Comp1`` (composition) and ``Thm_1a`` (Kushner's bound);
docs/soundness.md and docs/exact-law.md.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import ClassVar

from ctabs import _validation as _v
from ctabs.exceptions import ConditionError

__all__ = ["MODE_NAMES", "Mode", "PaperMode", "SoundMode", "mode_of"]

MODE_NAMES = ("sound", "paper")
"""The public spellings of the modes, the sound one first (the default)."""


@dataclass(frozen=True)
class Mode(abc.ABC):
    """The constant set of one mode (base of :class:`SoundMode` and :class:`PaperMode`).

    Attributes
    ----------
    name : {"sound", "paper"}
        The public spelling.
    guarantee : bool
        Whether the constants are a guarantee (sound mode only).
    exact_law : bool
        Whether the exact law of the sampled error (``method="gaussian"``) may be combined
        with the certificates; paper-mode constants are not a guarantee, so only Kushner's
        bound is offered there.
    pi_auto : bool
        Whether ``pi="auto"`` (the π minimizing ψ) is meaningful.
    unit_mu : bool
        Whether ``compose(mu=None)`` takes the case study's μ_i = 1 with the certificates'
        X̄ instead of choosing μ and X̄.
    stated_closeness : (str, str)
        The closeness ``(method, norm)`` the pipeline states its guarantee with.
    storage_words, network_words, guarantee_words : str
        The prefix of the assumptions text of a storage certificate, of a network
        certificate and of the pipeline's guarantee.
    """

    name: ClassVar[str]
    guarantee: ClassVar[bool]
    exact_law: ClassVar[bool]
    pi_auto: ClassVar[bool]
    unit_mu: ClassVar[bool]
    stated_closeness: ClassVar[tuple[str, str]]
    storage_words: ClassVar[str]
    network_words: ClassVar[str]
    guarantee_words: ClassVar[str]

    @property
    def other(self) -> Mode:
        """The other mode (results.json reports both)."""
        return PAPER if self.name == SOUND.name else SOUND

    @abc.abstractmethod
    def kappa_hat(self, kappa_tilde: float, j: int, pi: float) -> float:
        """The decay rate κ̂ left in the dissipation inequality after Young's inequality.

        Parameters
        ----------
        kappa_tilde : float
            κ̃, the decay rate of ``Con_1``.
        j : int
            Number of nonzero terms among ``B F``, ``D``, ``b`` (Young splits).
        pi : float
            Young's-inequality weight π > 0.

        Returns
        -------
        float

        Raises
        ------
        ConditionError
            With ``condition="kappa_hat>0"`` when κ̂ ≤ 0 (sound mode).
        """

    @abc.abstractmethod
    def gronwall_factor(self, kappa_hat: float, tau: float) -> float:
        """The factor φ multiplying the one-period offsets of ``Thm_3a``.

        Parameters
        ----------
        kappa_hat : float
            κ̂ from :meth:`kappa_hat` (equal to κ̃ in paper mode).
        tau : float
            Sampling time τ > 0.

        Returns
        -------
        float
        """

    @abc.abstractmethod
    def rho_psi(
        self,
        *,
        L: float,
        phi: float,
        noise: float,
        bterm: float,
        delta: float,
        r_term: float,
        d_term: float,
        eta: tuple[float, float, float],
    ) -> tuple[float, float]:
        """The gain of ``ρ_ext(s) = rho_gain·s`` and the offset ψ of ``eq:V_dec``.

        Parameters
        ----------
        L : float
            The Lipschitz constant of the storage function (``ASM: 1``), γ(s) = L s.
        phi : float
            The Gronwall factor from :meth:`gronwall_factor`.
        noise : float
            ``tr(GᵀM̄G)``.
        bterm : float
            ``π bᵀM̄b``.
        delta : float
            The quantization bound δ.
        r_term : float
            ``‖R̃‖_F``.
        d_term : float
            ``‖D̃‖₂·max_{ŵ∈Ŵ}‖ŵ‖``.
        eta : (float, float, float)
            The paper's splitting constants η̄, η̄', η̄'' (paper mode only).

        Returns
        -------
        rho_gain, psi : float
        """

    @abc.abstractmethod
    def default_X_bar(self, invertible_c2: bool) -> str:
        """How ``Eq_8a``'s X̄ is chosen when none is given: ``"sdp"`` or ``"paper"``
        (the case study's ``Eq_22``, which needs an invertible C2)."""

    @abc.abstractmethod
    def kushner_kappa(self, kappa: float) -> float:
        """κ_K of Kushner's bound (``Thm_1a``) for a network contraction factor κ."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


@dataclass(frozen=True, repr=False)
class SoundMode(Mode):
    """The sound constants (docs/soundness.md, "The sound constants").

    ``κ̂ = κ̃ − j/π > 0``, ``φ = (1 − e^{−κ̂τ})/κ̂``, ``ρ_ext(s) = L s``,
    ``ψ = φ(π bᵀM̄b + tr GᵀM̄G) + L(δ + ‖R̃‖_F + ‖D̃‖·max‖ŵ‖)`` and ``κ_K = 1 − κ``.

    References
    ----------
    ``Thm_3a`` (the constants it states, corrected), ``Thm_1a`` (Kushner's bound);
    docs/soundness.md, docs/exact-law.md.
    """

    name: ClassVar[str] = "sound"
    guarantee: ClassVar[bool] = True
    exact_law: ClassVar[bool] = True
    pi_auto: ClassVar[bool] = True
    unit_mu: ClassVar[bool] = False
    stated_closeness: ClassVar[tuple[str, str]] = ("best", "inf")
    storage_words: ClassVar[str] = "sound: "
    network_words: ClassVar[str] = "sound: "
    guarantee_words: ClassVar[str] = ""

    def kappa_hat(self, kappa_tilde: float, j: int, pi: float) -> float:
        kh = kappa_tilde - j / pi
        if kh <= 0:
            raise ConditionError(
                f"κ̂ = κ̃ − j/π = {kappa_tilde:.6g} − {j}/{pi:.6g} = {kh:.6g} must be > 0 "
                f"(Young's inequality leaves j/π of the decay rate); raise kappa_tilde or pi",
                condition="kappa_hat>0",
            )
        return kh

    def gronwall_factor(self, kappa_hat: float, tau: float) -> float:
        return -math.expm1(-kappa_hat * tau) / kappa_hat

    def rho_psi(
        self,
        *,
        L: float,
        phi: float,
        noise: float,
        bterm: float,
        delta: float,
        r_term: float,
        d_term: float,
        eta: tuple[float, float, float],
    ) -> tuple[float, float]:
        psi = phi * (bterm + noise) + L * (delta + r_term + d_term)
        return L, psi

    def default_X_bar(self, invertible_c2: bool) -> str:
        return "sdp"

    def kushner_kappa(self, kappa: float) -> float:
        # Kushner's bounds are stated for E[V'] − V ≤ −κ_K V + ψ̂
        return 1.0 - kappa


@dataclass(frozen=True, repr=False)
class PaperMode(Mode):
    """The paper's printed constants, NOT a guarantee (docs/soundness.md, "Where the
    printed derivation fails").

    ``κ̂ = κ̃``, ``φ = τ e^{−κ̃τ}``, the printed ρ_ext and ψ with the splitting constants
    η̄, η̄', η̄'', ``κ_K = κ``, X̄ of the case study (``Eq_22``) and μ_i = 1.

    References
    ----------
    ``Thm_3a`` and the text after it, ``Remark: Non-stochastic``, ``Eq_22``, ``Thm_1a``.
    """

    name: ClassVar[str] = "paper"
    guarantee: ClassVar[bool] = False
    exact_law: ClassVar[bool] = False
    pi_auto: ClassVar[bool] = False
    unit_mu: ClassVar[bool] = True
    stated_closeness: ClassVar[tuple[str, str]] = ("kushner", "2")
    storage_words: ClassVar[str] = (
        "PAPER MODE: the paper's printed constants, NOT a guarantee (docs/soundness.md: "
        "Gronwall factor, dropped Young terms); "
    )
    network_words: ClassVar[str] = (
        "PAPER MODE (printed constants, NOT a guarantee, docs/soundness.md): "
    )
    guarantee_words: ClassVar[str] = "PAPER MODE — NOT A GUARANTEE (docs/soundness.md). "

    def kappa_hat(self, kappa_tilde: float, j: int, pi: float) -> float:
        # the paper drops the (1/π) S terms of Young's inequality
        return kappa_tilde

    def gronwall_factor(self, kappa_hat: float, tau: float) -> float:
        return tau * math.exp(-kappa_hat * tau)

    def rho_psi(
        self,
        *,
        L: float,
        phi: float,
        noise: float,
        bterm: float,
        delta: float,
        r_term: float,
        d_term: float,
        eta: tuple[float, float, float],
    ) -> tuple[float, float]:
        e1, e2, e3 = eta
        base = phi * (noise + bterm)
        if delta == 0 and r_term == 0 and d_term == 0:
            # Remark Non-stochastic: ρ_ext = γ, ψ = e^{−κ̃τ}τ(GᵀM̄G + π‖√M̄b‖²).
            return L, base
        if delta == 0:
            # Remark Non-stochastic, the discrete-time system Σ̃.
            rho = L * (1 + e1) * (1 + e2)
            psi = base + L * (1 + 1 / e1) * r_term + L * (1 + e1) * (1 + 1 / e2) * d_term
            return rho, psi
        # after Thm_3a (with e^{−κ̃τ}: the printed e^{−κ̄τ} contradicts its own proof)
        rho = L * (1 + 1 / e1) * (1 + e2) * (1 + e3)
        psi = (
            base
            + L * (1 + e1) * delta
            + L * (1 + 1 / e1) * (1 + 1 / e2) * r_term
            + L * (1 + 1 / e1) * (1 + e2) * (1 + 1 / e3) * d_term
        )
        return rho, psi

    def default_X_bar(self, invertible_c2: bool) -> str:
        return "paper" if invertible_c2 else "sdp"

    def kushner_kappa(self, kappa: float) -> float:
        # as printed (docs/soundness.md, item 3; invisible in the case study, κ = 0.5)
        return kappa


SOUND = SoundMode()
PAPER = PaperMode()
_BY_NAME: dict[str, Mode] = {SOUND.name: SOUND, PAPER.name: PAPER}


def mode_of(mode: str | Mode) -> Mode:
    """The strategy object of a mode.

    Parameters
    ----------
    mode : {"sound", "paper"} or Mode

    Returns
    -------
    Mode
        :class:`SoundMode` or :class:`PaperMode` (one shared instance each).

    Raises
    ------
    InvalidArgumentError
        ``mode`` is not one of the names (the message names the argument ``mode``).
    """
    if isinstance(mode, Mode):
        return mode
    return _BY_NAME[_v.choice(mode, "mode", MODE_NAMES)]
