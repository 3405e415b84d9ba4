"""The product synthesis of ctabs.control.automaton against Storm: the product MDP exported state by
state, ``Pmax=? [F<=k "accept"]`` compared with the values at every step k, to 1e-9.

Storm's model checks one fixed labelling, so the product needs one valuation per state:

* with ε = 0 the labels have no UNKNOWN state (TRUE inside the closed box, FALSE outside);
* with ε > 0 the pessimistic fixed labelling of the sequencing specification (A and B
  FALSE where UNKNOWN, C TRUE where UNKNOWN) equals the three-valued minimum. Why: the
  states' languages are nested, L(failed) ⊆ L(toA) ⊆ L(toB) ⊆ L(done) (a trace accepted
  from toA visits A and then B while avoiding C, so it is accepted from toB as well; every
  trace is accepted from done, none from failed). The value of the product game is
  monotone in the language of the automaton state (by induction over the steps: the
  minimum over successor sets is monotone, and each δ(·, v) preserves inclusion), and
  at every pattern of three-valued labels the pessimistic valuation leads to the
  successor with the smallest language: from toA, C UNKNOWN gives failed (the smallest),
  else A UNKNOWN gives toA ⊆ toB; the same for toB with B; done and failed are absorbing.
  So the minimum over the allowed successors is attained at the pessimistic one, state by
  state and step by step, and the two products have the same values.

Accepting states are absorbing (done --true--> done), so "in an accepting state at T"
and "reaches one within T" (Storm's ``F<=k``) are the same event.
"""

from __future__ import annotations

import ctabs
import numpy as np
import pytest
import stormpy
import stormpy.datastructures
import stormpy.models
from ctabs.control.automaton import DFA, Proposition, product_mdp, robust_labels, synthesize
from test_storm import to_storm

TOL = 1e-9


def storm_values(model, k: int) -> np.ndarray:
    prop = stormpy.parse_properties(f'Pmax=? [F<={k} "accept"]')[0]
    res = stormpy.model_checking(model, prop, only_initial_states=False)
    return np.array(res.get_value_vector())


def sequencing() -> DFA:
    A = Proposition("A", [2.0, 2.0], [3.0, 3.0])
    B = Proposition("B", [0.0, 2.0], [1.0, 3.0])
    C = Proposition("C", [1.3, 0.0], [1.7, 1.9])
    return DFA(
        [A, B, C],
        ["toA", "toB", "done", "failed"],
        "toA",
        ["done"],
        [
            ("toA", "C", "failed"),
            ("toA", "!C & A", "toB"),
            ("toA", "!C & !A", "toA"),
            ("toB", "C", "failed"),
            ("toB", "!C & B", "done"),
            ("toB", "!C & !B", "toB"),
            ("done", "true", "done"),
            ("failed", "true", "failed"),
        ],
    )


CASES = [
    # (name, counts, inputs, noise_std)
    ("gauss", [12, 12], [[0, 0], [0.25, 0], [-0.25, 0], [0, 0.25], [0, -0.25]], [0.2, 0.15]),
    ("mixed", [10, 10], [[0, 0], [0.3, 0.3], [-0.3, 0], [0, 0.3], [0, -0.3]], [0.25, 0.0]),
]


@pytest.mark.parametrize("name,counts,inputs,noise", CASES, ids=[c[0] for c in CASES])
@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_product_matches_storm(name, counts, inputs, noise, eps):
    grid = ctabs.Grid([0.0, 0.0], [3.0, 3.0], counts=counts)
    mdp = ctabs.build_mdp(grid, np.array(inputs, float), noise_std=noise, cutoff=1e-14)
    dfa = sequencing()
    labels = robust_labels(dfa, grid.centers(), eps, n_states=mdp.n_states, sink=mdp.sink)
    T = 12
    res = synthesize(mdp, dfa, labels, T)
    unknown = labels.unknown[:-1]  # the sink is UNKNOWN by construction
    assert unknown.any() == (eps > 0), "ε > 0 must exercise UNKNOWN labels, ε = 0 none"
    # pessimistic where UNKNOWN (with ε = 0: the sink only, where it gives "failed" from
    # toA and toB, the minimum, as the three-valued labels do)
    val = labels.fixed({"A": False, "B": False, "C": True}, dfa.proposition_names)
    prod, accept = product_mdp(mdp, dfa, val)
    model = to_storm(prod, {"accept": accept})
    nq = dfa.n_states
    for k in (1, 2, 5, T):
        sv = storm_values(model, k).reshape(mdp.n_states, nq)
        np.testing.assert_allclose(res.values[T - k], sv, rtol=0, atol=TOL)
    # and the values are not trivial: some states are won, some lost, some in between
    v0 = res.values[0]
    assert v0.max() > 0.9 and v0.min() == 0.0 and np.any((v0 > 0.05) & (v0 < 0.95))


def test_pessimistic_labelling_is_the_minimum_only_for_monotone_specs():
    """The argument of the module docstring needs the language order: here an UNKNOWN A
    may lead to the losing state ``trap``, and the "pessimistic" A = FALSE picks the better
    successor, so the fixed-label product over-estimates the sound three-valued minimum
    (which is therefore strictly smaller somewhere)."""
    grid = ctabs.Grid([0.0, 0.0], [3.0, 3.0], counts=[10, 10])
    mdp = ctabs.build_mdp(
        grid, np.array([[0, 0], [0.3, 0], [0, 0.3], [-0.3, 0]], float), noise_std=[0.2, 0.2]
    )
    A = Proposition("A", [1.0, 1.0], [2.0, 2.0])
    S = Proposition("S", [0.1, 0.1], [2.9, 2.9])
    dfa = DFA(
        [A, S],
        ["ok", "trap"],
        "ok",
        ["ok"],
        [("ok", "S & !A", "ok"), ("ok", "!S | A", "trap"), ("trap", "true", "trap")],
    )
    labels = robust_labels(dfa, grid.centers(), 0.15, n_states=mdp.n_states, sink=mdp.sink)
    res = synthesize(mdp, dfa, labels, 6)
    val = labels.fixed({"A": False, "S": True}, dfa.proposition_names)
    # "ok" is not absorbing here: compare the values of the fixed-label product directly
    prod, _ = product_mdp(mdp, dfa, val)
    safe = np.tile(dfa.accepting, mdp.n_states)
    optimistic = ctabs.safety(prod, safe, 6).values[0].reshape(mdp.n_states, 2)
    assert np.all(optimistic >= res.values[0] - 1e-12)
    assert np.max(optimistic - res.values[0]) > 0.1
