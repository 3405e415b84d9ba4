"""The policy store (ctabs.app.policy_store) in-process: a run with a store gives the numbers
of the in-memory run, its controllers map the files read-only and pickle to references,
a Monte Carlo chunk reads only the rows it needs, and a write that fails leaves no file."""

from __future__ import annotations

import pickle

import ctabs
import numpy as np
import pytest
from _models import parse_text
from ctabs.app.policy_store import PolicyRef, PolicyStore, write_policy
from test_distributed import _hetero_text, _numbers, _same_simulation


@pytest.fixture(scope="module")
def small():
    model = parse_text(_hetero_text(n=3, paths=300), "small.toml")
    return model, ctabs.run_model(model)


def test_a_store_gives_the_numbers_of_the_in_memory_run(small, tmp_path):
    model, ref = small
    res = ctabs.run_model(model, store=tmp_path)
    assert _numbers(res.to_dict()) == _numbers(ref.to_dict())
    _same_simulation(res.simulation, ref.simulation)
    (run,) = tmp_path.iterdir()
    assert sorted(p.name for p in run.glob("*.npy")) == ["class0.npy", "class1.npy", "class2.npy"]
    for a, b in zip(res.controllers, ref.controllers, strict=True):
        assert isinstance(a.abstract.policy, np.memmap) and not a.abstract.policy.flags.writeable
        np.testing.assert_array_equal(a.abstract.policy, b.abstract.policy)
        assert a.abstract.policy.dtype == b.abstract.policy.dtype
        # the same inputs, whichever way the policy is read
        idx = np.arange(b.abstract.grid.n_cells + 1)
        for k in range(b.horizon + 1):
            np.testing.assert_array_equal(
                a.abstract.abstract_input(k, idx), b.abstract.abstract_input(k, idx)
            )


def test_a_stored_controller_pickles_to_its_reference(tmp_path):
    # 2 classes of 8000 cells (3 inputs, no abstraction noise) over 200 steps: 1.6 MB
    # of policy per class
    model = parse_text(
        _hetero_text(n=2, paths=100, counts=8000),
        "long.toml",
        **{"horizon = 5": "horizon = 200", "noise_std = [0.02]\n": "", "[0.1]": "[0.0002]"},
    )
    ref = ctabs.run_model(model, simulate=False)
    res = ctabs.run_model(model, simulate=False, store=tmp_path)
    ctrl = res.controllers[0]
    nbytes = ctrl.abstract.policy.nbytes
    assert nbytes == 200 * 8001
    in_memory = len(pickle.dumps(ref.controllers[0]))
    stored = len(pickle.dumps(ctrl))
    # the pickle lacks the policy's bytes, less the reference's few hundred
    assert stored < in_memory - nbytes + 500
    back = pickle.loads(pickle.dumps(ctrl))
    assert back.abstract._ref() == ctrl.abstract._ref()
    np.testing.assert_array_equal(back.abstract.policy, ref.controllers[0].abstract.policy)
    # a policy replaced by an array in memory pickles as that array
    ctrl.abstract.policy = np.array(ctrl.abstract.policy)
    assert ctrl.abstract._ref() is None
    assert len(pickle.dumps(ctrl)) == in_memory


def test_a_chunk_maps_one_row_at_a_time(tmp_path):
    # 5 steps of 1000 states: step k's row is the only part of the file a lookup maps
    policy = (np.arange(5 * 1000).reshape(5, 1000) % 7).astype(np.uint8)
    ref = write_policy(tmp_path, 4, policy)
    assert (ref.shape, ref.dtype, ref.nbytes) == ((5, 1000), "|u1", 5000)
    assert (tmp_path / "class4.npy").stat().st_size == ref.offset + 5000
    for k in range(5):
        row = ref.row(k)
        assert row.shape == (1000,) and row.offset == ref.offset + 1000 * k
        np.testing.assert_array_equal(row, policy[k])
    assert pickle.loads(pickle.dumps(ref)) == ref
    # a store changed under the run is refused, naming the store
    np.save(tmp_path / "class4.npy", policy[:2])
    with pytest.raises(ctabs.InvalidArgumentError, match=r"^store: the policy file") as ei:
        ref.open()
    assert ei.value.argument == "store"
    gone = PolicyRef(str(tmp_path / "missing.npy"), (5, 1000), "|u1", 5000, 128)
    with pytest.raises(ctabs.InvalidArgumentError, match=r"^store: cannot read"):
        gone.row(0)


def test_a_write_that_fails_midway_leaves_no_file(tmp_path, monkeypatch):
    policy = np.ones((3, 4096), dtype=np.uint8)
    write_policy(tmp_path, 1, policy)
    before = (tmp_path / "class1.npy").read_bytes()
    real = np.lib.format.write_array

    def half(fh, array, **kw):
        fh.write(b"\x93NUMPY half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np.lib.format, "write_array", half)
    with pytest.raises(OSError, match="No space left"):
        write_policy(tmp_path, 1, 2 * policy)
    with pytest.raises(OSError, match="No space left"):
        write_policy(tmp_path, 2, policy)
    # the earlier file is whole, the failed one was never created, no temporary is left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["class1.npy"]
    assert (tmp_path / "class1.npy").read_bytes() == before
    monkeypatch.setattr(np.lib.format, "write_array", real)
    # written again (a retried task): the same bytes under the same name
    write_policy(tmp_path, 1, policy)
    assert (tmp_path / "class1.npy").read_bytes() == before


def test_a_store_path_that_is_a_file_is_refused_naming_store(small, tmp_path):
    model, _ = small
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(ctabs.InvalidArgumentError, match=r"^store: cannot create") as ei:
        ctabs.run_model(model, simulate=False, store=f)
    assert ei.value.argument == "store"
    with pytest.raises(ctabs.InvalidArgumentError, match=r"^store: need a directory") as ei:
        PolicyStore(3)  # type: ignore[arg-type]
    assert ei.value.argument == "store"


@pytest.mark.parametrize(
    "exc", [KeyboardInterrupt(), ctabs.MemoryLimitError("paths: no chunk fits")]
)
def test_a_failed_run_leaves_nothing_in_the_users_store(small, tmp_path, monkeypatch, exc):
    # the run fails after every class wrote its policy (a Ctrl-C or an error in the Monte
    # Carlo stage): its run-<id>/ directory goes with the controllers it never returned
    import ctabs.app.pipeline as pipeline

    model, _ = small
    written = []

    def fail(*args, **kw):
        (run,) = tmp_path.iterdir()
        written.extend(sorted(p.name for p in run.glob("*.npy")))
        raise exc

    monkeypatch.setattr(pipeline, "_check_by_simulation", fail)
    with pytest.raises(type(exc)):
        ctabs.run_model(model, store=tmp_path)
    assert written == ["class0.npy", "class1.npy", "class2.npy"]
    assert list(tmp_path.iterdir()) == []
    # a run that does not fail keeps its directory, as before
    monkeypatch.undo()
    ctabs.run_model(model, simulate=False, store=tmp_path)
    assert [p.name[:4] for p in tmp_path.iterdir()] == ["run-"]
