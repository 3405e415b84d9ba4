#!/usr/bin/env python3
"""Mutation check of ctabs' soundness tests (a developer tool; not run by CI).

Copies the repository (without target/, .git and caches) to a temporary directory,
applies one semantic mutant at a time to python/ctabs/*.py (a string replacement that
must match exactly once), runs the test files that guard that constant there (with
PYTHONPATH at the copy's python/, whose compiled _core.abi3.so is copied along) and
reports which mutants the tests kill. The working tree is never modified.

A mutant marked ``unsound`` makes a reported guarantee wrong; the goal is that every one
of them is killed. ``neutral`` mutants change a number in the sound direction (a looser
but still valid constant) or only a message; surviving them is expected unless a
tightness floor covers that constant, and they are listed separately.

Usage::

    python3 dev/mutants.py                 # every mutant
    python3 dev/mutants.py -k kushner psi  # those whose name contains a word
    python3 dev/mutants.py --list

Exit status 1 if an unsound mutant survives (or the unmutated baseline fails).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SOUNDNESS = [
    "tests/test_mut_storage.py",
    "tests/test_mut_kushner.py",
    "tests/test_mut_composition.py",
    "tests/test_mut_network.py",
    "tests/test_soundness.py",
    "tests/test_storage.py",
    "tests/test_closeness.py",
    "tests/test_composition.py",
]
STORM = ["tests/test_storm.py", "tests/test_mut_storm.py"]
# the same files, the most specific first (pytest -x stops at the first failure)
KUSHNER = ["tests/test_mut_kushner.py", "tests/test_closeness.py"] + [
    t for t in SOUNDNESS if t not in ("tests/test_mut_kushner.py", "tests/test_closeness.py")
]
COMPOSITION = ["tests/test_mut_composition.py", "tests/test_mut_network.py"] + [
    t for t in SOUNDNESS if t not in ("tests/test_mut_composition.py", "tests/test_mut_network.py")
]
EXACT = ["tests/test_exact*.py"]


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # relative to python/ctabs
    old: str
    new: str
    tests: tuple[str, ...]
    unsound: bool = True
    what: str = ""


def M(name, file, old, new, tests=SOUNDNESS, unsound=True, what=""):  # noqa: N802
    return Mutant(name, file, old, new, tuple(tests), unsound, what)


MUTANTS = [
    # -- the four survivors of the audit (issue 13) ---------------------------------
    M(
        "kushner-kappaK-eq-kappa",
        "closeness.py",
        'return 1.0 - cert.kappa if cert.mode == "sound" else cert.kappa',
        "return cert.kappa",
        tests=KUSHNER,
        what="Thm_1a in sound mode with κ_K = κ instead of 1 − κ",
    ),
    M(
        "decay-kappa-tilde",
        "storage.py",
        "        phi = -math.expm1(-kh * tau) / kh\n        decay = math.exp(-kh * tau)",
        "        phi = -math.expm1(-kh * tau) / kh\n        decay = math.exp(-kt * tau)",
        what="κ = κ̄ + e^{−κ̃τ} instead of e^{−κ̂τ}",
    ),
    M(
        "con1a-drop-X12",
        "composition.py",
        "out = (M.T @ X11 @ M) + T + T.T + X22",
        "out = (M.T @ X11 @ M) + X22",
        tests=COMPOSITION,
        what="Con_1a without the X̄12/X̄21 cross terms",
    ),
    M(
        "psi-drop-D-tilde",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = phi * (bterm + noise) + L * (delta + r_term)",
        what="ψ without L‖D̃‖max‖ŵ‖",
    ),
    # -- Thm_3a: subsystem constants (docs/soundness.md) -------------------------------
    M(
        "alpha-max-eig",
        "storage.py",
        "alpha_gain = float(np.min(np.linalg.eigvalsh(M_out))) / c1",
        "alpha_gain = float(np.max(np.linalg.eigvalsh(M_out))) / c1",
        what="α with λ_max(M̄) instead of λ_min(M̄)",
    ),
    M(
        "lipschitz-half",
        "storage.py",
        "return first * 2.0 * sup",
        "return first * sup",
        what="L without the factor 2 of 2x − Px' − Px''",
    ),
    M(
        "lipschitz-no-P-factor",
        "storage.py",
        "first = float(np.linalg.norm(R @ P, 2))",
        "first = 1.0",
        what="L without ‖√M̄P‖ (P ≠ I or M̄ ≠ I)",
    ),
    M(
        "kappa-drop-kappa-bar",
        "storage.py",
        "    kappa = kb + decay\n",
        "    kappa = decay\n",
        what="κ = e^{−κ̂τ} without κ̄",
    ),
    M(
        "rho-ext-half",
        "storage.py",
        "        psi = phi * (bterm + noise) + L * (delta + r_term + d_term)\n        rho = L\n",
        "        psi = phi * (bterm + noise) + L * (delta + r_term + d_term)\n"
        "        rho = 0.5 * L\n",
        what="ρ_ext(s) = L s / 2",
    ),
    M(
        "psi-half",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = 0.5 * (phi * (bterm + noise) + L * (delta + r_term + d_term))",
        what="ψ/2",
    ),
    M(
        "psi-drop-noise",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = phi * bterm + L * (delta + r_term + d_term)",
        what="ψ without φ tr(GᵀM̄G)",
    ),
    M(
        "psi-drop-b",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = phi * noise + L * (delta + r_term + d_term)",
        what="ψ without φ π bᵀM̄b",
    ),
    M(
        "psi-b-without-pi",
        "storage.py",
        "bterm = pi * float(sub.b @ M_out @ sub.b)",
        "bterm = min(pi, 1.0) * float(sub.b @ M_out @ sub.b)",
        what="π bᵀM̄b without π (for π > 1)",
    ),
    M(
        "psi-drop-delta",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = phi * (bterm + noise) + L * (r_term + d_term)",
        what="ψ without Lδ",
    ),
    M(
        "psi-drop-R-tilde",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = phi * (bterm + noise) + L * (delta + d_term)",
        what="ψ without L sqrt(tr R̃ᵀR̃)",
    ),
    M(
        "psi-w-sup-signed",
        "storage.py",
        "w_sup = 0.0 if Wh is None else float(np.linalg.norm(np.max(np.abs(Wh), axis=0)))",
        "w_sup = 0.0 if Wh is None else float(np.linalg.norm(np.max(Wh, axis=0)))",
        what="max_{Ŵ}‖ŵ‖ from the upper corner only",
    ),
    M(
        "phi-paper-gronwall",
        "storage.py",
        "        phi = -math.expm1(-kh * tau) / kh\n        decay = math.exp(-kh * tau)",
        "        phi = tau * math.exp(-kh * tau)\n        decay = math.exp(-kh * tau)",
        what="φ = τ e^{−κ̂τ} (the paper's Gronwall step)",
    ),
    M(
        "kappa-hat-no-young",
        "storage.py",
        "        kh = kt - j / pi\n",
        "        kh = kt\n",
        what="κ̂ = κ̃ (Young's j/π dropped)",
    ),
    M(
        "young-count-drop-b",
        "storage.py",
        " + int(np.any(sub.b != 0))",
        "",
        what="j without the b term",
    ),
    M(
        "eq8a-lhs-no-pi",
        "storage.py",
        "    Le = pi * phi * _lmi.sym(BF.T @ M_bar @ BF)",
        "    Le = phi * _lmi.sym(BF.T @ M_bar @ BF)",
        what="Eq_8a e-block without π (π > 1)",
        tests=SOUNDNESS,
    ),
    M(
        "eq8a-w-block-half",
        "storage.py",
        "    Lw = pi * phi * _lmi.sym(sub.D.T @ M_bar @ sub.D)",
        "    Lw = 0.5 * pi * phi * _lmi.sym(sub.D.T @ M_bar @ sub.D)",
        what="Eq_8a w-block halved",
    ),
    # -- Thm: Comp1: composition -----------------------------------------------------
    M(
        "net-kappa-min",
        "composition.py",
        "kappa = float(kap.max())",
        "kappa = float(kap.min())",
        tests=COMPOSITION,
        what="network κ = min κ_i",
    ),
    M(
        "net-rho-inf-norm",
        "composition.py",
        "rho = float(np.linalg.norm(mu_arr * L[cls]))",
        "rho = float(np.max(mu_arr * L[cls]))",
        tests=COMPOSITION,
        what="network ρ_ext with max instead of the 2-norm",
    ),
    M(
        "net-psi-max",
        "composition.py",
        "psi_net = float(np.sum(mu_arr * psi[cls]))",
        "psi_net = float(np.max(mu_arr * psi[cls]))",
        tests=COMPOSITION,
        what="network ψ = max μ_i ψ_i",
    ),
    M(
        "net-alpha-max",
        "composition.py",
        "alpha = float(np.min(mu_arr * cc[cls]))",
        "alpha = float(np.max(mu_arr * cc[cls]))",
        tests=COMPOSITION,
        what="network α = max μ_i c_i",
    ),
    M(
        "con1a-eigh-slack",
        "composition.py",
        '        return lam <= tol, lam, "eigh"',
        '        return lam <= tol + 1e-3 * norm_inf, lam, "eigh"',
        tests=COMPOSITION,
        what="Con_1a dense check with a 1e-3 relative slack",
    ),
    M(
        "gershgorin-no-offdiag",
        "composition.py",
        "    g = float(np.max(diag + off))",
        "    g = float(np.max(diag))",
        tests=COMPOSITION,
        what="Gershgorin bound without the off-diagonal radii",
    ),
    M(
        "con111-signed-radius",
        "composition.py",
        "    half = abs(MT) @ radii",
        "    half = MT @ radii",
        tests=COMPOSITION,
        what="Con111 interval radius with signed M",
    ),
    M(
        "con1a-mu-ignored",
        "composition.py",
        "    mu = np.broadcast_to(np.asarray(mu, dtype=float), (len(certs),))\n"
        "    M = network.coupling",
        "    mu = np.ones(len(certs))\n    M = network.coupling",
        tests=COMPOSITION,
        what="Con_1a assembled without μ",
    ),
    # -- Thm_1a: Kushner's bound ----------------------------------------------------
    M(
        "kushner-lambda-linear",
        "closeness.py",
        "    lam = alpha_gain * eps * eps\n",
        "    lam = alpha_gain * eps\n",
        tests=KUSHNER,
        what="λ = α(ε) with α linear",
    ),
    M(
        "kushner-branch1-one-step-less",
        "closeness.py",
        "(1.0 - psi_hat / lam) ** horizon",
        "(1.0 - psi_hat / lam) ** max(horizon - 1, 0)",
        tests=KUSHNER,
        what="first branch with T_d − 1 steps",
    ),
    M(
        "kushner-branch2-one-step-less",
        "closeness.py",
        "        q = (1.0 - kappa_K) ** horizon\n",
        "        q = (1.0 - kappa_K) ** max(horizon - 1, 0)\n",
        tests=KUSHNER,
        what="second branch with T_d − 1 steps",
    ),
    M(
        "kushner-branch-condition",
        "closeness.py",
        "    if lam >= psi_hat / kappa_K:",
        "    if lam >= psi_hat:",
        tests=KUSHNER,
        what="first branch whenever λ >= ψ̂",
    ),
    M(
        "kushner-psi-hat-no-rho",
        "closeness.py",
        "        psi_hat = self.cert.rho_gain * self.nu_net + self.cert.psi\n",
        "        psi_hat = self.cert.psi\n",
        tests=KUSHNER,
        what="ψ̂ without ρ_ext(‖ν̂‖∞)",
    ),
    M(
        "kushner-V0-ignored",
        "closeness.py",
        "            kushner_kappa(self.cert), self.cert.alpha_gain, psi_hat, e, "
        "self.horizon, self.V0\n",
        "            kushner_kappa(self.cert), self.cert.alpha_gain, psi_hat, e, "
        "self.horizon, 0.0\n",
        tests=KUSHNER,
        what="V0 dropped",
    ),
    # -- finite abstraction (Python side of the kernel) --------------------------------
    M(
        "mdp-shift-sign",
        "mdp.py",
        "    s = inputs[:, None, :] + dw[None, :, :]",
        "    s = inputs[:, None, :] - dw[None, :, :]",
        tests=STORM,
        what="ν̂ − D̃ŵ instead of ν̂ + D̃ŵ",
    ),
    M(
        "mdp-R-tilde-variance",
        "mdp.py",
        "        sigma = d\n",
        "        sigma = d * d\n",
        tests=STORM,
        what="R̃: variance used as standard deviation",
    ),
    # -- the exact law of the sampled error (ctabs.certificates.exact, docs/exact-law.md) --
    M(
        "exact-drop-Gamma-b-dense",
        "exact.py",
        "            a = Pd @ a + law.gamma_b\n",
        "            a = Pd @ a\n",
        tests=EXACT,
        what="mean recursion without Γb (dense path)",
    ),
    M(
        "exact-drop-Gamma-b-sparse",
        "exact.py",
        "            a = Phi @ a + law.gamma_b\n",
        "            a = Phi @ a\n",
        tests=EXACT,
        what="mean recursion without Γb (elementwise path, Σn_i > DENSE_LIMIT)",
    ),
    M(
        "exact-Sigma-h-no-R-tilde",
        "exact.py",
        "    Sigma_h = _inflate_psd(Sigma + PR @ PR.T)\n",
        "    Sigma_h = _inflate_psd(Sigma)\n",
        tests=EXACT,
        what="Σ_h without P R̃ R̃ᵀ Pᵀ",
    ),
    M(
        "exact-abs-Phi-signed",
        "exact.py",
        "        absPhi = abs(Phi)\n",
        "        absPhi = Phi\n",
        tests=EXACT,
        what="elementwise recursions with Φ instead of |Φ|",
    ),
    M(
        "exact-Sigma-half",
        "exact.py",
        "    Sigma = _inflate_psd(Sigma + err * np.eye(n))\n",
        "    Sigma = 0.5 * _inflate_psd(Sigma + err * np.eye(n))\n",
        tests=EXACT,
        what="one-period noise covariance Σ halved",
    ),
    M(
        "exact-kappa-d-power",
        "exact.py",
        "        geo = sum(kd**j for j in range(k))\n",
        "        geo = kd**k\n",
        tests=EXACT,
        what="s_k with κ_d^k instead of Σ_{j<k} κ_d^j",
    ),
    M(
        "exact-bounded-one-step",
        "exact.py",
        "        geo_half = sum(kd ** (0.5 * j) for j in range(k))\n",
        "        geo_half = min(k, 1)\n",
        tests=EXACT,
        what="‖B_k‖_M from one step only",
    ),
    M(
        "exact-bounded-no-accumulation",
        "exact.py",
        "            bacc = bacc + np.abs(W) @ ub.elem\n",
        "            bacc = np.abs(W) @ ub.elem\n",
        tests=EXACT,
        what="bounded part B_k without the sum over past steps",
    ),
    M(
        "exact-Phi-drop-F",
        "exact.py",
        "    Phi = Ek + Gamma @ s.B @ cert.F\n",
        "    Phi = Ek\n",
        tests=EXACT,
        what="Φ without Γ B F",
    ),
    M(
        "exact-union-max",
        "exact.py",
        "    return float(min(1.0, np.sum(gaussian_terms(law, mo, eps, norm))))\n",
        "    return float(min(1.0, np.max(gaussian_terms(law, mo, eps, norm))))\n",
        tests=EXACT,
        what="max over instants instead of the union bound",
    ),
    M(
        "exact-drop-D-tilde-w",
        "exact.py",
        "            e_w[idx] = np.tile(np.abs(P @ Dt) @ wmax, members.size)\n",
        "            e_w[idx] = 0.0\n",
        tests=EXACT,
        what="bounded part without P D̃ ŵ (elementwise)",
    ),
    M(
        "exact-quantization-quarter",
        "exact.py",
        "        qh = 0.5 * np.abs(eta[idx]).reshape(members.size, ni)\n",
        "        qh = 0.25 * np.abs(eta[idx]).reshape(members.size, ni)\n",
        tests=EXACT,
        what="|q_j| <= η_j/4 instead of η_j/2",
    ),
    M(
        "exact-chi2-one-dof-less",
        "exact.py",
        "            out[k] = float(special.gammaincc(0.5 * n, 0.5 * r * r / sk))\n",
        "            out[k] = float(special.gammaincc(0.5 * max(n - 1, 1), 0.5 * r * r / sk))\n",
        tests=EXACT,
        what="χ² tail with n − 1 degrees of freedom",
    ),
    M(
        "exact-one-sided-tail",
        "exact.py",
        "        tail = special.ndtr(-(t - am) / sp_) + special.ndtr(-(t + am) / sp_)\n",
        "        tail = special.ndtr(-(t - am) / sp_)\n",
        tests=EXACT,
        what="∞-norm tail one-sided (drops Q((t + |m|)/s))",
    ),
    M(
        "exact-w-upper-corner",
        "exact.py",
        "            wmax = np.maximum(np.abs(c.W_hat[0]), np.abs(c.W_hat[1]))\n",
        "            wmax = np.abs(c.W_hat[1])\n",
        tests=EXACT,
        what="|ŵ| bound from the upper corner of Ŵ only",
    ),
    M(
        "exact-drop-nu",
        "exact.py",
        "        e_nu[idx] = (nu[members][:, None] * rown[None, :]).ravel()\n",
        "        e_nu[idx] = 0.0\n",
        tests=EXACT,
        what="bounded part without P ν̂ (elementwise)",
    ),
    # -- looser but valid (neutral) --------------------------------------------------
    M(
        "psi-double",
        "storage.py",
        "psi = phi * (bterm + noise) + L * (delta + r_term + d_term)",
        "psi = 2.0 * (phi * (bterm + noise) + L * (delta + r_term + d_term))",
        unsound=False,
        what="2ψ (sound, loose): caught only by tightness floors",
    ),
    M(
        "kappa-plus",
        "storage.py",
        "    kappa = kb + decay\n",
        "    kappa = kb + decay + 0.5 * (1.0 - kb - decay)\n",
        unsound=False,
        what="κ halfway to 1 (sound, loose): caught only by tightness floors",
    ),
]


def copy_tree(dst: Path) -> None:
    ignore = shutil.ignore_patterns(
        "target", ".git", "__pycache__", ".hypothesis", ".pytest_cache", ".ruff_cache", "*.drn"
    )
    shutil.copytree(ROOT, dst, ignore=ignore, symlinks=True)


def run_tests(tree: Path, tests: tuple[str, ...], timeout: float) -> tuple[str, float, str]:
    """'pass', 'fail' or 'timeout', the seconds it took, and the last output lines."""
    files: list[str] = []
    for pattern in tests:
        files += sorted(str(p.relative_to(tree)) for p in tree.glob(pattern))
    if not files:
        return "no-tests", 0.0, f"no test files match {tests}"
    env = dict(os.environ, PYTHONPATH=str(tree / "python"), PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider"]
    cmd += ["--hypothesis-seed=0", *files]
    t0 = time.monotonic()
    try:
        out = subprocess.run(
            cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=timeout, check=False
        )
    except subprocess.TimeoutExpired:
        return "timeout", time.monotonic() - t0, ""
    tail = "\n".join((out.stdout + out.stderr).strip().splitlines()[-3:])
    return ("pass" if out.returncode == 0 else "fail"), time.monotonic() - t0, tail


def check_import(tree: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(tree / "python"))
    out = subprocess.run(
        [sys.executable, "-c", "import ctabs, ctabs._core; print(ctabs.__file__)"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    got = Path(out.stdout.strip()).resolve()
    if tree.resolve() not in got.parents:
        raise SystemExit(f"the copy does not shadow the installed ctabs: imported {got}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-k", nargs="*", default=[], help="only mutants whose name has a word")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per mutant")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy")
    ap.add_argument("-j", type=int, default=1, help="mutants run in parallel (one copy each)")
    args = ap.parse_args()
    chosen = [m for m in MUTANTS if not args.k or any(w in m.name for w in args.k)]
    if args.list:
        for m in chosen:
            print(f"{m.name:34s} {'unsound' if m.unsound else 'neutral':8s} {m.what}")
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="ctabs-mutants-"))
    trees = [tmp / f"repo{w}" for w in range(max(1, args.j))]
    for tree in trees:
        copy_tree(tree)
        check_import(tree)
    originals = {m.file: (trees[0] / "python" / "ctabs" / m.file).read_text() for m in chosen}
    for m in chosen:
        count = originals[m.file].count(m.old)
        if count != 1:
            raise SystemExit(f"mutant {m.name}: the pattern occurs {count} times in {m.file}")
    every = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
    print(f"copies: {tmp}")
    status, secs, tail = run_tests(trees[0], every, args.timeout)
    print(f"baseline {' '.join(every)}: {status} ({secs:.0f} s)", flush=True)
    if status != "pass":
        print(tail)
        return 1
    lock = threading.Lock()
    rows = []

    def work(w: int) -> None:
        tree = trees[w]
        for m in chosen[w :: len(trees)]:
            path = tree / "python" / "ctabs" / m.file
            path.write_text(originals[m.file].replace(m.old, m.new, 1))
            try:
                status, secs, tail = run_tests(tree, m.tests, args.timeout)
            finally:
                path.write_text(originals[m.file])
            verdict = {"pass": "survived", "fail": "killed"}.get(status, status)
            kind = "unsound" if m.unsound else "neutral"
            with lock:
                rows.append((m, verdict, secs))
                print(f"{verdict:8s} {kind:8s} {m.name:34s} {secs:6.0f} s  {m.what}", flush=True)
                if verdict == "killed":
                    print("         " + (tail.splitlines()[-1] if tail else status), flush=True)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(len(trees))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    undecided = [m.name for m, v, _ in rows if v not in ("survived", "killed")]
    if undecided:
        print(f"timed out or no tests (neither killed nor survived): {undecided}")
    bad = [m for m, v, _ in rows if v == "survived" and m.unsound]
    neutral = [m for m, v, _ in rows if v == "survived" and not m.unsound]
    n_unsound = sum(1 for m, _, _ in rows if m.unsound)
    print(
        f"\n{len(rows)} mutants: {n_unsound - len(bad)}/{n_unsound} unsound killed, "
        f"{len(bad)} unsound survived {[m.name for m in bad]}; "
        f"{len(neutral)} neutral survived {[m.name for m in neutral]}"
    )
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
