"""Automaton specifications (ctabs.control.automaton): the guard grammar, determinism and
completeness, robust labels, the three-valued product synthesis against an independent
game-tree computation, safety and reach-avoid as special cases of the existing engines,
the model file's ``kind = "automaton"`` (bad input names its key), and the end-to-end
guarantee against a closed-loop Monte Carlo on examples/sequencing.toml."""

from __future__ import annotations

import copy
import itertools
import tomllib
from pathlib import Path

import ctabs
import numpy as np
import pytest
from ctabs.control.automaton import (
    DFA,
    Labels,
    Proposition,
    parse_guard,
    robust_labels,
    synthesize,
)
from ctabs.control.automaton import _evaluate as evaluate_guard
from ctabs.control.automaton import _valuation_bits as valuation_bits
from hypothesis import given, settings
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "sequencing.toml"


# ----------------------------------------------------------------------- guards


@pytest.mark.parametrize(
    "text,truth",
    [
        ("a", lambda a, b, c: a),
        ("!a", lambda a, b, c: not a),
        ("a & b | c", lambda a, b, c: (a and b) or c),
        ("a | b & c", lambda a, b, c: a or (b and c)),
        ("!(a | b) & c", lambda a, b, c: (not (a or b)) and c),
        ("!!a & !b", lambda a, b, c: a and not b),
        ("(a)|((b))", lambda a, b, c: a or b),
        ("true", lambda a, b, c: True),
        ("false | c", lambda a, b, c: c),
        ("!true", lambda a, b, c: False),
    ],
)
def test_guard_truth_tables(text, truth):
    g = parse_guard(text, ["a", "b", "c"])
    bits = valuation_bits(3)
    got = evaluate_guard(g, bits)
    want = [truth(*map(bool, row)) for row in bits]
    assert got.tolist() == want


@pytest.mark.parametrize(
    "text,why",
    [
        ("a & ", "end"),
        ("a b", "unexpected 'b'"),
        ("(a | b", "not closed"),
        ("a)", "unexpected ')'"),
        ("d", "unknown proposition 'd'"),
        ("a && b", "unexpected '&'"),
        ("a + b", "unexpected '+'"),
        ("__import__('os')", "at position 11"),
        ("", "end"),
        ("!" * 5000 + "a", "nested"),  # refused, not a RecursionError
        ("(" * 150 + "a" + ")" * 150, "nested"),
    ],
)
def test_guard_errors_name_the_guard(text, why):
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        parse_guard(text, ["a", "b", "c"], "transitions[2] guard")
    assert e.value.argument == "transitions[2] guard"
    assert "transitions[2] guard" in str(e.value) and why in str(e.value)


_TOKENS = ["a", "b", "c", "!", "&", "|", "(", ")", "true", "false", " "]
_PYTHON = {"!": " not ", "&": " and ", "|": " or ", "true": " True ", "false": " False "}


@settings(max_examples=400, deadline=None)
@given(st.lists(st.sampled_from(_TOKENS), min_size=1, max_size=14))
def test_guard_parser_against_python_on_random_strings(tokens):
    """Random token strings: the parser either refuses with InvalidArgumentError or gives
    the truth table of the same formula read by Python's own parser (``!``, ``&``, ``|``
    have the precedence of ``not``, ``and``, ``or``). The oracle only: ctabs never
    evaluates guard text as code."""
    text = " ".join(tokens)
    try:
        g = parse_guard(text, ["a", "b", "c"])
    except ctabs.InvalidArgumentError:
        return
    py = " ".join(_PYTHON.get(t, t) for t in tokens).strip()
    code = compile(py, "<guard>", "eval")  # the token alphabet holds no other names
    bits = valuation_bits(3)
    env = [dict(zip("abc", map(bool, r), strict=True)) for r in bits]
    want = [bool(eval(code, {"__builtins__": {}}, e)) for e in env]
    assert evaluate_guard(g, bits).tolist() == want


# ----------------------------------------------------------------------- DFA


def _props(*names, subsystem=None):
    return [Proposition(n, [0.0], [1.0], subsystem) for n in names]


def test_dfa_nondeterministic_names_both_transitions_and_the_valuation():
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        DFA(
            _props("a", "b"),
            ["s", "t"],
            "s",
            ["t"],
            [("s", "a", "t"), ("s", "b", "s"), ("s", "!a & !b", "s"), ("t", "true", "t")],
        )
    msg = str(e.value)
    assert "not deterministic" in msg and "transitions[0]" in msg and "transitions[1]" in msg
    assert "a=true, b=true" in msg


def test_dfa_incomplete_names_state_and_valuation():
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        DFA(_props("a", "b"), ["s"], "s", ["s"], [("s", "a | b", "s")])
    assert e.value.argument == "transitions"
    assert "state 's'" in str(e.value) and "a=false, b=false" in str(e.value)


@pytest.mark.parametrize(
    "kwargs,arg,why",
    [
        ({"initial": "x"}, "initial", "'x' is not a state"),
        ({"accepting": ["y"]}, "accepting", "'y' is not a state"),
        ({"states": ["s", "s"]}, "states", "appears twice"),
        ({"transitions": [("s", "true", "z")]}, "transitions", "target 'z'"),
        ({"propositions": _props("a", "a")}, "propositions", "defined twice"),
    ],
)
def test_dfa_bad_arguments(kwargs, arg, why):
    base = {
        "propositions": _props("a"),
        "states": ["s"],
        "initial": "s",
        "accepting": ["s"],
        "transitions": [("s", "true", "s")],
    }
    base.update(kwargs)
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        DFA(**base)
    assert e.value.argument == arg and why in str(e.value)


def test_proposition_spanning_two_subsystems_is_refused_by_name():
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        Proposition("near", [0.0], [1.0], subsystem=[0, 1])
    assert "'near'" in str(e.value) and "spans subsystems [0, 1]" in str(e.value)
    # an automaton whose propositions are on two subsystems' outputs, too
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        DFA(
            [Proposition("a", [0.0], [1.0], 0), Proposition("b", [0.0], [1.0], 1)],
            ["s"],
            "s",
            ["s"],
            [("s", "true", "s")],
        )
    assert "'b'" in str(e.value) and "subsystem 1" in str(e.value)


# ----------------------------------------------------------------------- labels


def test_robust_labels_against_the_distance_to_the_box():
    """TRUE iff the closed ε-box (∞-norm) lies in the box: all of its 2**d corners do
    (boxes are convex); FALSE iff it misses the box: the ∞-distance from ζ̂ to the box
    exceeds ε."""
    rng = np.random.default_rng(3)
    lo, hi = np.array([-0.4, 0.1, 0.0]), np.array([0.7, 0.6, 0.2])
    p = Proposition("P", lo, hi)
    dfa = DFA([p], ["s"], "s", ["s"], [("s", "true", "s")])
    y = rng.uniform(-1.5, 1.5, size=(4000, 3))
    # points exactly on the inflated / deflated faces
    y[:4] = [[-0.4 + 0.1, 0.35, 0.1], [0.7 + 0.1, 0.35, 0.1], [-0.5, 0.35, 0.1], [0.6, 0.5, 0.1]]
    for eps in (0.0, 0.1, 0.3):
        lab = robust_labels(dfa, y, eps)
        corners = np.array(list(itertools.product([-eps, eps], repeat=3)))
        inside = np.all([np.all((y + c >= lo) & (y + c <= hi), axis=1) for c in corners], axis=0)
        dist = np.max(np.maximum(np.maximum(lo - y, y - hi), 0.0), axis=1)
        miss = dist > eps
        true = lab.may_true[:, 0] & ~lab.may_false[:, 0]
        false = lab.may_false[:, 0] & ~lab.may_true[:, 0]
        assert true.tolist() == inside.tolist()
        assert false.tolist() == miss.tolist()
        if eps == 0.0:
            assert not lab.unknown.any()
        else:
            assert lab.unknown.any()


def test_sink_is_unknown_for_every_proposition():
    dfa = DFA(_props("a", "b"), ["s"], "s", ["s"], [("s", "true", "s")])
    lab = robust_labels(dfa, np.array([[0.5], [3.0]]), 0.1, n_states=3, sink=2)
    assert lab.unknown[2].all()
    assert not lab.unknown[:2].any()


# ----------------------------------------------------------------------- special cases


def _masks_deflated(y, box, eps):
    lo, hi = box
    return np.append(np.all((y >= np.asarray(lo) + eps) & (y <= np.asarray(hi) - eps), 1), False)


def _start_values(res, dfa):
    """values_k(x) = min over δ(q0, L(x)) of V_k(x, ·), every step k."""
    cons = res.labels.consistent(len(dfa.propositions))
    succ = dfa.delta[dfa.initial]
    return np.stack([np.where(cons, v[:, succ], np.inf).min(axis=1) for v in res.values])


MDP_CASES = [
    ("2d-gauss", dict(noise_std=[0.2, 0.15])),
    ("2d-mixed", dict(noise_std=[0.25, 0.0])),
    (
        "2d-internal",
        dict(
            noise_std=[0.2, 0.2],
            D_tilde=np.array([[0.5], [0.0]]),
            w_points=np.array([[-0.2], [0.0], [0.3]]),
        ),
    ),
]


@pytest.mark.parametrize("name,kw", MDP_CASES, ids=[c[0] for c in MDP_CASES])
@pytest.mark.parametrize("engine", ["sparse", "structured"])
def test_safety_and_reach_avoid_are_special_cases(name, kw, engine):
    grid = ctabs.Grid([0.0, 0.0], [4.0, 4.0], counts=[16, 16])
    inputs = np.array([[0, 0], [0.25, 0], [0, 0.25], [-0.25, 0], [0, -0.25]], float)
    mdp = ctabs.build_mdp(grid, inputs, **kw)
    y = grid.centers()
    safe_box, target_box = ([0.5, 0.5], [3.5, 3.5]), ([2.5, 2.5], [3.4, 3.4])
    S, G = Proposition("S", *safe_box), Proposition("G", *target_box)
    T = 9
    for eps in (0.0, 0.15):
        s_mask = _masks_deflated(y, safe_box, eps)
        g_mask = _masks_deflated(y, target_box, eps)
        for dfa, ref in (
            (DFA.safety(S), ctabs.safety(mdp, s_mask, T, engine=engine)),
            (DFA.reach_avoid(G, S), ctabs.reach_avoid(mdp, g_mask, s_mask, T, engine=engine)),
        ):
            lab = robust_labels(dfa, y, eps, n_states=mdp.n_states, sink=mdp.sink)
            res = synthesize(mdp, dfa, lab, T)
            got = _start_values(res, dfa)
            np.testing.assert_allclose(got, ref.values, rtol=0, atol=1e-12)
            assert np.array_equal(res.initial_values(), got[0])
            assert 0.0 < ref.values[0].max() and ref.values[0].min() == 0.0


def test_structured_mdp_without_kernel_is_refused():
    grid = ctabs.Grid([0.0], [1.0], counts=[8])
    mdp = ctabs.build_mdp(grid, np.array([[0.0]]), noise_std=[0.1], materialize=False)
    dfa = DFA.safety(Proposition("S", [0.2], [0.8]))
    lab = robust_labels(dfa, grid.centers(), 0.0, n_states=mdp.n_states, sink=mdp.sink)
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        synthesize(mdp, dfa, lab, 3)
    assert e.value.argument == "mdp" and "materialize=True" in str(e.value)


def test_labels_of_the_wrong_shape_are_refused():
    grid = ctabs.Grid([0.0], [1.0], counts=[8])
    mdp = ctabs.build_mdp(grid, np.array([[0.0]]), noise_std=[0.1])
    dfa = DFA.safety(Proposition("S", [0.2], [0.8]))
    lab = robust_labels(dfa, grid.centers(), 0.0)  # no sink row
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        synthesize(mdp, dfa, lab, 3)
    assert e.value.argument == "labels"


# ----------------------------------------------------------------------- brute force


def _tiny_mdp(n_w: int, seed: int):
    """3 states and a sink (3), 2 inputs, n_w internal inputs; random rows, some mass to
    the sink."""
    rng = np.random.default_rng(seed)
    rows = []
    for _s in range(3):
        for _u in range(2):
            for _w in range(n_w):
                p = rng.dirichlet(np.ones(4)) * rng.uniform(0.7, 1.0)
                p[3] += 1.0 - p.sum()
                rows.append(p)
    rows += [np.array([0, 0, 0, 1.0])] * n_w
    P = np.array(rows)
    indptr = np.arange(0, P.size + 1, 4)
    indices = np.tile(np.arange(4), P.shape[0])
    rg = np.array([0, 2 * n_w, 4 * n_w, 6 * n_w, 7 * n_w])
    mdp = ctabs.FiniteMDP.from_csr(indptr, indices, P.ravel(), rg, n_internal=n_w, sink=3)
    return mdp, P


def _delta_by_hand(q: str, a: bool, c: bool) -> str:
    """Enter A, then leave it, never touching C: the guards written out in Python."""
    if q in ("done", "bad"):
        return q
    if c:
        return "bad"
    if q == "q0":
        return "q1" if a else "q0"
    return "q1" if a else "done"


@pytest.mark.parametrize("n_w,seed", [(1, 0), (1, 1), (2, 2)])
def test_three_valued_min_against_a_game_tree(n_w, seed):
    """The product values against the game played on the tree of full histories: at each
    step the controller picks u (max), the adversary ŵ (min), the MDP the successor, and
    then the adversary a valuation among those the three-valued labels of the successor
    allow (min); the automaton state is recomputed from the whole valuation history with
    the hand-written δ. Nothing is shared with ctabs.control.automaton but the labels' meaning."""
    mdp, P = _tiny_mdp(n_w, seed)
    dfa = DFA(
        [Proposition("A", [0.0], [1.0]), Proposition("C", [0.0], [1.0])],
        ["q0", "q1", "done", "bad"],
        "q0",
        ["done"],
        [
            ("q0", "C", "bad"),
            ("q0", "!C & A", "q1"),
            ("q0", "!C & !A", "q0"),
            ("q1", "C", "bad"),
            ("q1", "!C & A", "q1"),
            ("q1", "!C & !A", "done"),
            ("done", "true", "done"),
            ("bad", "true", "bad"),
        ],
    )
    # (may A hold, may A fail, may C hold, may C fail) per state; the sink all UNKNOWN
    allowed = {
        0: {"A": [False], "C": [False]},
        1: {"A": [True, False], "C": [True, False]},
        2: {"A": [True], "C": [False]},
        3: {"A": [True, False], "C": [True, False]},
    }
    mt = np.array([[True in allowed[s][p] for p in "AC"] for s in range(4)])
    mf = np.array([[False in allowed[s][p] for p in "AC"] for s in range(4)])
    labels = Labels(mt, mf)
    T = 3
    res = synthesize(mdp, dfa, labels, T)

    def run(vals):
        q = "q0"
        for a, c in vals:
            q = _delta_by_hand(q, a, c)
        return q

    def game(k, x, vals):
        if k == T:
            return 1.0 if run(vals) == "done" else 0.0
        best = -1.0
        for u in range(2):
            worst = 2.0
            for w in range(n_w):
                row = P[(x * 2 + u) * n_w + w] if x < 3 else P[6 * n_w + w]
                tot = 0.0
                for x2 in range(4):
                    if row[x2] == 0.0:
                        continue
                    tot += row[x2] * min(
                        game(k + 1, x2, (*vals, (a, c)))
                        for a in allowed[x2]["A"]
                        for c in allowed[x2]["C"]
                    )
                worst = min(worst, tot)
            best = max(best, worst)
            if x == 3:
                break  # the sink has one input
        return best

    for x0 in range(4):
        want = min(game(0, x0, ((a, c),)) for a in allowed[x0]["A"] for c in allowed[x0]["C"])
        assert res.initial_values()[x0] == pytest.approx(want, abs=1e-12)
    assert 0.0 < res.initial_values()[:3].max() < 1.0


def test_policy_attains_the_values():
    """Evaluating the returned policy (fixed inputs, worst ŵ and worst allowed valuation)
    gives the optimal values back: the policy is optimal, not only the values."""
    mdp, P = _tiny_mdp(2, 5)
    dfa = DFA.reach_avoid(Proposition("G", [0.0], [1.0]), Proposition("S", [0.0], [1.0]))
    mt = np.array([[False, True], [True, True], [True, False], [True, True]])
    mf = np.array([[True, True], [True, False], [False, True], [True, True]])
    labels = Labels(mt, mf)
    T = 4
    res = synthesize(mdp, dfa, labels, T)
    cons = labels.consistent(2)
    V = np.broadcast_to(dfa.accepting.astype(float), (4, 3)).copy()
    K = mdp.to_scipy()[0].toarray()
    for k in range(T - 1, -1, -1):
        W = np.array(
            [
                [min(V[x, dfa.delta[q, v]] for v in np.flatnonzero(cons[x])) for q in range(3)]
                for x in range(4)
            ]
        )
        Vn = np.zeros_like(V)
        for x in range(4):
            for q in range(3):
                u = int(res.policy[k, x, q])
                first = mdp.row_groups[x] + u * 2
                Vn[x, q] = min(K[first + w] @ W[:, q] for w in range(2))
        V = Vn
        np.testing.assert_allclose(V, res.values[k], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------- model file


def _example() -> dict:
    with open(EXAMPLE, "rb") as f:
        return tomllib.load(f)


def _bad(mutate) -> ctabs.ModelFileError:
    data = copy.deepcopy(_example())
    mutate(data)
    with pytest.raises(ctabs.ModelFileError) as e:
        ctabs.app.modelfile.parse_model(data, "seq.toml")
    return e.value


def _set(path, value):
    def f(d):
        t = d
        for k in path[:-1]:
            t = t[k]
        t[path[-1]] = value

    return f


def _del(path):
    def f(d):
        t = d
        for k in path[:-1]:
            t = t[k]
        del t[path[-1]]

    return f


TRANS = ["spec", "transitions"]


@pytest.mark.parametrize(
    "mutate,key,why",
    [
        (_del(["spec", "states"]), "spec.states", "missing"),
        (_del(["spec", "propositions"]), "spec.propositions", "missing"),
        (_set(["spec", "initial"], "nowhere"), "spec.initial", "'nowhere' is not a state"),
        (_set(["spec", "accepting"], ["toA", "zz"]), "spec.accepting", "'zz' is not a state"),
        (_set(["spec", "states"], []), "spec.states", "non-empty"),
        (
            lambda d: d["spec"]["transitions"][1].update(guard="!C & (A"),
            "spec.transitions[1].guard",
            "not closed",
        ),
        (
            lambda d: d["spec"]["transitions"][1].update(guard="!C & D"),
            "spec.transitions[1].guard",
            "unknown proposition 'D'",
        ),
        (
            lambda d: d["spec"]["transitions"][2].update(guard="A"),
            "spec.transitions[2]",
            "not deterministic",
        ),
        (lambda d: d["spec"]["transitions"].pop(2), "spec.transitions", "not complete"),
        (
            lambda d: d["spec"]["transitions"][0].update(to="elsewhere"),
            "spec.transitions[0].to",
            "target 'elsewhere' is not a state",
        ),
        (
            lambda d: d["spec"]["transitions"][0].pop("guard"),
            "spec.transitions[0].guard",
            "missing",
        ),
        (
            lambda d: d["spec"]["transitions"][0].update(when="x"),
            "spec.transitions[0].when",
            "unknown key",
        ),
        (
            _set(["spec", "propositions", "A"], {"lower": [0, 0, 0, 0], "upper": [1, 1, 1, 1]}),
            "spec.propositions.A",
            "spans the outputs of 2 subsystems",
        ),
        (
            _set(["spec", "propositions", "A"], {"lower": [0.0], "upper": [1.0]}),
            "spec.propositions.A.lower",
            "",
        ),
        (
            _set(["spec", "propositions", "true"], {"lower": [0, 0], "upper": [1, 1]}),
            "spec.propositions.true",
            "identifier",
        ),
        (_set(["spec", "formula"], "F (A & F B)"), "spec.formula", "LTLf"),
        (
            _set(["spec", "safe"], {"lower": [-1, -1], "upper": [1, 1]}),
            "spec.safe",
            "not used with kind = 'automaton'",
        ),
        (_set(["spec", "kind"], "ltl"), "spec.kind", "'automaton'"),
        (
            lambda d: d["spec"].update(kind="safety", safe={"lower": [-1, -1], "upper": [1, 1]}),
            "spec.accepting",
            "only used with kind = 'automaton'",
        ),
        (
            lambda d: d["subsystems"]["mass"].update(
                spec={"propositions": {"B": {"lower": [1.0, 0.0], "upper": [0.0, 1.0]}}}
            ),
            "subsystems.mass.spec.propositions.B",
            "lower > upper",
        ),
    ],
)
def test_bad_automaton_model_files_name_the_key(mutate, key, why):
    err = _bad(mutate)
    assert err.key == key, str(err)
    assert key in str(err) and why in str(err)


def test_template_overrides_a_proposition():
    data = _example()
    data["subsystems"]["mass"]["spec"] = {
        "propositions": {"A": {"lower": [0.3, 0.3]}}  # upper from [spec.propositions]
    }
    m = ctabs.app.modelfile.parse_model(data, "seq.toml")
    box = m.subsystems[0].propositions["A"]
    assert box.lower.tolist() == [0.3, 0.3] and box.upper.tolist() == [1.0, 1.0]


# ----------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def sequencing_run():
    m = ctabs.load_model(EXAMPLE)
    return m, ctabs.run_model(m, simulate=True, paths=4000, seed=5)


def test_sequencing_guarantee_is_sound_against_monte_carlo(sequencing_run):
    """The concrete acceptance estimate (closed loop, refined controllers, the automaton
    driven by the concrete outputs at every kτ) with its 95 % Clopper–Pearson interval:
    the lower end is at least the sound end-to-end guarantee."""
    m, r = sequencing_run
    g = r.data["guarantee"]
    mc = r.data["monte_carlo"]
    assert g["kind"] == "automaton" and g["mode"] == "sound"
    assert g["p_abs_rule"].startswith("product")  # D̃ = 0: the abstractions decouple
    assert "robust" in g["automaton_labels"] and "∞-norm" in g["automaton_labels"]
    assert "automaton labels robust at ε" in g["assumptions"]
    e2e = g["end_to_end_lower"]
    assert e2e == pytest.approx(max(0.0, g["p_abs"] - g["closeness_bound"]), abs=0)
    assert e2e > 0.9  # not vacuous
    lo, _hi = mc["concrete_spec"]["ci95"]
    assert lo >= e2e
    # the abstraction's labels allowed the concrete valuation on (at least) the close paths
    assert mc["abstract_spec"]["successes"] >= mc["closeness"]["successes"] - (
        4000 - mc["concrete_spec"]["successes"]
    )


def test_sequencing_results_keep_existing_keys(sequencing_run):
    m, r = sequencing_run
    d = r.data
    for k in ("eps", "p_abs", "closeness_bound", "closeness_method", "end_to_end_lower"):
        assert k in d["guarantee"]
    c = d["classes"][0]
    aut = c["automaton"]
    assert aut["states"] == ["toA", "toB", "done", "failed"]
    assert aut["policy_shape"] == [40, 41 * 41 + 1, 4]
    # the robust labels at ε are strictly smaller than the exact ones
    for name, p in aut["propositions"].items():
        assert p["cells_unknown"] > 0, name
    assert d["model"]["spec"]["automaton"]["initial"] == "toA"


def test_robust_labels_lower_the_value_on_the_example(sequencing_run):
    """The value with exact labels (ε = 0) is at least the robust one at every state, and
    strictly larger somewhere: the labels matter."""
    m, r = sequencing_run
    eps = r.data["guarantee"]["eps"]
    sub = m.subsystems[0]
    grid = ctabs.Grid(sub.X_hat.lower, sub.X_hat.upper, widths=sub.abstraction.widths)
    mdp = ctabs.build_mdp(
        grid, sub.abstraction.inputs, noise_std=sub.abstraction.noise_std, cutoff=1e-12
    )
    dfa = ctabs.control.automaton.dfa_of(m.spec.automaton, sub.propositions)
    y = grid.centers() @ sub.C1.T
    v = {}
    for e in (0.0, eps):
        lab = robust_labels(dfa, y, e, n_states=mdp.n_states, sink=mdp.sink)
        v[e] = synthesize(mdp, dfa, lab, m.spec.horizon, keep="initial").initial_values()
    assert np.all(v[0.0] >= v[eps] - 1e-12)
    assert np.max(v[0.0] - v[eps]) > 0.5


def _corridor(paths: int) -> ctabs.Model:
    """One point mass that must run along the thin corridor K (|y| <= 0.004) to B at its
    end: the abstraction's y is deterministic (noise on x only) and stays at 0, but the
    concrete y wanders by its noise (G = 0.03) around it, well within any closeness ε and
    often outside K."""
    d = _example()
    d["network"] = {"members": [{"template": "mass", "count": 1}]}
    d["subsystems"]["mass"]["x0"] = [-0.8, 0.0]
    d["abstraction"]["noise_std"] = [0.02, 0.0]
    d["simulation"]["paths"] = paths
    d["spec"].update(
        horizon=20,
        states=["run", "done", "bad"],
        initial="run",
        accepting=["done"],
        transitions=[
            {"from": "run", "guard": "B", "to": "done"},
            {"from": "run", "guard": "!B & K", "to": "run"},
            {"from": "run", "guard": "!B & !K", "to": "bad"},
            {"from": "done", "guard": "true", "to": "done"},
            {"from": "bad", "guard": "true", "to": "bad"},
        ],
        propositions={
            "K": {"lower": [-1.0, -0.004], "upper": [1.0, 0.004]},
            "B": {"lower": [0.6, -0.004], "upper": [1.0, 0.004]},
        },
    )
    return ctabs.app.modelfile.parse_model(d, "corridor.toml")


def test_negative_control_exact_labels_overclaim(monkeypatch):
    """Sized negative control: the same pipeline with the labels taken exactly on the
    abstraction (ε = 0 instead of the closeness ε) claims P_abs − P_close ≈ 1 on the
    corridor, and the closed-loop Monte Carlo (2000 paths) contradicts it by far (the
    concrete run stays in K about 3 % of the time). With the robust labels the claim is 0
    (K is thinner than 2ε: never robustly TRUE), which the Monte Carlo does not contradict."""
    m = _corridor(2000)
    robust = ctabs.run_model(m, paths=2000, seed=3).data
    g, mc = robust["guarantee"], robust["monte_carlo"]
    assert g["p_abs"] == 0.0 and g["end_to_end_lower"] == 0.0
    assert mc["concrete_spec"]["ci95"][0] >= g["end_to_end_lower"]

    import ctabs.control.automaton as aut

    original = aut.solve_model_class

    def exact_labels(mdp, y, automaton, props, eps, T, inputs):
        return original(mdp, y, automaton, props, 0.0, T, inputs)

    monkeypatch.setattr(aut, "solve_model_class", exact_labels)
    naive = ctabs.run_model(m, paths=2000, seed=3).data
    g, mc = naive["guarantee"], naive["monte_carlo"]
    assert g["eps"] == robust["guarantee"]["eps"]
    assert g["end_to_end_lower"] > 0.99
    # the concrete outputs stay ε-close on every path: the closeness bound is not the issue
    assert mc["closeness"]["successes"] == mc["paths"]
    assert mc["concrete_spec"]["ci95"][1] < 0.1 < g["end_to_end_lower"]


def test_cli_runs_an_automaton_model(tmp_path, capsys):
    from ctabs.app.cli import main

    out = tmp_path / "seq"
    rc = main(["run", str(EXAMPLE), "--out", str(out), "--paths", "300", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "robust labels at ε" in text and "automaton labels robust at ε" in text
    import json

    d = json.loads((out / "results.json").read_text())
    assert d["guarantee"]["kind"] == "automaton"
    report = (out / "report.md").read_text()
    assert "is accepted by its automaton" in report
    assert (out / "fig_automaton_plane.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the saved controllers load back with their automaton-state policies
    ctrl = ctabs.load_controllers(out / "controllers")[0]
    assert ctrl.abstract.policy.shape == (40, 41 * 41 + 1, 4)
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        ctrl.abstract_input(0, np.array([0.0, -0.8]))
    assert e.value.argument == "q"
    assert ctrl.abstract_input(0, np.array([0.0, -0.8]), 0).shape == (2,)


def test_export_refuses_automaton_models(tmp_path):
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        ctabs.export_model(ctabs.load_model(EXAMPLE), tmp_path)
    assert e.value.argument == "model" and "product_mdp" in str(e.value)
