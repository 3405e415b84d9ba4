"""The ``ctabs`` command.

``ctabs run FILE [--out DIR] [--mode sound|paper] [--paths N] [--quiet]``
    the whole pipeline; writes results.json, report.md and figures into DIR. With
    ``--workers N`` its tasks run on a local Dask cluster of N worker processes, with
    ``--scheduler ADDRESS`` on an existing one (docs/distributed.md); ``--store DIR``
    keeps the per-class policies in DIR (a path every worker sees).
``ctabs check FILE``
    validate the model file and print the certificate summary (no MDPs).
``ctabs export FILE DIR [--format prism|storm|drn]``
    write every distinct subsystem's finite MDP for PRISM or Storm (``export-prism`` is
    the older name, with PRISM's format by default).
``ctabs --version``
    the version of ctabs.

``-v`` / ``-q`` (before or after the command) raise or lower the log level of the
``ctabs`` logger (diagnostics on stderr); ``-q`` also hides progress bars.

Exit status: 0 on success, 2 for a malformed model file or bad usage, 1 for any other
ctabs error (a condition of the method that fails, a solver failure, ...).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ctabs.certificates.modes import MODE_NAMES, mode_of
from ctabs.exceptions import CtabsError, InvalidArgumentError, ModelFileError

if TYPE_CHECKING:
    from ctabs.app.results import RunResult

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


def _summary(res: RunResult) -> str:
    g = res.guarantee
    b = res.bounds
    lines = [
        f"{res.model.name}: N = {res.model.N}, ε = {_fmt(g.eps)}, "
        f"T_d = {g.horizon}, mode = {g.mode}",
        f"  P_abs (abstraction, "
        f"{'robust labels at ε' if g.kind == 'automaton' else 'ε-deflated spec'}) = "
        f"{_p(g.p_abs)}, "
        f"||ν̂||∞ = {_fmt(g.nu_hat_sup)}",
    ]
    for m in MODE_NAMES:
        if m in b:
            lines.append(
                f"  {m:5s}: closeness bound {_p(b[m].closeness_bound)} "
                f"({b[m].closeness_method}), "
                f"P_abs − P_close = {_p(b[m].end_to_end_lower)}"
                + ("  (vacuous)" if b[m].vacuous else "")
                + ("" if mode_of(m).guarantee else "  [not a guarantee]")
            )
    snd = b.get("sound")
    if snd and snd.vacuous:
        extra = ""
        kt = None if snd.budget is None else snd.budget.kappa_tilde_for_closeness_09
        if kt is not None:
            extra = f", or κ̃ ≈ {_fmt(kt)} at this ε"
        lines.append(f"  sound closeness ≥ 0.9 needs ε ≥ {_fmt(snd.eps_for_closeness_09)}{extra}")
    pr = res.paper_reference
    if pr:
        lines.append(
            f"  paper mode with ||ν̂||∞ = {_fmt(pr.nu_hat_sup)}: closeness ≥ "
            f"{_p(pr.closeness_probability_lower)}"
        )
    mc = res.monte_carlo
    if mc:
        c, s = mc.closeness, mc.concrete_spec
        lines.append(
            f"  Monte Carlo ({mc.paths} paths): P(close) = {_p(c.estimate)} "
            f"[{_p(c.ci95[0])}, {_p(c.ci95[1])}], P(spec) = {_p(s.estimate)} "
            f"[{_p(s.ci95[0])}, {_p(s.ci95[1])}]"
        )
    cc = {} if mc is None else mc.curve_checks
    for m, chk in cc.items():
        if not chk.contradicted:
            if m == "sound_inf":
                lines.append(
                    f"  sound bounds above the Monte Carlo interval at all {chk.n_eps} ε "
                    "of the bound-vs-ε curve"
                )
            continue
        rng = ", ".join(f"[{_fmt(lo)}, {_fmt(hi)}]" for lo, hi in chk.eps_ranges)
        who = {"paper": "paper-mode bound", "paper_reference": "paper bound ([paper] ||ν̂||∞)"}
        lines.append(
            f"  {who.get(m, m)} CONTRADICTED by the Monte Carlo interval at ε ∈ {rng}"
            + ("  (not a guarantee)" if m in who else "  — A BUG, please report")
        )
    lines.append(f"  ({g.assumptions})")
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
    from ctabs import __version__

    p.add_argument("--version", action="version", version=f"ctabs {__version__}")
    _verbosity(p, argparse.SUPPRESS)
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
        choices=MODE_NAMES,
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
    where = r.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="run the tasks on a local Dask cluster of N worker processes (needs "
        "ctabs[distributed]); the numbers are identical to the in-process run",
    )
    where.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run the tasks on the Dask cluster whose scheduler is at ADDRESS "
        "(e.g. tcp://scheduler-host:8786)",
    )
    r.add_argument(
        "--memory-limit",
        default=None,
        metavar="SIZE",
        help="memory the Monte Carlo may hold at once, e.g. 4GiB, 500MB or bytes (default "
        "80%% of this machine's; with a cluster also at most a worker's per thread): sets "
        "its chunk size, which changes no number",
    )
    r.add_argument(
        "--store",
        default=None,
        metavar="DIR",
        help="write the per-class policies to a new run-<id>/ directory in DIR, kept "
        "after the run (with --scheduler: a path every worker sees); default with "
        "--workers/--scheduler a temporary directory next to --out",
    )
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
    formats = (
        "Formats: 'prism' writes DIR/class<c>.tra, .sta, .lab in PRISM's explicit format "
        "(prism -importtrans class0.tra -importlabels class0.lab -mdp; .sta gives each "
        "state's cell indices and, after them, its cell centre); 'storm' writes "
        "DIR/class<c>.tra, .lab in Storm's explicit format (a model-type line 'mdp' instead "
        "of PRISM's count header: stormpy.build_model_from_explicit, storm --explicit); "
        "'drn' writes DIR/class<c>.drn (stormpy.build_model_from_drn, storm "
        "--explicit-drn). Labels: 'safe' (the ε-deflated safe states), 'target' "
        "(reach-avoid), 'init' (the initial states). A subsystem with internal inputs "
        "(D_tilde) is written as the worst case over ŵ of its synthesized controller, "
        "unrolled over the horizon: check it with Pmin, not Pmax."
    )
    for name, fmt_default, hlp in (
        ("export", "prism", "write the finite MDPs for PRISM or Storm"),
        ("export-prism", "prism", "the older name of `export` (PRISM's format by default)"),
    ):
        e = sub.add_parser(
            name,
            help=hlp,
            description="Write each distinct subsystem's finite MDP for cross-checks in "
            "PRISM or Storm. " + formats,
            epilog=epilog,
        )
        e.add_argument("file", help="the TOML model file")
        e.add_argument("dir", help="output directory (created if missing)")
        e.add_argument(
            "--format",
            choices=("prism", "storm", "drn"),
            default=fmt_default,
            help=f"the file format (default {fmt_default})",
        )
        e.add_argument("--quiet", action="store_true", help="print nothing but errors")
    for sp_ in (r, c, *[sub.choices[n] for n in ("export", "export-prism")]):
        _verbosity(sp_, argparse.SUPPRESS)
    return p


def _verbosity(p: argparse.ArgumentParser, default: object) -> None:
    """``-v`` / ``-q`` on the main parser and on each command (either place works; the
    default SUPPRESS keeps a command's parser from resetting the main parser's count)."""
    p.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=default,
        help="debug diagnostics on stderr (the default level is info)",
    )
    p.add_argument(
        "--debug",
        action="store_true",
        default=default,
        help="show the Python traceback of an unexpected error instead of one line",
    )
    p.add_argument(
        "-q",
        dest="quietness",
        action="count",
        default=default,
        help="fewer diagnostics: warnings only, no progress bars (-qq: errors only)",
    )


def _setup_logging(verbose: int, quietness: int) -> None:
    level = {-2: logging.ERROR, -1: logging.WARNING, 0: logging.INFO}.get(
        verbose - quietness, logging.DEBUG if verbose > quietness else logging.ERROR
    )
    log = logging.getLogger("ctabs")
    log.setLevel(level)
    if not any(getattr(h, "_ctabs_cli", False) for h in log.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("ctabs: %(levelname)s: %(message)s"))
        h._ctabs_cli = True  # type: ignore[attr-defined]
        log.addHandler(h)


_UNITS = {
    "": 1,
    "b": 1,
    "k": 2**10,
    "kib": 2**10,
    "kb": 10**3,
    "m": 2**20,
    "mib": 2**20,
    "mb": 10**6,
    "g": 2**30,
    "gib": 2**30,
    "gb": 10**9,
    "t": 2**40,
    "tib": 2**40,
    "tb": 10**12,
}


def parse_size(text: str) -> int | None:
    """Bytes of a size such as ``4GiB``, ``4G`` (binary), ``500MB`` (decimal) or ``1e9``;
    None unless it is a whole number of bytes >= 1."""
    import re

    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z]*)\s*", text)
    if m is None or m.group(2).lower() not in _UNITS:
        return None
    from decimal import Decimal, InvalidOperation

    try:
        value = Decimal(m.group(1)) * _UNITS[m.group(2).lower()]
    except InvalidOperation:
        return None
    # exact decimal arithmetic: 1.1GB is 1 100 000 000 bytes, not a rounding of it
    if not (1 <= value < 2**64 and value == value.to_integral_value()):
        return None
    return int(value)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ctabs`` command; returns the exit status.

    Every failure is one line on stderr, ``ctabs: error: …``; an exception ctabs did not
    foresee too (a bug: ``--debug`` shows its traceback instead).
    """
    args = _parser().parse_args(argv)
    try:
        return _main(args)
    except (MemoryError, RecursionError) as exc:
        if getattr(args, "debug", False):
            raise
        what = "out of memory" if isinstance(exc, MemoryError) else "nesting too deep"
        print(f"ctabs: error: {what} ({type(exc).__name__})", file=sys.stderr)
        return 1
    except OSError as exc:
        if getattr(args, "debug", False):
            raise
        where = f" {exc.filename}" if exc.filename else ""
        print(f"ctabs: error: cannot access{where}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except Exception as exc:
        if getattr(args, "debug", False):
            raise
        msg = " ".join(str(exc).split())[:400]
        print(
            f"ctabs: error: unexpected {type(exc).__name__}: {msg} (a bug in ctabs: rerun "
            "with --debug for the traceback and please report it)",
            file=sys.stderr,
        )
        return 1


def _writable_dir(path: str) -> int | None:
    """Create ``path`` (a directory) and probe it with a file; the exit status on failure."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        print(f"ctabs: error: {path} is an existing file, not a directory", file=sys.stderr)
        return 2
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as exc:
        print(f"ctabs: error: cannot write to {path}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return None


def _main(args: argparse.Namespace) -> int:
    quietness = getattr(args, "quietness", 0)
    if getattr(args, "quiet", False):
        quietness = max(quietness, 1)  # --quiet: warnings and errors only
    _setup_logging(getattr(args, "verbose", 0), quietness)
    if quietness > 0:
        args.quiet = True
    from ctabs.app.modelfile import load_model

    try:
        model = load_model(args.file)
        if args.command == "run":
            from ctabs.app.pipeline import run

            if args.paths is not None and args.paths < 1:
                print("ctabs: error: --paths must be >= 1", file=sys.stderr)
                return 2
            from ctabs.app.report import output_name

            if args.workers is not None and args.workers < 1:
                print("ctabs: error: --workers must be >= 1", file=sys.stderr)
                return 2
            memory_limit = None
            if args.memory_limit is not None:
                memory_limit = parse_size(args.memory_limit)
                if memory_limit is None:
                    print(
                        "ctabs: error: --memory-limit: need a size such as 4GiB, 500MB or a "
                        f"number of bytes >= 1, got {args.memory_limit!r}",
                        file=sys.stderr,
                    )
                    return 2
            out = args.out if args.out is not None else f"out/{output_name(model.name)}"
            cluster = client = None
            try:
                if args.workers is not None:
                    from ctabs.app.distributed import local_cluster

                    cluster, client = local_cluster(args.workers)
                elif args.scheduler is not None:
                    from ctabs.app.distributed import connect

                    client = connect(args.scheduler)
                from ctabs._interrupt import sigint_guard

                with sigint_guard():
                    res = run(
                        model,
                        out=out,
                        mode=args.mode,
                        quiet=args.quiet,
                        simulate=not args.no_simulation,
                        paths=args.paths,
                        seed=args.seed,
                        client=client,
                        store=args.store,
                        memory_limit=memory_limit,
                    )
            finally:
                if client is not None:
                    client.close()
                if cluster is not None:
                    cluster.close()
            print(_summary(res))
            figs = "figures" if res.simulation is not None else "no figures (--no-simulation)"
            print(f"  wrote {out}/results.json, {out}/report.md, {out}/controllers/ and {figs}")
        elif args.command == "check":
            from ctabs.app.pipeline import check_model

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
                            + (
                                f", reduced order: n̂ = {cert['n_hat']} of n = {cert['n']} "
                                f"({cert['P_source']} P)"
                                if cert.get("n_hat", 0) < cert.get("n", 0)
                                else ""
                            )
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
            from ctabs.app.pipeline import export_model

            bad = _writable_dir(args.dir)
            if bad is not None:
                return bad
            files = export_model(model, args.dir, format=args.format)
            if not args.quiet:
                for f in files:
                    print(f)
    except ModelFileError as exc:
        print(f"ctabs: error: {exc}", file=sys.stderr)
        return 2
    except InvalidArgumentError as exc:
        # bad usage (an option's value, a model value the API refuses), unless the
        # environment is at fault (an unwritable --out)
        msg = " ".join(str(exc).split())
        print(f"ctabs: error: {msg}", file=sys.stderr)
        return 1 if isinstance(exc.__cause__, OSError) else 2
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
