"""Benchmarks of the certificate half: the joint SDP and the sparse Con_1a check.

Run: ``python benches/bench_certificates.py [--quick]``. Prints a Markdown table (median of
``--repeat`` runs, wall clock) with ratios against the named baselines of the same run:

* joint SDP for the 100-room ring: one shared certificate (one μ, one X̄) and 100
  separate certificates (100 μ_i, 100 X̄_i), against the baseline *fixed μ = 1/c and X̄,
  dense eigenvalue check* (what the paper does by hand);
* sparse Con_1a check on rings of 10^3 … 10^6 identical rooms: assembling the sparse
  matrix, the Gershgorin bound, the faer sparse Cholesky of −A − m·I, and the whole
  ``compose`` call, against the baseline *dense eigvalsh* (only where it fits: N ≤ 2000).
"""

from __future__ import annotations

import argparse
import statistics
import time

import ctabs
import numpy as np


def median_time(fn, repeat):
    ts = []
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def room():
    return ctabs.AffineSubsystem(-0.105, 0.5, 1.0, 1.0, 0.05, 0.5, -0.005)


def cert():
    return ctabs.synthesize_storage(
        room(), 0.1, X=(20, 21), X_hat=(20, 21), kappa_tilde=191.8, kappa_bar=0.499
    )


def bench_joint(repeat):
    c = cert()
    separate = [cert() for _ in range(100)]
    net = ctabs.Network.ring(room(), 100)
    t_base, _ = median_time(lambda: ctabs.compose(net, c, mu=1.0, method="eigh"), repeat)
    t_shared, nc1 = median_time(lambda: ctabs.compose(net, c), repeat)
    t_sep, nc2 = median_time(lambda: ctabs.compose(net, separate), max(1, repeat // 2))
    t_synth, _ = median_time(cert, repeat)
    print("\n### 100-room ring, joint SDP (μ and X̄ chosen together)\n")
    print("| what | median time (s) | ratio to baseline | ψ | Con_1a margin |")
    print("|---|---|---|---|---|")
    print(f"| baseline: fixed μ = 1, X̄ given, dense eigh | {t_base:.4f} | 1.0 | — | — |")
    print(
        f"| joint SDP, 1 shared certificate | {t_shared:.4f} | {t_shared / t_base:.1f} | "
        f"{nc1.psi:.4f} | {nc1.margin:.3g} |"
    )
    print(
        f"| joint SDP, 100 separate certificates | {t_sep:.4f} | {t_sep / t_base:.1f} | "
        f"{nc2.psi:.4f} | {nc2.margin:.3g} |"
    )
    print(f"| (one synthesize_storage call) | {t_synth:.4f} | — | — | — |")


def bench_sparse(sizes, repeat):
    c = cert()
    print("\n### Sparse Con_1a check, rings of N identical rooms\n")
    print(
        "| N | build Network (s) | assemble matrix (s) | Gershgorin (s) | faer Cholesky (s) "
        "| compose total (s) | dense eigh baseline (s) | Cholesky / eigh |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for N in sizes:
        t_net, net = median_time(lambda N=N: ctabs.Network.ring(room(), N), repeat)
        certs = [c] * N
        t_mat, A = median_time(
            lambda net=net, certs=certs: ctabs.con_1a_matrix(net, certs, 1.0), repeat
        )
        t_g, rg = median_time(lambda A=A: ctabs.check_con_1a(A, "gershgorin"), repeat)
        t_c, rc = median_time(lambda A=A: ctabs.check_con_1a(A, "cholesky"), repeat)
        assert rg[0] and rc[0] and rc[2] == "cholesky"
        t_all, nc = median_time(lambda net=net: ctabs.compose(net, c, method="sparse"), repeat)
        assert nc.holds
        if N <= 2000:
            t_e, re_ = median_time(lambda A=A: ctabs.check_con_1a(A, "eigh"), max(1, repeat // 2))
            assert re_[0]
            dense = f"{t_e:.4f}"
            ratio = f"{t_c / t_e:.3g}"
        else:
            dense, ratio = "(too large)", "—"
        print(
            f"| {N:,} | {t_net:.4f} | {t_mat:.4f} | {t_g:.4f} | {t_c:.4f} | {t_all:.4f} "
            f"| {dense} | {ratio} |"
        )


def bench_gershgorin_joint(sizes, repeat):
    """Large rings whose per-subsystem X̄ fails Con_1a (X̄22 > 0): compose must re-choose μ
    and X̄ jointly; beyond JOINT_LIMIT it uses Con_1a's Gershgorin rows as an LP."""
    c = ctabs.synthesize_storage(
        room(),
        0.1,
        X=(20, 21),
        X_hat=(20, 21),
        kappa_tilde=191.8,
        kappa_bar=0.499,
        X_bar=np.diag([1e-3, 0.1]),
    )
    print("\n### Joint synthesis at scale (per-subsystem X̄ fails Con_1a)\n")
    print("| N | compose, joint (s) | method | network ψ | Con_1a bound |")
    print("|---|---|---|---|---|")
    for N in sizes:
        net = ctabs.Network.ring(room(), N)
        t, nc = median_time(lambda net=net: ctabs.compose(net, c), max(1, repeat // 2))
        assert nc.holds and nc.joint
        print(f"| {N:,} | {t:.3f} | {nc.method} | {nc.psi:.4g} | {nc.margin:.3g} |")


def monte_carlo_closeness(c, N=100, eps=0.5, horizon=12, runs=20_000, seed=0):
    """P{sup_k ‖ξ(kτ) − ξ̃(k)‖ ≥ ε} for the ring with the interface (Eq_405a, F = 1) and
    ν̂ = 0, by exact discretization of the error SDE (no time-stepping error): per room
    de = ((a + BK) e + B F e(kτ) + D (M e(kτ))_i + b) dt + G dW. Returns (p, 95 % CI)."""
    from scipy.stats import beta

    sub = c.subsystem
    a, B, D, G, b = sub.A[0, 0], sub.B[0, 0], sub.D[0, 0], sub.G[0, 0], sub.b[0]
    acl = a + B * c.K[0, 0]
    tau = c.tau
    phi_ = np.exp(acl * tau)
    gam = (phi_ - 1.0) / acl
    sd = np.sqrt(G * G * (np.exp(2 * acl * tau) - 1.0) / (2 * acl))
    rng = np.random.default_rng(seed)
    e = np.zeros((runs, N))
    bad = np.zeros(runs, dtype=bool)
    F = c.F[0, 0]
    for _ in range(horizon):
        Me = np.roll(e, 1, axis=1) + np.roll(e, -1, axis=1)
        e = phi_ * e + gam * (B * F * e + D * Me + b) + sd * rng.standard_normal((runs, N))
        bad |= np.linalg.norm(e, axis=1) >= eps
    k = int(bad.sum())
    lo = beta.ppf(0.025, k, runs - k + 1) if k > 0 else 0.0
    hi = beta.ppf(0.975, k + 1, runs - k) if k < runs else 1.0
    return k / runs, (lo, hi)


def modes_table():
    """The case study in both modes, side by side (README, "Sound mode and paper mode")."""
    r = room()
    net = ctabs.Network.ring(r, 100)
    nu = 9.785e-5
    rows = {}
    for mode in ("paper", "sound"):
        c = ctabs.synthesize_storage(
            r,
            0.1,
            X=(20, 21),
            X_hat=(20, 21),
            mode=mode,
            kappa_tilde=191.8,
            M_bar=1.0,
            kappa_bar=0.499,
        )
        nc = ctabs.compose(net, c)
        rows[mode] = (c, nc)
    print("| quantity | paper mode | sound mode (default) |")
    print("|---|---|---|")

    def row(name, f, fmt="{:.4g}"):
        vals = [fmt.format(f(*rows[m])) for m in ("paper", "sound")]
        print(f"| {name} | {vals[0]} | {vals[1]} |")

    row("κ̂ (decay rate after Young)", lambda c, n: c.kappa_hat)
    row("Gronwall factor φ", lambda c, n: c.phi)
    row("K (Con_1 with M̄ = 1)", lambda c, n: c.K[0, 0], "{:.6g}")
    row("Q, H", lambda c, n: f"{c.Q[0, 0]:.3g}, {c.H[0, 0]:.3g}", "{}")
    row("X̄11", lambda c, n: c.X_bar11[0, 0])
    row("X̄22", lambda c, n: c.X_bar22[0, 0])
    row("κ_i", lambda c, n: c.kappa, "{:.9f}")
    row("ρ_ext,i(s) = L s, L", lambda c, n: c.rho_gain)
    row("ψ_i", lambda c, n: c.psi)
    row("network μ", lambda c, n: n.mu[0], "{:.6g}")
    row("network κ", lambda c, n: n.kappa, "{:.9f}")
    row("network ρ_ext gain", lambda c, n: n.rho_gain)
    row("network ψ", lambda c, n: n.psi)
    row("network α(s) = c s², c", lambda c, n: n.alpha_gain)
    row("Con_1a largest eigenvalue", lambda c, n: n.margin, "{:.3g}")
    row("κ_K in Kushner's bound", lambda c, n: 1 - n.kappa if n.mode == "sound" else n.kappa)
    row(
        "bound P{sup‖ζ−ζ̂‖ ≥ 0.5}, T_d = 12, ‖ν̂‖∞ = 9.785e-5",
        lambda c, n: ctabs.closeness_bound(n, 0.5, 12, nu),
    )
    row(
        "⇒ guaranteed closeness probability", lambda c, n: 1 - ctabs.closeness_bound(n, 0.5, 12, nu)
    )
    row("smallest ε for 0.91", lambda c, n: ctabs.epsilon_for_confidence(n, 0.91, 12, nu))
    c_s = rows["sound"][0]
    p, (lo, hi) = monte_carlo_closeness(c_s)
    print(
        f"\nMonte Carlo (20 000 runs, exact discretization, ν̂ = 0, same K): "
        f"P{{sup_k ‖ζ(kτ) − ζ̂(k)‖ ≥ 0.5}} = {p:.4g}, 95 % Clopper–Pearson [{lo:.3g}, {hi:.3g}]"
    )
    for eps in (0.4, 0.45):
        p, (lo, hi) = monte_carlo_closeness(c_s, eps=eps)
        print(f"at ε = {eps}: {p:.4g} [{lo:.3g}, {hi:.3g}]")
    res = ctabs.kappa_tilde_for_confidence(
        net,
        0.1,
        0.91,
        0.5,
        12,
        0.0,
        X=(20, 21),
        X_hat=(20, 21),
        kappa_bar=0.499,
        kappa_tilde_range=(10.0, 1e7),
    )
    print(f"sound κ̃ needed for 0.91 at ε = 0.5 with ‖ν̂‖∞ = 0: {res.kappa_tilde:.4g}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="sizes up to 10^5 only")
    ap.add_argument("--modes", action="store_true", help="only the sound/paper table")
    args = ap.parse_args()
    if args.modes:
        modes_table()
        return
    sizes = [1_000, 2_000, 10_000, 100_000] + ([] if args.quick else [1_000_000])
    print(f"ctabs {ctabs.__version__}; numpy {np.__version__}; median of {args.repeat} runs")
    bench_joint(args.repeat)
    bench_sparse(sizes, args.repeat)
    bench_gershgorin_joint([100, 1_000] + sizes[2:], args.repeat)


if __name__ == "__main__":
    main()
