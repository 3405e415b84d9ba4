"""The public names of ``ctabs`` and the import paths of its public sub-modules, which the
package layout (ctabs.certificates, ctabs.abstraction, ctabs.control, ctabs.simulation,
ctabs.app) must not change."""

from __future__ import annotations

import importlib
import subprocess
import sys

import ctabs


def test_every_public_name_is_importable_from_the_top_level() -> None:
    assert len(set(ctabs.__all__)) == len(ctabs.__all__)
    for name in ctabs.__all__:
        assert getattr(ctabs, name) is not None, name


def test_public_submodules_keep_their_import_paths() -> None:
    # in a fresh interpreter, so no earlier import of the sub-packages helps
    code = (
        "import ctabs.exact, ctabs.automaton\n"
        "from ctabs.automaton import DFA\n"
        "from ctabs.exact import ErrorLaw\n"
        "import ctabs\n"
        "assert ctabs.exact is ctabs.certificates.exact\n"
        "assert ctabs.automaton is ctabs.control.automaton\n"
        "assert DFA is ctabs.control.automaton.DFA\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_subpackages_hold_the_paper_concepts() -> None:
    where = {
        "synthesize_storage": "ctabs.certificates.storage",
        "compose": "ctabs.certificates.composition",
        "closeness_bound": "ctabs.certificates.closeness",
        "Grid": "ctabs.abstraction.grid",
        "build_mdp": "ctabs.abstraction.mdp",
        "safety": "ctabs.control.synthesis",
        "Controller": "ctabs.control.refine",
        "simulate_closed_loop": "ctabs.simulation.simulate",
        "run_model": "ctabs.app.pipeline",
        "load_model": "ctabs.app.modelfile",
    }
    for name, module in where.items():
        assert getattr(importlib.import_module(module), name) is getattr(ctabs, name), name
