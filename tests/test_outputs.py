"""What a run gives users first: figures (inputs, target band, plot_paths, time units),
report.md without raw Python containers, provenance in results.json, `ctabs --version`,
honest messages with --no-simulation, logging levels, short reprs, and the API
conventions (csr_array, AffineSubsystem defaults and from_statespace, Clopper–Pearson)."""

from __future__ import annotations

import hashlib
import importlib.metadata as md
import json
import platform
import re
from types import SimpleNamespace

import ctabs
import matplotlib
import numpy as np
import pytest
from ctabs.app.modelfile import load_model
from ctabs.simulation.stats import clopper_pearson
from scipy.stats import beta
from test_cli import SMALL, _ctabs

matplotlib.use("Agg", force=True)

REACH = SMALL.replace(
    "horizon = 5",
    'kind = "reach_avoid"\ntarget = { lower = [20.1], upper = [20.9] }\nhorizon = 5',
).replace("tau = 0.1", 'tau = 0.1\ntime_unit = "min"')


def _write(tmp_path, text, name="m.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


# --------------------------------------------------------------------------- figures


@pytest.fixture
def captured(monkeypatch):
    """Every figure ctabs saves, as {file name: figure} (the figures stay open)."""
    from matplotlib.figure import Figure

    figs = {}
    real = Figure.savefig

    def savefig(self, fname, *a, **kw):
        figs[str(fname).rsplit("/", 1)[-1]] = self
        return real(self, fname, *a, **kw)

    monkeypatch.setattr(Figure, "savefig", savefig)
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "close", lambda *a, **k: None)
    return figs


def test_figures(tmp_path, captured):
    plot_paths = 7
    text = REACH.replace("plot_paths = 5", f"plot_paths = {plot_paths}").replace(
        "paths = 300", "paths = 120"
    )
    model = load_model(_write(tmp_path, text))
    res = ctabs.run_model(model)
    from ctabs.app.report import write_figures

    out = write_figures(res, model, tmp_path)
    assert set(out) >= {"trajectories", "inputs", "closeness"}
    # inputs: one path per recorded realization, the interface's ν at each sub-step
    fin = captured["fig_inputs.png"]
    ax = fin.axes[0]
    paths = [ln for ln in ax.lines if ln.get_drawstyle().startswith("steps")]
    assert len(paths) == plot_paths
    nu = res.simulation.record_nu
    assert nu.shape == (plot_paths, 5 * 2, 1)
    np.testing.assert_array_equal(paths[0].get_ydata()[:-1], nu[0, :, 0])
    assert ax.get_xlabel() == "t [min]"
    # the recorded ν is the refined controller's input at the recorded states: at the
    # first sub-step of step k it is Eq_405a at t = kτ with the recorded ξ(kτ), ξ̂(k)
    c = res.controller_of(res.simulation.record_index)
    xi = res.simulation.record_xi[:, ::2]  # sampling instants (substeps = 2)
    xh = res.simulation.record_x_hat
    # ring coupling: ν also has H (w(kτ) − ŵ(k)) − H w(kτ) = −H ŵ(k), which needs the
    # neighbours' abstract states; at k = 0 they all start from the same ξ̂(0)
    w_hat0 = 2 * (xh[:, 0] @ c.interface.P.T)  # two ring neighbours, M entries 1
    np.testing.assert_allclose(nu[:, 0], c(0, xi[:, 0], xh[:, 0], w_hat=w_hat0), rtol=1e-12, atol=0)
    # trajectories: the target band of reach-avoid, time in minutes
    ft = captured["fig_trajectories.png"]
    _, labels = ft.axes[0].get_legend_handles_labels()
    assert "target set" in labels and "safe set" in labels
    assert ft.axes[0].get_xlabel() == "t [min]"
    # realizations: the lines over the fine time grid (not the ε lines of axhline)
    n_traj = [ln for ln in ft.axes[0].lines if len(ln.get_xdata()) == 5 * 2 + 1]
    assert len(n_traj) == plot_paths
    # closeness: plot_paths realizations, not 50
    fc = captured["fig_closeness.png"]
    real = [ln for ln in fc.axes[0].lines if ln.get_marker() == "."]
    assert len(real) == plot_paths
    assert fc.axes[0].get_xlabel() == "t = kτ [min]"


def test_time_unit_is_checked(tmp_path):
    bad = _write(tmp_path, SMALL.replace("tau = 0.1", "tau = 0.1\ntime_unit = 3"))
    with pytest.raises(ctabs.ModelFileError, match="options.time_unit"):
        load_model(bad)
    m = load_model(_write(tmp_path, SMALL, "ok.toml"))
    assert m.time_unit is None


# --------------------------------------------------------------------------- report, json


def test_report_json_and_messages(tmp_path):
    f = _write(tmp_path, SMALL)
    r = _ctabs("run", str(f), "--out", str(tmp_path / "o"), "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    report = (tmp_path / "o" / "report.md").read_text()
    # no Python reprs of dicts, lists or strings in lists
    for pat in (r"\{'", r"\['", r"\[\[", r"': ", r"\[\d[^\]]*\], \[", r"array\("):
        assert not re.search(pat, report), (pat, re.search(pat, report))
    assert "deflated safe box [20.3, 20.7]" in report
    assert "grid of 21 cells on X̂ = [20, 21]" in report
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    pv = res["provenance"]
    assert pv["ctabs"] == ctabs.__version__
    assert pv["model_sha256"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert pv["seed"] == 9 and pv["platform"] == platform.platform()
    for d in ("numpy", "scipy", "cvxpy", "clarabel"):
        assert pv["dependencies"][d] == md.version(d)
    assert "fig_inputs.png" in report and "fig_trajectories.png" in report
    # --no-simulation: no figures, and the message does not claim any
    r = _ctabs(
        "run", str(f), "--out", str(tmp_path / "n"), "--no-simulation", "--quiet", cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert "no figures" in r.stdout and "and figures" not in r.stdout
    assert not list((tmp_path / "n").glob("*.png"))
    assert json.loads((tmp_path / "n" / "results.json").read_text())["provenance"]["seed"] is None
    assert "## Figures" not in (tmp_path / "n" / "report.md").read_text()


def test_version_and_log_levels(tmp_path):
    r = _ctabs("--version", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == f"ctabs {ctabs.__version__}"
    coupled = SMALL.replace(
        "noise_std = [0.02]",
        "noise_std = [0.02]\nD_tilde = [[0.01]]\nW_hat = { lower = [40.0], upper = [42.0] }",
    )
    f = _write(tmp_path, coupled)
    # the note about internal inputs is an INFO record: shown by default, hidden by -q
    r = _ctabs("export", str(f), str(tmp_path / "a"), cwd=tmp_path)
    assert r.returncode == 0 and "ctabs: INFO: class 0 has internal inputs" in r.stderr
    r = _ctabs("-v", "export", str(f), str(tmp_path / "c"), cwd=tmp_path)
    assert r.returncode == 0 and "ctabs: DEBUG: class 0: 22 states" in r.stderr
    for args in (["-q", "export"], ["export", "-q"], ["export", "--quiet"]):
        r = _ctabs(*args, str(f), str(tmp_path / "b"), cwd=tmp_path)
        assert r.returncode == 0 and r.stderr == "", (args, r.stderr)


def test_reprs_stay_short(tmp_path):
    m = load_model("examples/rooms100.toml")
    assert len(repr(m)) < 1024 and "rooms100" in repr(m) and "N=100" in repr(m)
    small = load_model(_write(tmp_path, SMALL))
    res = ctabs.run_model(small, paths=50)
    assert len(repr(res)) < 1024 and "small" in repr(res)
    assert len(repr(res.controller(0))) < 1024
    assert len(repr(res.simulation)) < 1024 and "paths=50" in repr(res.simulation)
    assert len(repr(m.subsystems[0])) < 1024


# --------------------------------------------------------------------------- conventions


def test_clopper_pearson_contains_the_beta_quantile_interval():
    rng = np.random.default_rng(0)
    cases = [(0, 1), (1, 1), (0, 10), (10, 10), (3, 10), (299, 300), (1, 300)]
    cases += [(int(k), int(n)) for n in rng.integers(1, 5000, 30) for k in [rng.integers(0, n)]]
    for k, n in cases:
        for conf in (0.9, 0.95, 0.999):
            a = 1 - conf
            lo = 0.0 if k == 0 else beta.ppf(a / 2, k, n - k + 1)
            hi = 1.0 if k == n else beta.ppf(1 - a / 2, k + 1, n - k)
            got = clopper_pearson(k, n, conf)
            # never narrower than the exact interval; wider only by the root finder's
            # tolerance (brentq, xtol 2e-12) applied once more outwards
            assert got[0] <= lo and got[1] >= hi, (k, n, conf, got, (lo, hi))
            assert lo - got[0] <= 5e-12 and got[1] - hi <= 5e-12, (k, n, conf)
    assert clopper_pearson(0, 7)[0] == 0.0 and clopper_pearson(7, 7)[1] == 1.0


def test_to_scipy_is_a_csr_array():
    import scipy.sparse as sp

    mdp = ctabs.build_mdp(ctabs.Grid([0], [1], counts=[5]), [[0.0]], noise_std=[0.1])
    A, rg = mdp.to_scipy()
    assert isinstance(A, sp.csr_array) and A.shape == (mdp.n_choices, mdp.n_states)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, rtol=0, atol=1e-12)


def test_affine_subsystem_defaults():
    s = ctabs.AffineSubsystem([[-1.0, 0.2], [0.0, -2.0]], np.eye(2), G=[[0.1], [0.2]])
    np.testing.assert_array_equal(s.C1, np.eye(2))
    assert s.C2.shape == (0, 2) and s.D.shape == (2, 0)
    np.testing.assert_array_equal(s.b, [0.0, 0.0])
    det = ctabs.AffineSubsystem([[-1.0, 0.2], [0.0, -2.0]], np.eye(2), G=0)
    assert det.G.shape == (2, 1) and not det.G.any()
    with pytest.raises(ctabs.InvalidArgumentError, match="G") as e:
        ctabs.AffineSubsystem([[-1.0]], [[1.0]])
    assert e.value.argument == "G"
    # the same subsystem as a model file without C2, D, b
    m = load_model("examples/rooms100.toml").subsystems[0]
    full = ctabs.AffineSubsystem(m.A, m.B, m.C1, m.C2, m.D, m.G, m.b)
    assert full == ctabs.AffineSubsystem(m.A, m.B, C1=m.C1, C2=m.C2, D=m.D, G=m.G, b=m.b)


def test_from_statespace_of_python_control():
    import control

    A = [[-1.0, 1.0], [0.0, -3.0]]
    sys_c = control.ss(A, [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]])
    s = ctabs.AffineSubsystem.from_statespace(sys_c, G=[[0.1], [0.0]])
    np.testing.assert_array_equal(s.A, sys_c.A)
    np.testing.assert_array_equal(s.B, sys_c.B)
    np.testing.assert_array_equal(s.C1, sys_c.C)
    assert s.p == 0 and s.q2 == 0
    with pytest.raises(ctabs.InvalidArgumentError, match="discrete-time") as e:
        ctabs.AffineSubsystem.from_statespace(
            control.ss(A, [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], 0.1), G=0
        )
    assert e.value.argument == "sys"
    with pytest.raises(ctabs.InvalidArgumentError, match="feedthrough") as e:
        ctabs.AffineSubsystem.from_statespace(
            control.ss(A, [[0.0], [1.0]], [[1.0, 0.0]], [[2.0]]), G=0
        )
    assert e.value.argument == "sys"


def test_from_statespace():
    A = np.array([[-1.0, 1.0], [0.0, -3.0]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    ss = SimpleNamespace(A=A, B=B, C=C, D=np.zeros((1, 1)), dt=0)
    s = ctabs.AffineSubsystem.from_statespace(ss, G=[[0.1], [0.0]], D=[[0.5], [0.0]])
    np.testing.assert_array_equal(s.A, A)
    np.testing.assert_array_equal(s.B, B)
    np.testing.assert_array_equal(s.C1, C)
    np.testing.assert_array_equal(s.D, [[0.5], [0.0]])  # the internal input, not ss.D
    assert s.q2 == 0 and s.p == 1
    for bad, words in (
        (SimpleNamespace(A=A, B=B, C=C, D=np.ones((1, 1)), dt=0), "feedthrough"),
        (SimpleNamespace(A=A, B=B, C=C, D=np.zeros((1, 1)), dt=0.1), "discrete-time"),
        (SimpleNamespace(A=A, B=B, C=C), "has no D"),
    ):
        with pytest.raises(ctabs.InvalidArgumentError, match=words) as e:
            ctabs.AffineSubsystem.from_statespace(bad, G=0)
        assert e.value.argument == "sys"
