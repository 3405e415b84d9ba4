"""ctabs: compositional finite abstractions of continuous-time stochastic networks."""

from ctabs._core import __version__
from ctabs.closeness import (
    KappaTildeResult,
    closeness_bound,
    epsilon_for_confidence,
    kappa_tilde_for_confidence,
)
from ctabs.composition import NetworkCertificate, check_con_1a, compose, con_1a_matrix
from ctabs.exceptions import (
    CompositionError,
    ConditionError,
    CtabsError,
    InfeasibleError,
    InvalidArgumentError,
    MemoryLimitError,
    ModelFileError,
    SolverError,
)
from ctabs.grid import Grid
from ctabs.mdp import FiniteMDP, ShiftStructure, build_mdp
from ctabs.storage import StorageCertificate, synthesize_storage
from ctabs.synthesis import SynthesisResult, reach_avoid, safety
from ctabs.systems import AffineSubsystem, Network

__all__ = [
    "__version__",
    "CtabsError",
    "InvalidArgumentError",
    "MemoryLimitError",
    "ConditionError",
    "InfeasibleError",
    "SolverError",
    "CompositionError",
    "ModelFileError",
    "Grid",
    "FiniteMDP",
    "ShiftStructure",
    "build_mdp",
    "SynthesisResult",
    "safety",
    "reach_avoid",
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
