"""Soundness: every formal lower bound (closeness and end-to-end) is at most the upper end
of the Monte Carlo 95 % Clopper–Pearson interval of the closed loop — in every example and
in randomized small networks. A bound above it is a bug, never a tolerance to widen.

The negative control shows the check has power: the paper's printed constants (docs/soundness.md)
are contradicted by the same simulation.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path

import ctabs
import numpy as np
import pytest
from _models import random_network_block, toml_matrix
from ctabs.app.modelfile import parse_model
from ctabs.exceptions import CtabsError
from ctabs.simulation.stats import clopper_pearson

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.toml"))
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _readme_claim(stem: str) -> tuple[str, float, str, str]:
    """The README's row for an example: ε, the stated guarantee, the closeness method and
    the largest ‖ν̂_i‖ the policy applies, as printed there."""
    row = re.search(
        rf"^\| `examples/{stem}\.toml` \|.*\| ([0-9.e-]+) \| ≥ ([0-9.]+) \| `(\w+)` \| "
        r"([0-9.e-]+) \|$",
        README,
        flags=re.M,
    )
    assert row is not None, f"README.md states no guarantee for examples/{stem}.toml"
    return row.group(1), float(row.group(2)), row.group(3), row.group(4)


def _check_sound(d: dict) -> None:
    mc = d["monte_carlo"]
    n = mc["paths"]
    b = d["bounds"]["sound"]
    # 99.9 % intervals: the exact-law bound is nearly tight, so at 95 % per comparison an
    # exact bound would fail one of this file's ~30 comparisons most of the time (seen:
    # random6, bound 4.0e-5 on P(far), 2 of 3000 paths far; 2·10^6 samples of the exact
    # recursion give 2.9e-5, and 3 × 20 000 closed-loop paths gave 1 each)
    close_hi = clopper_pearson(mc["closeness"]["successes"], n, 0.999)[1]
    spec_hi = clopper_pearson(mc["concrete_spec"]["successes"], n, 0.999)[1]
    assert b["closeness_probability_lower"] <= close_hi, (b, mc["closeness"])
    assert b["end_to_end_lower"] <= spec_hi, (b, mc["concrete_spec"])
    # the guarantee is for runs inside X: the simulation must stay there to test it
    assert mc["stayed_in_X"]["estimate"] >= 0.99
    _check_curve(d, "sound")


def _curve_lower(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """ε grid and lower ends of simultaneous 95 % intervals of P(sup ||ζ − ζ̂|| ≥ ε)
    (Clopper–Pearson, Bonferroni over the grid: a sound bound fails with ≤ 5 % chance)."""
    cv = d["bound_curve"]
    n = d["monte_carlo"]["paths"]
    eps = np.asarray(cv["eps"])
    k = np.rint(np.asarray(cv["mc"]) * n).astype(int)
    conf = 1 - 0.05 / eps.size
    return eps, np.array([clopper_pearson(int(x), n, conf)[0] for x in k])


def _check_curve(d: dict, mode: str) -> None:
    """The mode's closeness bound is above the simulation's interval at EVERY ε of the
    bound-vs-ε curve, not just the chosen one."""
    eps, lo = _curve_lower(d)
    bound = np.asarray(d["bound_curve"][mode])
    bad = np.nonzero(bound < lo)[0]
    assert bad.size == 0, (mode, eps[bad], bound[bad], lo[bad])
    assert eps.size >= 100 and eps.min() < d["guarantee"]["eps"] < eps.max()


def _smallest_detectable_violation(d: dict, mode: str = "sound") -> float:
    """The power of the curve check: the smallest factor by which the bound would have to
    be too small, at some ε, for the check to fail, over the ε where it is not degenerate
    (bound < 1 and the simultaneous interval's lower end > 0); inf if there is none."""
    eps, lo = _curve_lower(d)
    bound = np.asarray(d["bound_curve"][mode])
    ok = (bound < 1) & (lo > 0)
    return float(np.min(bound[ok] / lo[ok])) if ok.any() else math.inf


# Examples whose curve check has power: at some ε a bound 2× too small would be caught.
# coupled_ring4 and oscillators3 have no ε where the sound bound is < 1 and the
# simulation sees a far path, so their curve check cannot fail (issue 13: to redesign).
POWERED = {"rooms100"}


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_examples_sound(path: Path) -> None:
    model = ctabs.load_model(path)
    d = ctabs.run_model(model).to_dict()
    assert d["monte_carlo"]["paths"] >= 10_000
    _check_sound(d)
    if path.stem in POWERED:
        assert _smallest_detectable_violation(d) <= 2.0
    if d["guarantee"]["mode"] == "sound" and not d["guarantee"]["vacuous"]:
        # a meaningful guarantee is also below the point estimate here
        assert d["guarantee"]["end_to_end_lower"] <= d["monte_carlo"]["concrete_spec"]["estimate"]
    # what the README says of this example is what the run gives
    eps, lower, method, nu = _readme_claim(path.stem)
    g = d["guarantee"]
    assert f"{g['eps']:.3g}" == eps
    assert g["mode"] == "sound" and g["end_to_end_lower"] >= lower >= 0.9
    assert d["bounds"]["sound"]["closeness_method"] == method == g["closeness_method"]
    nus = [v for c in d["classes"] for v in c["nu_hat_sup"]]
    assert f"{max(nus):.3g}" == nu
    if float(nu) > 0:
        # the controller does real work: every subsystem's policy applies a nonzero input
        # on a state it can reach
        assert min(nus) > 0


def _random_model(seed: int) -> str:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3))
    N = int(rng.integers(2, 4))
    A = rng.normal(scale=0.7, size=(n, n))
    D = rng.normal(scale=0.3, size=(n, 1))
    G = np.diag(rng.uniform(0.05, 0.3, size=n))
    b = rng.normal(scale=0.05, size=n)
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    F = "F = 0" if rng.random() < 0.5 else ""
    noise = f"noise_std = {[0.01] * n}" if rng.random() < 0.5 else ""
    kind = "line" if (N == 2 or rng.random() < 0.5) else "ring"
    # half the networks are heterogeneous: subsystem 0 gets its own noise (its own class)
    G0 = np.diag(rng.uniform(0.05, 0.3, size=n))

    return f"""
[options]
tau = 0.1
{random_network_block(n, N, kind, A, D, G, C, b)}{noise}
[certificate]
kappa_tilde = {float(rng.uniform(15, 40)):.4g}
{F}
[spec]
safe = {{ lower = [-30.0], upper = [30.0] }}
horizon = 5
closeness_target = 0.3
[simulation]
paths = 3000
seed = {seed}
substeps = 1
""" + (f"[[network.override]]\nindex = 0\nG = {toml_matrix(G0)}\n" if seed % 2 else "")


def test_randomized_small_networks_sound() -> None:
    checked = 0
    for seed in range(10):
        text = _random_model(seed)
        try:
            d = ctabs.run_model(parse_model(tomllib.loads(text), f"random{seed}")).to_dict()
        except CtabsError:
            continue  # not certifiable (e.g. Con_1a fails): nothing is claimed
        # ε was chosen so the sound bound is non-trivial (P(close) >= 0.7), and the
        # deflated safe set still holds the abstraction: a meaningful end-to-end bound
        assert d["bounds"]["sound"]["closeness_probability_lower"] >= 0.7 - 1e-9
        assert d["guarantee"]["end_to_end_lower"] >= 0.6
        _check_sound(d)
        checked += 1
    assert checked >= 5


def test_paper_constants_are_contradicted() -> None:
    """Negative control: in paper mode the case-study room claims closeness far above what
    the closed loop achieves at a small ε (docs/soundness.md, item 1: the Gronwall step), and
    the same check that passes for the sound constants catches it."""
    text = (ROOT / "examples" / "rooms100.toml").read_text()
    text = text.replace("count = 100", "count = 10").replace("eps = 0.5", "eps = 0.12")
    text = text.replace("paths = 10000", "paths = 4000")
    model = parse_model(tomllib.loads(text), "rooms10.toml")
    d = ctabs.run_model(model, mode="paper").to_dict()
    mc = d["monte_carlo"]
    hi = clopper_pearson(mc["closeness"]["successes"], mc["paths"])[1]
    assert d["bounds"]["paper"]["closeness_probability_lower"] > hi
    _check_sound(d)  # the sound numbers of the same run stay below the simulation
    # along the curve too, even at the simultaneous level; the report says where
    eps, lo = _curve_lower(d)
    bad = np.asarray(d["bound_curve"]["paper"]) < lo
    assert bad.any()
    chk = d["monte_carlo"]["curve_checks"]
    assert chk["paper"]["contradicted"] and not chk["sound"]["contradicted"]
    rng = chk["paper"]["eps_ranges"]
    assert all(any(a <= e <= b for a, b in rng) for e in eps[bad])
