"""The ``ctabs`` command.

``ctabs run FILE [--out DIR] [--mode sound|paper] [--paths N] [--quiet]``
    the whole pipeline; writes results.json, report.md and figures into DIR.
``ctabs check FILE``
    validate the model file and print the certificate summary (no MDPs).
``ctabs export-prism FILE DIR``
    write every distinct subsystem's finite MDP in PRISM's explicit format.

Exit status: 0 on success, 2 for a malformed model file or bad usage, 1 for any other
ctabs error (a condition of the method that fails, a solver failure, ...).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from ctabs.exceptions import CtabsError, ModelFileError

__all__ = ["main"]


def _p(x: float | None) -> str:
    """A probability; next to 1 it is shown as its distance from 1."""
    if x is not None and 0.9999 < x < 1:
        return f"1 − {1 - x:.3e}"
    return _fmt(x)


def _fmt(x: float | None) -> str:
    if x is None:
        return "—"
    return f"{x:.4g}" if 1e-3 <= abs(x) < 1e5 or x == 0 else f"{x:.3e}"


def _summary(res: dict) -> str:
    g = res["guarantee"]
    b = res["bounds"]
    lines = [
        f"{res['model']['name']}: N = {res['model']['N']}, ε = {_fmt(g['eps'])}, "
        f"T_d = {g['horizon']}, mode = {g['mode']}",
        f"  P_abs (abstraction, ε-deflated spec) = {_p(g['p_abs'])}, "
        f"||ν̂||∞ = {_fmt(g['nu_hat_sup'])}",
    ]
    for m in ("sound", "paper"):
        if m in b:
            lines.append(
                f"  {m:5s}: closeness bound {_p(b[m]['closeness_bound'])}, "
                f"P_abs − P_close = {_p(b[m]['end_to_end_lower'])}"
                + ("  (vacuous)" if b[m]["vacuous"] else "")
                + ("" if m == "sound" else "  [not a guarantee]")
            )
    snd = b.get("sound")
    if snd and snd["vacuous"]:
        extra = ""
        kt = snd.get("kappa_tilde_for_closeness_0.9")
        if kt is not None:
            extra = f", or κ̃ ≈ {_fmt(kt)} at this ε"
        lines.append(
            f"  sound closeness ≥ 0.9 needs ε ≥ {_fmt(snd['eps_for_closeness_0.9'])}{extra}"
        )
    pr = res.get("paper_reference")
    if pr:
        lines.append(
            f"  paper mode with ||ν̂||∞ = {_fmt(pr['nu_hat_sup'])}: closeness ≥ "
            f"{_p(pr['closeness_probability_lower'])}"
        )
    mc = res.get("monte_carlo")
    if mc:
        c, s = mc["closeness"], mc["concrete_spec"]
        lines.append(
            f"  Monte Carlo ({mc['paths']} paths): P(close) = {_p(c['estimate'])} "
            f"[{_p(c['ci95'][0])}, {_p(c['ci95'][1])}], P(spec) = {_p(s['estimate'])} "
            f"[{_p(s['ci95'][0])}, {_p(s['ci95'][1])}]"
        )
    cc = (mc or {}).get("curve_checks") or {}
    for m, chk in cc.items():
        if not chk["contradicted"]:
            if m == "sound":
                lines.append(
                    f"  sound bound above the Monte Carlo interval at all {chk['n_eps']} ε "
                    "of the bound-vs-ε curve"
                )
            continue
        rng = ", ".join(f"[{_fmt(a)}, {_fmt(b)}]" for a, b in chk["eps_ranges"])
        who = {"paper": "paper-mode bound", "paper_reference": "paper bound ([paper] ||ν̂||∞)"}
        lines.append(
            f"  {who.get(m, m)} CONTRADICTED by the Monte Carlo interval at ε ∈ {rng}"
            + ("  — A BUG, please report" if m == "sound" else "  (not a guarantee)")
        )
    lines.append(f"  ({g['assumptions']})")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    epilog = (
        "Exit status: 0 success, 2 malformed model file or bad usage, 1 any other ctabs "
        "error (a condition of the method fails, a solver fails, ...). Model-file format: "
        "docs/model-file.md in the repository."
    )
    p = argparse.ArgumentParser(
        prog="ctabs",
        description="Compositional finite abstractions, controllers and guarantees for "
        "networks of continuous-time stochastic affine systems (Nejati & Zamani, with "
        "sound constants by default).",
        epilog="Example: ctabs run examples/rooms100.toml --out out/rooms100. " + epilog,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser(
        "run",
        help="run the whole pipeline on a model file",
        description="Certificates, composition, ε-deflated spec, one MDP and controller "
        "per distinct subsystem, closeness and end-to-end bounds, refinement and the "
        "closed-loop Monte Carlo check. Writes results.json, report.md and PNG figures.",
        epilog=epilog,
    )
    r.add_argument("file", help="the TOML model file")
    r.add_argument("--out", default=None, help="output directory (default out/<model name>)")
    r.add_argument(
        "--mode",
        choices=("sound", "paper"),
        default=None,
        help="which constants drive the guarantee (default: the file's options.mode); the "
        "other mode is reported beside it. Paper mode is not a guarantee.",
    )
    r.add_argument(
        "--paths", type=int, default=None, help="Monte Carlo paths (default simulation.paths)"
    )
    r.add_argument("--seed", type=int, default=None, help="seed (default simulation.seed)")
    r.add_argument("--no-simulation", action="store_true", help="skip the Monte Carlo check")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    c = sub.add_parser(
        "check",
        help="validate a model file and print the certificates",
        description="Validate the model file, synthesize the certificates (both modes) "
        "and compose them; no MDPs, no simulation.",
        epilog=epilog,
    )
    c.add_argument("file", help="the TOML model file")
    c.add_argument("--json", action="store_true", help="print the full JSON summary")
    c.add_argument("--quiet", action="store_true", help="no progress output")
    e = sub.add_parser(
        "export-prism",
        help="write the finite MDPs in PRISM's explicit format",
        description="Write each distinct subsystem's finite MDP as DIR/class<c>.tra, .sta, "
        ".lab (label 'safe': the ε-deflated safe states; 'init': the initial states), for "
        "cross-checks with Storm or PRISM.",
        epilog=epilog,
    )
    e.add_argument("file", help="the TOML model file")
    e.add_argument("dir", help="output directory (created if missing)")
    e.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ctabs`` command; returns the exit status."""
    args = _parser().parse_args(argv)
    from ctabs.modelfile import load_model

    try:
        model = load_model(args.file)
        if args.command == "run":
            from ctabs.pipeline import run

            if args.paths is not None and args.paths < 1:
                print("ctabs: error: --paths must be >= 1", file=sys.stderr)
                return 2
            out = args.out if args.out is not None else f"out/{model.name}"
            res = run(
                model,
                out=out,
                mode=args.mode,
                quiet=args.quiet,
                simulate=not args.no_simulation,
                paths=args.paths,
                seed=args.seed,
            )
            print(_summary(res.to_dict()))
            print(f"  wrote {out}/results.json, {out}/report.md and figures")
        elif args.command == "check":
            from ctabs.pipeline import check_model

            info = check_model(model, quiet=args.quiet)
            if args.json:
                print(json.dumps(info, indent=2, ensure_ascii=False))
            else:
                print(f"{info['model']}: N = {info['N']}, {len(info['classes'])} distinct")
                for i, c in enumerate(info["classes"]):
                    for m, cert in c["certificates"].items():
                        print(
                            f"  class {i} ({c['members']}) {m:5s}: κ̃ = "
                            f"{_fmt(cert['kappa_tilde'])}, κ = {_fmt(cert['kappa'])}, ψ = "
                            f"{_fmt(cert['psi'])}, ρ gain = {_fmt(cert['rho_gain'])}, α gain = "
                            f"{_fmt(cert['alpha_gain'])}, δ = {_fmt(c['delta'])}"
                        )
                    for m, err in c["certificate_errors"].items():
                        print(f"  class {i} {m}: {err}")
                for m, n in info["network"].items():
                    print(
                        f"  network {m:5s}: κ = {_fmt(n['kappa'])}, ψ = {_fmt(n['psi'])}, "
                        f"ρ gain = {_fmt(n['rho_gain'])}, α gain = {_fmt(n['alpha_gain'])}, "
                        f"Con_1a holds = {n['holds']} (margin {_fmt(n['margin'])})"
                    )
                for m, err in info["network_errors"].items():
                    print(f"  network {m}: {err}")
                for i, c in enumerate(info["classes"]):
                    if c.get("w_hat"):
                        w = c["w_hat"]
                        print(
                            f"  class {i}: internal inputs ŵ: {w['n_reachable']} reachable "
                            f"values, the MDP ranges over {w['n_points']} ({w['source']})"
                        )
        else:
            from ctabs.pipeline import export_prism

            files = export_prism(model, args.dir)
            if not args.quiet:
                for f in files:
                    print(f)
    except ModelFileError as exc:
        print(f"ctabs: error: {exc}", file=sys.stderr)
        return 2
    except CtabsError as exc:
        msg = " ".join(str(exc).split())
        print(f"ctabs: error: {type(exc).__name__}: {msg}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ctabs: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `ctabs run ... | head`
        return 0
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
