"""Controllers as artifacts: a run's refined controllers are reachable from the
RunResult, written to controllers/ by `ctabs run`, and `ctabs.load_controller` gives them
back so that a re-simulation with the loaded controllers reproduces the run exactly."""

from __future__ import annotations

import json

import ctabs
import numpy as np
import pytest
from ctabs.app.modelfile import load_model
from ctabs.simulation.simulate import GroupSpec, simulate_closed_loop
from test_cli import SMALL, _ctabs

# two classes: subsystem 1 has another B
TWO = SMALL + "[[network.override]]\nindex = 1\nB = [[0.55]]\n"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ctrl")
    f = d / "two.toml"
    f.write_text(TWO)
    r = _ctabs("run", str(f), "--out", str(d / "out"), "--quiet", cwd=d)
    assert r.returncode == 0, r.stderr
    return d


def test_run_writes_loadable_controllers(run_dir):
    out = run_dir / "out"
    res = json.loads((out / "results.json").read_text())
    assert res["controllers"]["classes"] == ["controllers/class0.json", "controllers/class1.json"]
    index = json.loads((out / "controllers" / "index.json").read_text())
    assert index["classes"] == ["class0.json", "class1.json"]
    doc = json.loads((out / "controllers" / "class1.json").read_text())
    for key in ("grid", "inputs", "interface", "tau", "horizon", "members"):
        assert key in doc
    assert set(doc["interface"]) == {"K", "P", "Q", "H", "F"}
    assert doc["members"] == [1]
    # the interface is the certificate's, in the run's mode
    cert = res["classes"][1]["certificates"][res["mode"]]
    for k in ("K", "P", "Q", "H", "F"):
        np.testing.assert_array_equal(np.asarray(doc["interface"][k]), np.asarray(cert[k]))
    both = ctabs.load_controllers(out / "controllers")
    assert [c.members.tolist() for c in both] == [[0, 2], [1]]
    with pytest.raises(ctabs.InvalidArgumentError, match="2 classes") as e:
        ctabs.load_controller(out / "controllers")
    assert e.value.argument == "path"
    one = ctabs.load_controller(out / "controllers" / "class1.npz")
    assert one.members.tolist() == [1] and one.horizon == res["model"]["spec"]["horizon"]
    assert len(repr(one)) < 200


def test_loaded_controller_reproduces_the_run(tmp_path):
    model = load_model(_write(tmp_path, TWO))
    res = ctabs.run_model(model, paths=200, seed=4)
    out = tmp_path / "out"
    from ctabs.app.report import write_outputs

    write_outputs(res, model, out)
    loaded = ctabs.load_controllers(out / "controllers")
    assert len(loaded) == len(res.controllers) == 2
    d = res.to_dict()
    groups = []
    for i, (c, orig) in enumerate(zip(loaded, res.controllers, strict=True)):
        np.testing.assert_array_equal(c.abstract.policy, orig.abstract.policy)
        assert res.controller(i) is orig and res.controller_of(int(c.members[0])) is orig
        sm = model.subsystems[int(c.members[0])]
        cls = d["classes"][i]
        sub = ctabs.AffineSubsystem(sm.A, sm.B, sm.C1, sm.C2, sm.D, sm.G, sm.b)
        groups.append(
            GroupSpec(
                subsystem=sub,
                interface=c.interface,
                controller=c.abstract,
                members=c.members,
                safe=sm.safe.as_tuple(),
                X=sm.X.as_tuple(),
                safe_abs=(
                    np.asarray(cls["safe_abstract"]["lower"]),
                    np.asarray(cls["safe_abstract"]["upper"]),
                ),
            )
        )
    x_hat0 = [
        model.subsystems[i].x_hat0 if model.subsystems[i].x_hat0 is not None else s.x0
        for i, s in enumerate(model.subsystems)
    ]
    so = model.simulation
    sim = simulate_closed_loop(
        groups,
        model.M,
        [s.x0 for s in model.subsystems],
        x_hat0,
        tau=model.tau,
        horizon=model.spec.horizon,
        paths=200,
        seed=4,
        substeps=so.substeps,
        n_record=so.plot_paths,
        representative=so.representative,
    )
    # the same seed and the loaded controllers: the same runs, bit for bit
    np.testing.assert_array_equal(sim.distance, res.simulation.distance)
    np.testing.assert_array_equal(sim.concrete_ok, res.simulation.concrete_ok)
    np.testing.assert_array_equal(sim.record_xi, res.simulation.record_xi)


def _write(tmp_path, text):
    f = tmp_path / "m.toml"
    f.write_text(text)
    return f


def test_controller_maps_state_to_the_interface_input(tmp_path):
    model = load_model(_write(tmp_path, SMALL))
    res = ctabs.run_model(model, simulate=False)
    c = res.controller(0)
    path, _ = c.save(tmp_path, "c")
    back = ctabs.load_controller(path)
    K, P, Q, F = (np.asarray(getattr(c.interface, k)) for k in "KPQF")
    H = np.asarray(c.interface.H)
    rng = np.random.default_rng(0)
    xi_k = rng.uniform(20, 21, size=(7, 1))
    xi = xi_k + rng.normal(0, 0.01, size=(7, 1))
    centres = c.abstract.grid.centers()
    x_hat = centres[rng.integers(0, len(centres), 7)]
    w, w_k, w_hat = (rng.normal(41, 0.3, size=(7, 1)) for _ in range(3))
    # Eq_405a written out by hand
    expect = (
        (xi - x_hat @ P.T) @ K.T
        - x_hat @ Q.T
        + (xi_k - x_hat @ P.T) @ F.T
        + (w_k - w_hat) @ H.T
        - w @ H.T
    )
    for ctl in (c, back):
        got = ctl(3, xi_k, x_hat, xi=xi, w=w, w_k=w_k, w_hat=w_hat)
        np.testing.assert_allclose(got, expect, rtol=1e-13, atol=1e-12)
        # at t = kτ without internal inputs: (K + F)(ξ − Pξ̂) − Qξ̂
        at_k = ctl(0, xi_k, x_hat)
        np.testing.assert_allclose(
            at_k, (xi_k - x_hat @ P.T) @ (K + F).T - x_hat @ Q.T, rtol=1e-13, atol=1e-12
        )
    # ν̂ is the policy's input in the cell of ξ̂
    idx = np.asarray(c.abstract.grid.index_of(x_hat))
    for k in range(c.horizon):
        np.testing.assert_array_equal(
            back.abstract_input(k, x_hat), c.abstract.inputs[c.abstract.policy[k, idx]]
        )
    nxt = back.abstract_successor(0, x_hat, rng=np.random.default_rng(1))
    assert nxt.shape == x_hat.shape
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        back.abstract_successor(0, x_hat)  # noise needs an rng
    assert e.value.argument == "rng"
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        back(c.horizon + 1, xi_k, x_hat)
    assert e.value.argument == "k"
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        back(0, np.zeros((7, 2)), x_hat)
    assert e.value.argument == "xi_k"
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ctabs.InvalidArgumentError, match="not a ctabs controller") as e:
        ctabs.load_controller(bad)
    assert e.value.argument == "path"


def test_abstract_successor_with_internal_inputs():
    grid = ctabs.Grid([0.0], [1.0], counts=[10])
    abstract = ctabs.AbstractController(
        grid=grid,
        inputs=np.array([[0.0], [0.1]]),
        policy=np.ones((2, 11), dtype=np.int64),
        D_tilde=np.array([[0.5]]),
    )
    z = np.zeros((1, 1))
    ctl = ctabs.Controller(
        abstract=abstract,
        interface=ctabs.Interface(K=-np.eye(1), P=np.eye(1), Q=z, H=np.ones((1, 1)), F=z),
        members=np.array([0]),
        tau=0.1,
    )
    # 0.05 + ν̂ 0.1 + D̃ŵ 0.5·0.4 = 0.35, mid-cell of [0.3, 0.4): its centre 0.35
    np.testing.assert_allclose(
        ctl.abstract_successor(0, [[0.05]], w_hat=[[0.4]]), [[0.35]], rtol=0, atol=1e-15
    )
    with pytest.raises(ctabs.InvalidArgumentError) as e:
        ctl.abstract_successor(0, [[0.05]])
    assert e.value.argument == "w_hat"
