"""ctabs: compositional finite abstractions of continuous-time stochastic networks."""

import sys as _sys

from ctabs._core import __version__
from ctabs.abstraction.affine import build_affine_mdp
from ctabs.abstraction.grid import Grid
from ctabs.abstraction.mdp import FiniteMDP, ShiftStructure, build_mdp
from ctabs.app.modelfile import Model, load_model
from ctabs.app.pipeline import RunResult, check_model, export_model, export_prism, run, run_model
from ctabs.certificates import exact
from ctabs.certificates.closeness import (
    Closeness,
    KappaTildeResult,
    closeness_bound,
    epsilon_for_confidence,
    kappa_tilde_for_confidence,
)
from ctabs.certificates.composition import NetworkCertificate, check_con_1a, compose, con_1a_matrix
from ctabs.certificates.storage import StorageCertificate, synthesize_storage
from ctabs.control import automaton
from ctabs.control.refine import (
    AbstractController,
    Controller,
    Interface,
    load_controller,
    load_controllers,
)
from ctabs.control.synthesis import SynthesisResult, reach_avoid, safety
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
from ctabs.simulation.simulate import simulate_closed_loop
from ctabs.simulation.stats import clopper_pearson
from ctabs.systems import AffineSubsystem, Network

# The two public sub-modules keep their import paths (``import ctabs.exact``,
# ``from ctabs.automaton import DFA``) now that they live in sub-packages.
_sys.modules.setdefault("ctabs.exact", exact)
_sys.modules.setdefault("ctabs.automaton", automaton)

__all__ = [
    "__version__",
    "exact",
    "automaton",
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
    "build_affine_mdp",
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
    "Closeness",
    "closeness_bound",
    "epsilon_for_confidence",
    "kappa_tilde_for_confidence",
    "KappaTildeResult",
    "Model",
    "load_model",
    "RunResult",
    "run",
    "run_model",
    "check_model",
    "export_model",
    "export_prism",
    "AbstractController",
    "Controller",
    "Interface",
    "load_controller",
    "load_controllers",
    "simulate_closed_loop",
    "clopper_pearson",
]
