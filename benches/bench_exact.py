"""Benchmarks of the exact-law closeness bounds (docs/exact-law.md): cost and tightness.

Run: ``python benches/bench_exact.py [--part cost|tight|all] [--quick]``. Prints Markdown
tables.

* ``cost``: rings of N identical case-study rooms (N = 10^3 … 10^6). Each N runs in its own
  child process so the peak resident memory is that N's alone. Timed, wall clock: building
  the ring, ``compose(mu=1)``, the ∞-norm exact-law bound (the first call, which also
  builds the error law and its moments) and the 2-norm one (the law is cached per
  certificate, the moments and κ_d are not), all at horizon 12, ε = 0.5, ``ν̂ = 0``.
* ``tight``: the ∞-norm (and 2-norm) bound against an INDEPENDENT estimate of the exact law.
  This script builds Φ, Γ and Σ itself, from the certificate's K, F, P and the subsystem
  matrices only: Γ and e^{A_K τ} from scipy's ``expm`` of the augmented matrix
  ``[[A_K, I], [0, 0]]τ``, Σ by adaptive quadrature (``scipy.integrate.quad_vec``) of
  ``e^{A_K s} G Gᵀ e^{A_Kᵀ s}`` over [0, τ]; nothing from ``ctabs.certificates.exact``. It then
  samples the recursion ``e(k+1) = Φ e(k) + Γb + h(k)``, ``h ~ N(0, Σ)``, ``e(0) = 0`` and estimates
  ``P(∃ k ≤ T, j : |(C1 e_k)_j| ≥ ε)`` with a 95 % Clopper–Pearson interval. One run of
  the sampler gives every ε: it records each path's ``max_k max_j |(C1 e_k)_j|`` (and
  ``max_k ‖C1 e_k‖₂``). The networks: the case study (100 rooms) and random heterogeneous
  coupled networks (dimensions 1–3, 5–20 subsystems, B = I so that Con_2 and Con_3 hold
  with P = I). For each random network ε is chosen so the exact probability is about
  1e-2 (and 1e-3, 1e-1 beside it).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import ctabs
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy import integrate, stats

TAU = 0.1
HORIZON = 12


def room() -> ctabs.AffineSubsystem:
    return ctabs.AffineSubsystem(A=-0.105, B=0.5, C1=1.0, C2=1.0, D=0.05, G=0.5, b=-0.005)


def room_cert(r: ctabs.AffineSubsystem) -> ctabs.StorageCertificate:
    box = ([20.0], [21.0])
    return ctabs.synthesize_storage(
        r, TAU, X=box, X_hat=box, kappa_tilde=191.8, pi=1.0, kappa_bar=0.499,
        M_bar=1.0, P=1.0, F=1.0,
    )  # fmt: skip


# ------------------------------------------------------------------------------ cost


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cost_one(N: int, repeat: int) -> dict:
    """One ring size, in this process (called in a child by :func:`bench_cost`)."""
    rss0 = _rss_mb()
    r = room()
    c = room_cert(r)
    t_net, t_comp, t_inf, t_two = [], [], [], []
    b_inf = b_two = float("nan")
    for _ in range(repeat):
        t = time.perf_counter()
        net = ctabs.Network.ring(r, N)
        t_net.append(time.perf_counter() - t)
        t = time.perf_counter()
        nc = ctabs.compose(net, [c] * N, mu=1.0)
        t_comp.append(time.perf_counter() - t)
        t = time.perf_counter()
        b_inf = ctabs.closeness_bound(nc, 0.5, HORIZON, 0.0, method="gaussian", norm="inf")
        t_inf.append(time.perf_counter() - t)
        t = time.perf_counter()
        b_two = ctabs.closeness_bound(nc, 0.5, HORIZON, 0.0, method="gaussian", norm="2")
        t_two.append(time.perf_counter() - t)
        del net, nc
    med = statistics.median
    return {
        "N": N,
        "ring": med(t_net),
        "compose": med(t_comp),
        "inf": med(t_inf),
        "two": med(t_two),
        "bound_inf": b_inf,
        "bound_two": b_two,
        "rss_import_mb": rss0,
        "rss_peak_mb": _rss_mb(),
        "repeat": repeat,
    }


def bench_cost(sizes: list[int]) -> None:
    rows = []
    for N in sizes:
        repeat = 3 if N <= 10**5 else 1
        res = subprocess.run(
            [sys.executable, __file__, "--cost-one", str(N), "--repeat", str(repeat)],
            capture_output=True,
            text=True,
            check=False,
        )
        if res.returncode != 0:
            sys.exit(f"N = {N}: the child process failed:\n{res.stderr}")
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    print("\n### Cost vs N: rings of identical case-study rooms (horizon 12, ε = 0.5, ν̂ = 0)\n")
    print(
        "| N | ring (s) | compose, μ = 1 (s) | ∞-norm bound (s) | 2-norm bound (s) "
        "| both bounds (s) | µs per room (both) | peak RSS (MB) | ∞-norm bound | 2-norm bound |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for d in rows:
        both = d["inf"] + d["two"]
        print(
            f"| {d['N']:,} | {d['ring']:.3f} | {d['compose']:.3f} | {d['inf']:.2f} | "
            f"{d['two']:.2f} | {both:.2f} | {1e6 * both / d['N']:.1f} | "
            f"{d['rss_peak_mb']:.0f} | {d['bound_inf']:.3g} | {d['bound_two']:.3g} |"
        )
    print(
        f"\n(median of 3 runs up to N = 10^5, one run above; peak RSS of the child process, "
        f"{rows[0]['rss_import_mb']:.0f} MB of it after `import ctabs`; load average when "
        f"finished: {os.getloadavg()[0]:.1f})"
    )


# ------------------------------------------------------------------------------ the exact law


def independent_sigma(c) -> np.ndarray:
    """Σ = ∫_0^τ e^{A_K s} G Gᵀ e^{A_Kᵀ s} ds by adaptive quadrature."""
    s = c.subsystem
    AK = s.A + s.B @ c.K
    GG = s.G @ s.G.T

    def f(t: float) -> np.ndarray:
        X = sla.expm(AK * t)
        return X @ GG @ X.T

    Sig, _err = integrate.quad_vec(f, 0.0, float(c.tau), epsabs=1e-15, epsrel=1e-12)
    return 0.5 * (Sig + Sig.T)


def independent_law(netcert) -> tuple[sp.csr_matrix, np.ndarray, sp.csr_matrix, sp.csr_matrix]:
    """Φ (sparse), Γb, the Cholesky factor L of blockdiag(Σ_i) and C1, from the
    certificates' K, F and the subsystem matrices (not from ``ctabs.certificates.exact``)."""
    net = netcert.network
    certs = netcert.certificates
    Phi_blk, GD_blk, C2_blk, C1_blk, L_blk, gb = [], [], [], [], [], []
    cache: dict[int, tuple] = {}
    for c in certs:
        hit = cache.get(id(c))
        if hit is None:
            s = c.subsystem
            n = s.n
            tau = float(c.tau)
            AK = s.A + s.B @ c.K
            aug = np.zeros((2 * n, 2 * n))
            aug[:n, :n] = AK * tau
            aug[:n, n:] = np.eye(n) * tau
            E = sla.expm(aug)
            eA, Gam = E[:n, :n], E[:n, n:]
            Sig = independent_sigma(c)
            w, V = np.linalg.eigh(Sig)
            L = V * np.sqrt(np.clip(w, 0.0, None))  # L Lᵀ = Σ
            hit = cache[id(c)] = (eA + Gam @ s.B @ c.F, Gam @ s.D, s.C2, s.C1, L, Gam @ s.b)
        Phi_blk.append(hit[0])
        GD_blk.append(hit[1])
        C2_blk.append(hit[2])
        C1_blk.append(hit[3])
        L_blk.append(hit[4])
        gb.append(hit[5])
    Phi = sp.block_diag(Phi_blk, format="csr")
    GD = sp.block_diag(GD_blk, format="csr")
    C2 = sp.block_diag(C2_blk, format="csr")
    Phi = sp.csr_matrix(Phi + GD @ net.coupling @ C2)
    return Phi, np.concatenate(gb), sp.block_diag(L_blk, format="csr"), sp.block_diag(C1_blk)


def sample_sup(netcert, T: int, paths: int, seed: int, chunk: int = 100_000):
    """Per path: max_k max_j |(C1 e_k)_j| and max_k ‖C1 e_k‖₂ over k = 1..T."""
    Phi, gb, L, C1 = independent_law(netcert)
    C1 = sp.csr_matrix(C1)
    n = Phi.shape[0]
    rng = np.random.default_rng(seed)
    s_inf = np.empty(paths)
    s_two = np.empty(paths)
    done = 0
    while done < paths:
        m = min(chunk, paths - done)
        e = np.zeros((n, m))
        mi = np.zeros(m)
        m2 = np.zeros(m)
        for _ in range(T):
            e = Phi @ e + gb[:, None] + L @ rng.standard_normal((L.shape[1], m))
            y = C1 @ e
            np.maximum(mi, np.abs(y).max(axis=0), out=mi)
            np.maximum(m2, np.sqrt(np.einsum("ij,ij->j", y, y)), out=m2)
        s_inf[done : done + m] = mi
        s_two[done : done + m] = m2
        done += m
    return s_inf, s_two, Phi


def law_difference(netcert, Phi: sp.csr_matrix) -> tuple[float, float]:
    """Relative differences of this script's Φ and Σ_i from ``ctabs.certificates.exact``'s (a
    check of both; the bounds above use ctabs', the estimates this script's)."""
    from ctabs.certificates import exact

    law = exact.error_law(netcert)
    d_phi = abs(law.Phi - Phi).max() / abs(Phi).max()
    d_sig = 0.0
    seen: set[int] = set()
    for c, k in zip(netcert.certificates, law.cls, strict=True):
        if id(c) in seen:
            continue
        seen.add(id(c))
        mine = independent_sigma(c)
        theirs = law.laws[k].Sigma
        d_sig = max(d_sig, float(np.abs(mine - theirs).max() / np.abs(mine).max()))
    return float(d_phi), d_sig


def _cp(k: int, n: int) -> tuple[float, float]:
    ci = stats.binomtest(k, n).proportion_ci(0.95, method="exact")
    return float(ci.low), float(ci.high)


# ------------------------------------------------------------------------------ networks


def random_network(seed: int):
    """A heterogeneous coupled network: each subsystem its own dimension (1–3), A, D, G,
    b, κ̃ and F; B = I so Con_2 (BQ = AP) and Con_3 (D = BH) hold with P = I; a ring of
    random weights plus a few random long-range couplings."""
    rng = np.random.default_rng(seed)
    N = int(rng.integers(5, 21))
    subs, certs = [], []
    for _ in range(N):
        n = int(rng.integers(1, 4))
        A = rng.normal(scale=0.6, size=(n, n)) - 0.3 * np.eye(n)
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        D = rng.normal(scale=0.3, size=(n, 1))
        G = rng.normal(scale=0.3, size=(n, n)) if n > 1 else rng.uniform(0.1, 0.5, (1, 1))
        b = rng.normal(scale=0.05, size=n)
        s = ctabs.AffineSubsystem(A=A, B=np.eye(n), C1=C, C2=C, D=D, G=G, b=b)
        box = (-np.ones(n), np.ones(n))
        kt = float(rng.uniform(2.0, 30.0))
        F = np.zeros((n, n)) if rng.random() < 0.5 else np.eye(n)
        certs.append(
            ctabs.synthesize_storage(
                s, TAU, X=box, X_hat=box, kappa_tilde=kt, P=np.eye(n), F=F, pi=1.0
            )
        )
        subs.append(s)
    M = np.zeros((N, N))
    for i in range(N):
        M[i, (i + 1) % N] = rng.uniform(-0.4, 0.4)
        M[i, (i - 1) % N] = rng.uniform(-0.4, 0.4)
    for _ in range(N // 4):
        i, j = rng.integers(0, N, size=2)
        if i != j:
            M[i, j] = rng.uniform(-0.3, 0.3)
    net = ctabs.Network(subs, M)
    return ctabs.compose(net, certs), N, sorted({c.subsystem.n for c in certs})


def large_network(seed: int, N: int, n_templates: int = 8):
    """A large heterogeneous network: ``n_templates`` random subsystems (as in
    :func:`random_network`) repeated to N members, Σn_i above
    ``ctabs.certificates.exact.DENSE_LIMIT``, so the ∞-norm bound uses the elementwise
    recursions instead of the exact covariance."""
    rng = np.random.default_rng(seed)
    temps, tcerts = [], []
    while len(temps) < n_templates:
        n = int(rng.integers(1, 4))
        A = rng.normal(scale=0.6, size=(n, n)) - 0.3 * np.eye(n)
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        D = rng.normal(scale=0.3, size=(n, 1))
        G = rng.normal(scale=0.3, size=(n, n)) if n > 1 else rng.uniform(0.1, 0.5, (1, 1))
        s = ctabs.AffineSubsystem(A=A, B=np.eye(n), C1=C, C2=C, D=D, G=G, b=np.zeros(n))
        box = (-np.ones(n), np.ones(n))
        F = np.zeros((n, n)) if rng.random() < 0.5 else np.eye(n)
        kt = float(rng.uniform(2.0, 30.0))
        tcerts.append(
            ctabs.synthesize_storage(s, TAU, X=box, X_hat=box, kappa_tilde=kt, P=np.eye(n), F=F)
        )
        temps.append(s)
    pick = rng.integers(0, n_templates, size=N)
    w = 0.3 * rng.choice([-1.0, 1.0], size=N)
    rows = np.concatenate([np.arange(N), np.arange(N)])
    cols = np.concatenate([(np.arange(N) + 1) % N, (np.arange(N) - 1) % N])
    M = sp.csr_matrix((np.concatenate([w, w[::-1]]), (rows, cols)), shape=(N, N))
    net = ctabs.Network([temps[k] for k in pick], M)
    nc = ctabs.compose(net, [tcerts[k] for k in pick], mu=1.0)
    return nc, sorted({s.n for s in temps})


def case_study(N: int = 100):
    r = room()
    c = room_cert(r)
    return ctabs.compose(ctabs.Network.ring(r, N), [c] * N)


# ------------------------------------------------------------------------------ tightness


def _row(name, norm, eps, sup, nc, T):
    k = int(np.count_nonzero(sup >= eps))
    n = sup.size
    lo, hi = _cp(k, n)
    p = k / n
    bound = ctabs.closeness_bound(nc, eps, T, 0.0, method="gaussian", norm=norm)
    ratio = bound / p if p > 0 else float("inf")
    sound = "yes" if bound >= lo else "**NO**"
    return (
        f"| {name} | {'∞' if norm == 'inf' else '2'} | {eps:.4g} | {p:.3e} "
        f"[{lo:.3e}, {hi:.3e}] | {bound:.3e} | {ratio:.2f} | {sound} |",
        ratio,
        p,
        bound >= lo,
    )


def bench_tight(paths: int, n_random: int, seed0: int, large_paths: int = 0) -> None:
    T = HORIZON
    print(
        f"\n### Tightness: the exact-law bound against the exact law ({paths:,} samples of the "
        f"recursion, horizon {T}, e(0) = 0, ν̂ = 0, δ = 0)\n"
    )
    print(
        "| network | norm | ε | exact-law estimate [95 % CP] | bound | bound / estimate "
        "| bound ≥ CP low |"
    )
    print("|---|---|---|---|---|---|---|")
    worst = 0.0
    all_sound = True
    t0 = time.perf_counter()
    nc = case_study()
    s_inf, s_two, Phi = sample_sup(nc, T, paths, seed0)
    diffs = [law_difference(nc, Phi)]
    for eps in (0.14, 0.15, 0.16):
        line, ratio, p, ok = _row("case study, 100 rooms", "inf", eps, s_inf, nc, T)
        print(line)
        all_sound &= ok
        if 1e-3 <= p <= 0.1:
            worst = max(worst, ratio)
    for eps in (0.45,):
        line, ratio, p, ok = _row("case study, 100 rooms", "2", eps, s_two, nc, T)
        print(line)
        all_sound &= ok
    seeds_done = 0
    seed = seed0
    while seeds_done < n_random:
        seed += 1
        try:
            nc, N, dims = random_network(seed)
        except ctabs.CtabsError as exc:  # not certifiable: nothing is claimed
            print(f"<!-- seed {seed}: {type(exc).__name__} -->", file=sys.stderr)
            continue
        seeds_done += 1
        # ε from a pilot run with other samples, so the estimate below is not biased
        # towards the target by the choice of ε
        p_inf, p_two, _ = sample_sup(nc, T, max(paths // 10, 20_000), seed + 10**6)
        s_inf, s_two, Phi = sample_sup(nc, T, paths, seed)
        diffs.append(law_difference(nc, Phi))
        rho = float(np.max(np.abs(np.linalg.eigvals(Phi.toarray()))))
        name = f"random #{seed}: N = {N}, n_i ∈ {dims}, ρ(Φ) = {rho:.2f}"
        for norm, sup, pilot in (("inf", s_inf, p_inf), ("2", s_two, p_two)):
            for q in (1e-2,) if norm == "2" else (1e-1, 1e-2, 1e-3):
                eps = float(np.quantile(pilot, 1.0 - q))
                line, ratio, p, ok = _row(name, norm, eps, sup, nc, T)
                print(line)
                all_sound &= ok
                if norm == "inf" and 1e-3 <= p <= 0.1:
                    worst = max(worst, ratio)
    if large_paths:
        from ctabs.certificates import exact

        for seed in range(seed0 + 50, seed0 + 60):
            try:
                nc, dims = large_network(seed, 800)
            except ctabs.CtabsError as exc:
                print(f"<!-- large seed {seed}: {type(exc).__name__} -->", file=sys.stderr)
                continue
            n = int(sum(c.subsystem.n for c in nc.certificates))
            if n <= exact.DENSE_LIMIT:
                continue
            p_inf, _, _ = sample_sup(nc, T, max(large_paths // 10, 10_000), seed + 10**6)
            s_inf, _, Phi = sample_sup(nc, T, large_paths, seed, chunk=20_000)
            diffs.append(law_difference(nc, Phi))
            name = (
                f"large random #{seed}: N = 800 (8 distinct), Σn_i = {n}, n_i ∈ {dims}, "
                f"elementwise recursion"
            )
            for q in (1e-1, 1e-2):
                eps = float(np.quantile(p_inf, 1.0 - q))
                line, ratio, p, ok = _row(name, "inf", eps, s_inf, nc, T)
                print(line)
                all_sound &= ok
                if 1e-3 <= p <= 0.1:
                    worst = max(worst, ratio)
            break
    print(
        f"\nLargest ∞-norm ratio where the exact probability is in [1e-3, 0.1]: {worst:.2f} "
        f"(target ≤ 2.5). Every bound ≥ the lower end of its interval: {all_sound}. "
        f"({time.perf_counter() - t0:.0f} s)"
    )
    dphi = max(d[0] for d in diffs)
    dsig = max(d[1] for d in diffs)
    print(
        f"\nThis script's Φ and Σ against `ctabs.certificates.exact` (Lyapunov Σ), largest "
        f"relative difference over these networks: Φ {dphi:.1e}, Σ {dsig:.1e}."
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("cost", "tight", "all"), default="all")
    ap.add_argument("--quick", action="store_true", help="N ≤ 10^5, 10^5 samples")
    ap.add_argument("--paths", type=int, default=None, help="samples of the recursion")
    ap.add_argument("--random", type=int, default=5, help="random networks")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument(
        "--large-paths",
        type=int,
        default=100_000,
        help="samples for the large network (elementwise recursions); 0 skips it",
    )
    ap.add_argument("--cost-one", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--repeat", type=int, default=1, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.cost_one is not None:
        print(json.dumps(cost_one(a.cost_one, a.repeat)))
        return
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=False,
            cwd=os.path.dirname(os.path.abspath(__file__)),
        ).stdout.strip()
    except OSError:
        commit = "?"
    print(
        f"<!-- {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores, "
        f"commit {commit or '?'}, load average {os.getloadavg()[0]:.1f} -->"
    )
    if a.part in ("cost", "all"):
        bench_cost([10**3, 10**4, 10**5] + ([] if a.quick else [10**6]))
    if a.part in ("tight", "all"):
        paths = a.paths or (10**5 if a.quick else 10**6)
        bench_tight(paths, a.random, a.seed, a.large_paths)


if __name__ == "__main__":
    main()
