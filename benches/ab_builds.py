"""A/B of builds of the compiled module, interleaved in one process.

On a shared VM the speed of one build drifts by 10 % between processes (noisy neighbours
on the host's L3 and memory), so an engine change of a few per cent cannot be seen by
timing one build per process. This loads each build given (``NAME=PATH`` of a
``_core.abi3.so``, for example one copied from ``target/release/libctabs.so`` after
``cargo build --release --features python --lib``) as its own module, and times the same
``value_iteration`` call on the perturbed Gaussian MDP of ``bench_vi.py --perturbed``
with the builds alternated (ABAB.., then BA..) in every round.

    python benches/ab_builds.py --repeat 12 --horizon 50 old=/tmp/old.so new=/tmp/new.so

Prints the median and the minimum wall time of each build and checks that all builds
return the same step-0 values and policy, bit for bit.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import importlib.util
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_vi import build, machine, perturbed  # noqa: E402


def load(path: str) -> ModuleType:
    """The extension at `path` as a fresh module (its own statics and thread pool)."""
    loader = importlib.machinery.ExtensionFileLoader("ctabs._core", path)
    spec = importlib.util.spec_from_loader("ctabs._core", loader)
    assert spec is not None
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("builds", nargs="+", metavar="NAME=PATH")
    ap.add_argument("--n", type=int, default=460, help="cells per axis")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=12)
    ap.add_argument("--layout", default="auto")
    args = ap.parse_args()
    mods: dict[str, ModuleType] = {}
    for item in args.builds:
        name, sep, path = item.partition("=")
        if not sep or not Path(path).is_file():
            ap.error(f"{item!r}: expected NAME=PATH of an existing _core build")
        mods[name] = load(path)
    print(f"machine: {machine()}")
    grid_mdp, safe, _ = build(args.n, 2)
    mdp = perturbed(grid_mdp)
    del grid_mdp
    s = safe.copy()
    s[mdp.sink] = False
    h = args.horizon
    times: dict[str, list[float]] = {k: [] for k in mods}
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    names = list(mods)
    for i in range(args.repeat):
        for k in names if i % 2 == 0 else names[::-1]:
            t = time.perf_counter()
            v, p = mods[k].value_iteration(
                mdp.n_states,
                mdp.row_groups,
                mdp.indptr,
                mdp.indices,
                mdp.data,
                mdp.n_internal,
                s,
                None,
                h,
                layout=args.layout,
            )
            times[k].append(time.perf_counter() - t)
            out[k] = (np.array(v[0]), np.array(p[0]))
            del v, p
    ref = out[names[0]]
    work = mdp.nnz * h
    for k in names:
        same = np.array_equal(out[k][0].view(np.uint64), ref[0].view(np.uint64)) and (
            np.array_equal(out[k][1], ref[1])
        )
        med = statistics.median(times[k])
        print(
            f"{k:12s} median {med:.3f} s  min {min(times[k]):.3f} s  "
            f"{work / med:.3g} nnz/s  same bits as {names[0]}: {same}"
        )
        assert same, f"{k} differs from {names[0]}"
    print(f"machine after the runs: {machine()}")


if __name__ == "__main__":
    main()
