"""ctabs: compositional finite abstractions of continuous-time stochastic networks."""

from ctabs._core import __version__
from ctabs.closeness import (
    KappaTildeResult,
    closeness_bound,
    epsilon_for_confidence,
    kappa_tilde_for_confidence,
)
from ctabs.composition import NetworkCertificate, check_con_1a, compose, con_1a_matrix
from ctabs.storage import StorageCertificate, synthesize_storage
from ctabs.systems import AffineSubsystem, Network

__all__ = [
    "__version__",
    "AffineSubsystem",
    "Network",
    "StorageCertificate",
    "synthesize_storage",
    "NetworkCertificate",
    "compose",
    "con_1a_matrix",
    "check_con_1a",
    "closeness_bound",
    "epsilon_for_confidence",
    "kappa_tilde_for_confidence",
    "KappaTildeResult",
]
