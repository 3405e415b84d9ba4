"""Outputs of a run: ``results.json``, ``report.md`` and PNG figures.

Everything is written into a fresh temporary directory next to the target and renamed
into place at the end, so the output directory never holds a half-written result.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ctabs.app.results import CurveCheck, Estimate, RunResult
from ctabs.certificates.modes import MODE_NAMES, mode_of
from ctabs.exceptions import InvalidArgumentError
from ctabs.simulation.stats import clopper_pearson

log = logging.getLogger("ctabs")

__all__ = [
    "write_outputs",
    "prepare_output",
    "output_name",
    "render_report",
    "write_figures",
    "write_controllers",
]

FIGURES = {
    "trajectories": "fig_trajectories.png",
    "inputs": "fig_inputs.png",
    "closeness": "fig_closeness.png",
    "bound_vs_eps": "fig_bound_vs_eps.png",
    "automaton_plane": "fig_automaton_plane.png",  # automaton specs on planar outputs only
}

_BOX_COLOURS = ("tab:green", "tab:blue", "tab:red", "tab:orange", "tab:purple", "tab:olive")


def output_name(name: str) -> str:
    """``name`` made safe as one path component: letters, digits, ``.``, ``_``, ``-`` kept,
    anything else (``/``, ``..``, spaces, control characters) replaced by ``_``, no leading
    dot; ``"model"`` if nothing is left. A model named ``"../escaped"`` stays inside its
    output folder."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", str(name)).lstrip(".")
    return safe[:120] or "model"


# Free space required in the output's file system before a run starts: results.json,
# report.md, four PNG figures and the controllers take a few MB on the shipped examples.
_MIN_FREE_BYTES = 16 << 20
_RESULTS = "results.json"


def _umask() -> int:
    m = os.umask(0o022)
    os.umask(m)
    return m


def _stale_siblings(out: Path) -> list[Path]:
    """Hidden ``.<name>.tmp-<pid>-…`` / ``.old-<pid>-…`` directories next to ``out`` left
    by a run whose process no longer exists."""
    stale = []
    pat = re.compile(rf"^\.{re.escape(out.name)}\.(tmp|old)-(\d+)-")
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return []
    legacy = re.compile(rf"^\.{re.escape(out.name)}\.(tmp|old)-[^\d]")
    for e in entries:
        if legacy.match(e.name) and e.is_dir():
            # from a version that did not record its process id: say where it is
            log.warning("%s was left by an interrupted run; remove it", e)
            continue
        m = pat.match(e.name)
        if m is None or not e.is_dir():
            continue
        pid = int(m.group(2))
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            stale.append(e)
        except (PermissionError, OverflowError, OSError):
            pass
    return stale


def _out_error(out: Path, why: str, exc: OSError | None = None) -> InvalidArgumentError:
    err = InvalidArgumentError(f"out: cannot write the results to {out}: {why}", "out")
    err.__cause__ = exc
    return err


def prepare_output(out: str | Path) -> Path:
    """Check, before a run, that ``out`` can receive its results; returns it resolved.

    ``out`` must be a missing path, an empty directory or the directory of an earlier
    run (it holds ``results.json``); its parent is created (honouring the umask), must
    be writable and have some free space. Hidden temporary directories left next to
    ``out`` by an interrupted run are removed.

    Raises
    ------
    InvalidArgumentError
        Naming ``out`` and the reason. When the reason is the environment (permissions,
        a full disk, a path below a regular file) its ``__cause__`` is the ``OSError``.
    """
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise _out_error(out, "it is an existing file, not a directory (it is left untouched)")
    if out.is_dir():
        try:
            content = [c.name for c in out.iterdir()]
        except OSError as exc:
            raise _out_error(out, exc.strerror or str(exc), exc) from exc
        if content and _RESULTS not in content:
            raise _out_error(
                out,
                "it is a non-empty directory that does not hold an earlier ctabs result "
                "(no results.json); choose a new or empty directory",
            )
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise _out_error(out, "a parent of it is a regular file, not a directory", exc) from exc
    except NotADirectoryError as exc:
        raise _out_error(out, "a parent of it is a regular file, not a directory", exc) from exc
    except OSError as exc:
        raise _out_error(out, exc.strerror or str(exc), exc) from exc
    for d in _stale_siblings(out):
        shutil.rmtree(d, ignore_errors=True)
        log.info("removed %s, left by an interrupted run", d)
    try:
        probe = Path(tempfile.mkdtemp(prefix=f".{out.name}.probe-{os.getpid()}-", dir=out.parent))
        try:
            with open(probe / "probe", "wb") as fh:
                fh.write(b"\0" * 4096)
                fh.flush()
                os.fsync(fh.fileno())
        finally:
            shutil.rmtree(probe, ignore_errors=True)
        free = shutil.disk_usage(out.parent).free
    except OSError as exc:
        raise _out_error(out, exc.strerror or str(exc), exc) from exc
    if free < _MIN_FREE_BYTES:
        raise _out_error(
            out,
            f"only {free} bytes free on its file system (at least {_MIN_FREE_BYTES} needed)",
            OSError(28, "No space left on device"),
        )
    return out


def write_outputs(result: Any, model: Any, out: str | Path) -> Path:
    """Write results.json, report.md and the figures into ``out`` atomically.

    ``out`` is checked first as by :func:`prepare_output` (an existing file is never
    replaced). Everything goes to a hidden temporary directory next to ``out``, renamed
    into place at the end; a run interrupted before that leaves the temporary directory
    behind, and the next run to the same ``out`` removes it. Directories are created with
    the umask's permissions.

    Returns
    -------
    Path
        The output directory.
    """
    out = prepare_output(out)
    pid = os.getpid()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{pid}-", dir=out.parent))
    try:
        # mkdtemp makes 0700; the result is an ordinary directory for its owner's umask.
        os.chmod(tmp, 0o777 & ~_umask())
        figs = write_figures(result, model, tmp)
        data = dict(result.to_dict())
        data["figures"] = figs
        data["controllers"] = write_controllers(result, tmp / "controllers")
        with open(tmp / _RESULTS, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, ensure_ascii=False, allow_nan=False)
            fh.write("\n")
        (tmp / "report.md").write_text(render_report(result, figs), encoding="utf-8")
        old = None
        if out.is_dir():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{pid}-", dir=out.parent))
            os.rename(out, old / "x")
        elif out.exists():
            raise _out_error(out, "it became an existing file during the run (left untouched)")
        os.rename(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def write_controllers(result: Any, directory: Path) -> dict[str, Any]:
    """Each class's refined controller as ``directory/class<c>.json`` + ``.npz`` (see
    :meth:`ctabs.Controller.save`) and an ``index.json`` listing them in class order;
    ``ctabs.load_controller`` reads them back. Returns what results.json records."""
    ctrls = list(getattr(result, "controllers", None) or [])
    if not ctrls:
        return {}
    directory.mkdir(parents=True, exist_ok=True)
    names = []
    for i, c in enumerate(ctrls):
        js, _ = c.save(directory, f"class{i}")
        names.append(js.name)
    (directory / "index.json").write_text(
        json.dumps({"format": "ctabs-controllers", "classes": names}, indent=2) + "\n",
        encoding="utf-8",
    )
    return {"directory": directory.name, "classes": [f"{directory.name}/{n}" for n in names]}


# --------------------------------------------------------------------------- figures


def write_figures(result: Any, model: Any, directory: Path) -> dict[str, str]:
    """The paper's Fig. 2 and Fig. 3 analogues and the closeness bound against ε."""
    sim = result.simulation
    if sim is None:
        return {}
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    g = result.guarantee
    eps = float(g.eps)
    out: dict[str, str] = {}
    rep = sim.record_index
    sub = model.subsystems[rep]
    C1 = sub.C1
    P = _class_of(result, model, rep)
    T = sim.horizon
    tau = sim.tau
    unit = getattr(model, "time_unit", None)
    t_label = f"t [{unit}]" if unit else "t (in the unit of τ)"
    tk_label = f"t = kτ [{unit}]" if unit else "t = kτ (in the unit of τ)"
    n_plot = int(getattr(getattr(model, "simulation", None), "plot_paths", 20))
    target = sub.target if g.kind == "reach_avoid" else None

    # Fig. 2: closed-loop trajectories of a representative subsystem with the safe band
    y = sim.record_xi @ C1.T  # (paths, fine, q1)
    yh = sim.record_x_hat @ (C1 @ P).T
    q1 = y.shape[-1]
    span = float(np.ptp(y)) if y.size else 0.0
    band = float(np.min(sub.safe.upper - sub.safe.lower))
    zoom = y.size > 0 and span < 0.1 * band
    ncol = 2 if zoom else 1
    fig, axes = plt.subplots(q1, ncol, figsize=(7 * ncol, 3.2 * q1), squeeze=False)
    kk = np.arange(T + 1) * tau
    for j in range(q1):
        for col in range(ncol):
            ax = axes[j, col]
            lo, hi = sub.safe.lower[j], sub.safe.upper[j]
            if col == 0 and g.kind == "automaton":
                # no safe set: the automaton's propositions are boxes in the plane of ζ1
                ax.axhspan(lo, hi, color="tab:gray", alpha=0.08, label="C1 X")
            elif col == 0:
                ax.axhspan(lo, hi, color="tab:green", alpha=0.12, label="safe set")
                if hi - lo >= 2 * eps:
                    ax.axhline(lo + eps, color="tab:green", ls=":", lw=1, label="ε-deflated set")
                    ax.axhline(hi - eps, color="tab:green", ls=":", lw=1)
                if target is not None:
                    tlo, thi = target.lower[j], target.upper[j]
                    ax.axhspan(tlo, thi, color="tab:blue", alpha=0.15, label="target set")
                    if thi - tlo >= 2 * eps:
                        ax.axhline(
                            tlo + eps, color="tab:blue", ls=":", lw=1, label="ε-deflated target"
                        )
                        ax.axhline(thi - eps, color="tab:blue", ls=":", lw=1)
            for i in range(y.shape[0]):
                ax.plot(sim.times_fine, y[i, :, j], lw=0.8, alpha=0.8)
            if y.shape[0]:
                ax.step(
                    kk, yh[0, :, j], where="post", color="k", lw=1.2, label="abstract ζ̂ (path 1)"
                )
            ax.set_xlabel(t_label)
            ax.set_ylabel(f"ζ1[{j}] of subsystem {rep}")
            if col == 0:
                ax.legend(loc="upper right", fontsize=8)
                ax.set_title(
                    f"closed-loop trajectories ({y.shape[0]} paths) of subsystem {rep}",
                    fontsize=9,
                )
            else:
                ax.set_title("zoom (the safe band is far outside)", fontsize=9)
    fig.tight_layout()
    fig.savefig(directory / FIGURES["trajectories"], dpi=110)
    plt.close(fig)
    out["trajectories"] = FIGURES["trajectories"]

    props = getattr(sub, "propositions", None)
    if g.kind == "automaton" and props and q1 == 2:
        # an automaton on planar outputs: the propositions' boxes and the paths in the plane
        fig, ax = plt.subplots(figsize=(6, 6))
        for c, (name, box) in zip(itertools.cycle(_BOX_COLOURS), props.items(), strict=False):
            (x0, y0), (x1, y1) = box.lower, box.upper
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=c, alpha=0.2))
            ax.text((x0 + x1) / 2, (y0 + y1) / 2, name, ha="center", va="center", fontsize=12)
        for i in range(y.shape[0]):
            ax.plot(y[i, :, 0], y[i, :, 1], lw=0.8, alpha=0.8)
        if y.shape[0]:
            ax.plot(yh[0, :, 0], yh[0, :, 1], "k.-", lw=1, ms=3, label="abstract ζ̂ (path 1)")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_xlabel(f"ζ1[0] of subsystem {rep}")
        ax.set_ylabel(f"ζ1[1] of subsystem {rep}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(
            f"{y.shape[0]} closed-loop paths and the automaton's propositions\n"
            f"(labels robust at ε = {eps:.3g} on the abstraction)",
            fontsize=9,
        )
        fig.tight_layout()
        fig.savefig(directory / FIGURES["automaton_plane"], dpi=110)
        plt.close(fig)
        out["automaton_plane"] = FIGURES["automaton_plane"]

    # the concrete inputs ν(t) the interface applies along the same paths (Fig. 2 shows
    # them beside the states)
    nu = getattr(sim, "record_nu", None)
    if nu is not None and nu.shape[1] and nu.shape[0]:
        m_in = nu.shape[-1]
        fig, axes = plt.subplots(m_in, 1, figsize=(7, 3.0 * m_in), squeeze=False)
        t_hold = np.append(sim.times_fine[: nu.shape[1]], sim.times_fine[nu.shape[1]])
        for j in range(m_in):
            ax = axes[j, 0]
            for i in range(nu.shape[0]):
                ax.step(t_hold, np.append(nu[i, :, j], nu[i, -1, j]), where="post", lw=0.8)
            for kt in kk:
                ax.axvline(kt, color="0.85", lw=0.5, zorder=0)
            ax.set_xlabel(t_label)
            ax.set_ylabel(f"ν[{j}] of subsystem {rep}")
            ax.set_title(
                f"concrete inputs of the refined controller ({nu.shape[0]} paths; grey: "
                "sampling instants kτ)",
                fontsize=9,
            )
        fig.tight_layout()
        fig.savefig(directory / FIGURES["inputs"], dpi=110)
        plt.close(fig)
        out["inputs"] = FIGURES["inputs"]

    # Fig. 3: realizations of ||ζ(kτ) − ζ̂(k)|| against ε
    npl = min(n_plot, sim.distance.shape[0])
    q99 = np.quantile(sim.distance, 0.99, axis=0)
    top = float(sim.distance[:npl].max()) if npl else 0.0
    dzoom = 0 < max(top, float(q99.max())) < 0.2 * eps
    fig, axes = plt.subplots(1, 2 if dzoom else 1, figsize=(12 if dzoom else 7, 3.6), squeeze=False)
    for col, ax in enumerate(axes[0]):
        for i in range(npl):
            ax.plot(kk, sim.distance[i], marker=".", lw=0.7, alpha=0.7)
        if col == 0:
            ax.axhline(eps, color="r", ls="--", label=f"ε = {eps:.4g}")
        ax.plot(kk, q99, color="k", lw=1.5, label="99 % quantile (all paths)")
        ax.set_xlabel(tk_label)
        ax.set_ylabel("||ζ(kτ) − ζ̂(k)||₂")
        if col == 0:
            ax.set_title(f"{npl} realizations of the output distance (network of {model.N})")
            ax.legend(fontsize=8)
        else:
            ax.set_title("zoom (ε is far above)", fontsize=9)
    fig.tight_layout()
    fig.savefig(directory / FIGURES["closeness"], dpi=110)
    plt.close(fig)
    out["closeness"] = FIGURES["closeness"]

    # closeness bound as a function of ε
    cv = result.bound_curve
    if cv is not None:
        fig, ax = plt.subplots(figsize=(9.5, 4.4))
        floor = 1e-12
        e_ax = np.asarray(cv["eps"])

        def show(y: Any) -> np.ndarray:
            return np.clip(np.asarray(y, dtype=float), floor, 1.0)

        styles = {
            "gaussian_inf": ("-", "tab:blue", "exact law, ∞-norm (sound)"),
            "gaussian_2": ("-", "tab:green", "exact law, 2-norm (sound)"),
            "kushner": ("-.", "tab:purple", "Kushner Thm_1a, corrected (sound, 2-norm)"),
        }
        for name, y in (cv.get("methods") or {}).items():
            ls, color, lab = styles.get(name, ("-", None, name))
            ax.plot(e_ax, show(y), ls, color=color, label=lab)
        if "paper" in cv:
            ax.plot(
                e_ax, show(cv["paper"]), "--", color="tab:orange", label="paper mode (not sound)"
            )
        if "paper_reference" in cv:
            ax.plot(
                e_ax,
                show(cv["paper_reference"]),
                ":",
                color="tab:orange",
                label=f"paper mode, ||ν̂||∞ = {cv['paper_reference_nu']:.4g} ([paper])",
            )
        for key, color, lab in (("mc_inf", "k", "∞-norm"), ("mc", "0.45", "2-norm")):
            if key not in cv:
                continue
            ax.fill_between(
                e_ax, show(cv[f"{key}_lo"]), show(cv[f"{key}_hi"]), color=color, alpha=0.15, lw=0
            )
            ax.plot(e_ax, show(cv[key]), color=color, lw=1.2, label=f"Monte Carlo, {lab} (95 % CI)")
        ax.axvline(eps, color="r", ls="--", lw=1, label=f"chosen ε = {eps:.4g}")
        ax.set_xlabel("ε (log scale)")
        ax.set_ylabel("P(sup_k ||ζ(kτ) − ζ̂(k)|| ≥ ε) (log scale)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(floor, 1.5)
        _log_ticks(ax, float(np.min(e_ax)), float(np.max(e_ax)))
        ax.set_title(
            f"closeness: formal upper bounds vs Monte Carlo ({cv.get('paths', '?')} paths)\n"
            f"(values below {floor:g} drawn at {floor:g})",
            fontsize=10,
        )
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        fig.tight_layout()
        fig.savefig(directory / FIGURES["bound_vs_eps"], dpi=110)
        plt.close(fig)
        out["bound_vs_eps"] = FIGURES["bound_vs_eps"]
    return out


def _log_ticks(ax: Any, lo: float, hi: float) -> None:
    """Few, plain-decimal labels on a log axis (matplotlib's minor labels 2×10⁻¹,
    3×10⁻¹, ... collide)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    decades = np.log10(hi / lo) if lo > 0 else 10.0
    subs = (1.0, 2.0, 5.0) if decades <= 2.5 else (1.0,)
    ax.xaxis.set_major_locator(LogLocator(base=10.0, subs=subs))
    ax.xaxis.set_minor_locator(LogLocator(base=10.0, subs=tuple(float(k) for k in range(1, 10))))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.xaxis.set_major_formatter(
        FuncFormatter(lambda v, _: f"{v:.6g}" if 1e-3 <= v < 1e4 else f"{v:.0e}")
    )


def _class_of(result: RunResult, model: Any, i: int) -> np.ndarray:
    """P of the certificate of subsystem i (in the run's mode)."""
    for c in result.classes:
        if i in c.member_indices:
            return np.asarray(c.certificates[result.mode].P, dtype=float)
    return np.eye(model.subsystems[i].n)


# --------------------------------------------------------------------------- report


def _f(x: Any, digits: int = 4) -> str:
    if x is None:
        return "—"
    if isinstance(x, str):
        return x
    if isinstance(x, bool):
        return str(x)
    x = float(x)
    if x == 0:
        return "0"
    if abs(x) >= 1e-3 and abs(x) < 1e5:
        return f"{x:.{digits}g}"
    return f"{x:.{digits - 1}e}"


def _p(x: Any, digits: int = 4) -> str:
    """A probability; next to 1 it is shown as its distance from 1."""
    if isinstance(x, int | float) and not isinstance(x, bool) and 0.9999 < float(x) < 1:
        return f"1 − {1 - float(x):.{digits - 1}e}"
    return _f(x, digits)


def _vec(v: Any) -> str:
    """A vector as numbers: ``0.5`` for one entry, ``(0.5, 1)`` for several."""
    xs = [_f(x) for x in np.asarray(v, dtype=float).ravel()]
    return xs[0] if len(xs) == 1 else "(" + ", ".join(xs) + ")"


def _mat(a: Any) -> str:
    """A matrix as rows separated by semicolons, ``[1, 0; 0, 1]`` (a 1 × 1 as a number)."""
    m = np.atleast_2d(np.asarray(a, dtype=float))
    if m.size == 1:
        return _f(float(m.ravel()[0]))
    return "[" + "; ".join(", ".join(_f(x) for x in row) for row in m) + "]"


def _box(lower: Any, upper: Any) -> str:
    """A box as a product of intervals, ``[20.3, 20.7] × [0, 1]``."""
    lo = np.asarray(lower, dtype=float).ravel()
    hi = np.asarray(upper, dtype=float).ravel()
    return " × ".join(f"[{_f(a)}, {_f(c)}]" for a, c in zip(lo, hi, strict=True))


def _vals(v: Any, fmt: Any = None) -> str:
    """The distinct values a quantity takes over a class's members, as numbers."""
    fmt = fmt or _f
    xs = list(np.asarray(v, dtype=float).ravel())
    if len(xs) == 1:
        return fmt(xs[0])
    return f"{fmt(min(xs))} to {fmt(max(xs))} ({len(xs)} values over the members)"


def _ci(e: Estimate) -> str:
    lo, hi = e.ci95
    return f"{_p(e.estimate)} (95 % CI [{_p(lo)}, {_p(hi)}], {e.successes}/{e.paths})"


_CURVE_NAMES = {
    "sound": "smallest sound closeness bound, 2-norm",
    "sound_inf": "smallest sound closeness bound, ∞-norm (the stated one)",
    "gaussian_inf": "exact-law bound, ∞-norm",
    "gaussian_2": "exact-law bound, 2-norm",
    "kushner": "Kushner's bound (Thm_1a, corrected)",
    "paper": "paper-mode closeness bound (synthesized ||ν̂||∞)",
    "paper_reference": "paper-mode closeness bound with the [paper] ||ν̂||∞",
}


def _ranges(r: list[list[float]]) -> str:
    return ", ".join(f"[{_f(a)}, {_f(b)}]" if a != b else _f(a) for a, b in r)


def _curve_section(add: Any, cc: dict[str, CurveCheck], curve: dict[str, Any]) -> None:
    """The bound-vs-ε curve against the Monte Carlo interval, at every ε of the figure."""
    eps = np.asarray(curve.get("eps", []), dtype=float)
    span = f" in [{_f(eps.min())}, {_f(eps.max())}]" if eps.size else ""
    add("")
    add("### Bounds along the ε curve (fig_bound_vs_eps.png)")
    add("")
    add(
        "Each curve is an upper bound on P(sup_k ||ζ(kτ) − ζ̂(k)|| ≥ ε) in its norm; the "
        "Monte Carlo data contradicts it at ε when it lies below the lower end of the 95 % "
        "Clopper–Pearson interval of that probability, simultaneous over the ε grid "
        "(Bonferroni), so a sound bound is contradicted anywhere with at most 5 % chance."
    )
    add("")
    for name, chk in cc.items():
        what = _CURVE_NAMES.get(name, name)
        if not chk.contradicted:
            add(f"- {what}: never contradicted (at all {chk.n_eps} ε values{span}).")
            continue
        if name not in ("paper", "paper_reference"):
            lead = f"- **{what}: CONTRADICTED — a bug, please report it**"
        else:
            lead = f"- **{what} is NOT a guarantee**: contradicted"
        add(
            f"{lead} at {chk.n_contradicted} of {chk.n_eps} ε values, ε ∈ "
            f"{_ranges(chk.eps_ranges)} (largest shortfall below the interval "
            f"{_f(chk.largest_shortfall)})."
        )
    rows = [
        (n, e) for n, chk in cc.items() if n in ("paper", "paper_reference") for e in chk.examples
    ]
    if rows:
        add("")
        add("| bound | ε | bound on P(far) | Monte Carlo P(far) | simultaneous 95 % CI |")
        add("|---|---|---|---|---|")
        for n, e in rows:
            lo, hi = e["mc_ci_simultaneous"]
            add(
                f"| {n} | {_f(e['eps'])} | {_f(e['bound'])} | {_f(e['mc_estimate'])} | "
                f"[{_f(lo)}, {_f(hi)}] |"
            )


_STATED = {"sound": "sound_inf"}
"""The curve of each mode's stated closeness bound."""

_METHOD_WORDS = {
    "gaussian_inf": "exact law of the sampled error, ∞-norm (docs/exact-law.md)",
    "gaussian_2": "exact law of the sampled error, 2-norm (docs/exact-law.md)",
    "kushner": "Kushner's bound of Theorem Thm_1a, corrected (κ_K = 1 − κ)",
}


def _closeness_section(add: Any, r: RunResult) -> None:
    """Every closeness bound at the chosen ε side by side with the Monte Carlo estimate,
    and the exact law's error budget."""
    g = r.guarantee
    b = r.bounds
    mc = r.monte_carlo
    add(f"## Closeness at ε = {_f(g.eps)}, side by side")
    add("")
    add(
        "Each row bounds P(sup_k ||ζ(kτ) − ζ̂(k)|| ≥ ε) over k = 0..T_d in its norm; a 2-norm "
        "bound also bounds the ∞-norm event. Only sound rows are guarantees."
    )
    add("")
    add("| method | norm | bound | P_abs − bound | ε for closeness ≥ 0.9 | status |")
    add("|---|---|---|---|---|---|")
    for name, e in (b["sound"].methods if "sound" in b else {}).items():
        if e.error is not None:
            add(f"| {_METHOD_WORDS.get(name, name)} | {e.norm} | — | — | — | {e.error} |")
            continue
        add(
            f"| {_METHOD_WORDS.get(name, name)} | {e.norm} | {_p(e.closeness_bound)} | "
            f"{_p(e.end_to_end_lower)} | {_f(e.eps_for_closeness_09)} | sound |"
        )
    if "paper" in b:
        pb = b["paper"]
        add(
            f"| the paper's bound (Thm_1a with its printed constants) | 2 | "
            f"{_p(pb.closeness_bound)} | {_p(pb.end_to_end_lower)} | "
            f"{_f(pb.eps_for_closeness_09)} | NOT a guarantee |"
        )
    pr = r.paper_reference
    if pr:
        add(
            f"| the paper's bound with its ||ν̂||∞ = {_f(pr.nu_hat_sup)} | 2 | "
            f"{_p(pr.closeness_bound)} | — | — | NOT a guarantee |"
        )
    if mc is not None:
        for est, norm in ((mc.closeness, "inf"), (mc.closeness_2, "2")):
            far = est.paths - est.successes
            lo, hi = clopper_pearson(far, est.paths)
            add(
                f"| Monte Carlo of the closed loop ({est.paths} paths) | {norm} | "
                f"{_f(far / est.paths)} [{_f(lo)}, {_f(hi)}] (95 % CI) | — | — | estimate |"
            )
    add("")
    sb = b["sound"].budget if "sound" in b else None
    bud = None if sb is None else sb.terms
    if sb is not None and bud is not None:
        add("Error budget of the exact law (largest output coordinate, after T_d steps):")
        add("")
        add("| source | size |")
        add("|---|---|")
        add(f"| noise standard deviation, concrete G (Σ) | {_f(bud.noise_sd_concrete)} |")
        add(f"| noise standard deviation, abstraction R̃ | {_f(bud.noise_sd_abstraction)} |")
        add(f"| noise standard deviation, both (as the bound uses it) | {_f(bud.noise_sd_total)} |")
        add(f"| bounded: abstract inputs ν̂ | {_f(bud.bounded_nu_hat)} |")
        add(f"| bounded: internal inputs ŵ over Ŵ | {_f(bud.bounded_w_hat)} |")
        add(f"| bounded: quantization (η/2 per axis) | {_f(bud.bounded_quantization)} |")
        add(f"| deterministic: drift b and initial error | {_f(bud.deterministic_b_and_e0)} |")
        add(
            "| bounded and deterministic together (as the bound uses them) | "
            f"{_f(bud.bounded_total)} |"
        )
        kd = sb.kappa_d
        if kd is not None:
            add(f"| κ_d (discrete-time contraction of the sampled error, 2-norm) | {_f(kd)} |")
        add("")


def render_report(r: RunResult, figures: dict[str, str] | None = None) -> str:
    """report.md from a run's result and the figures written beside it."""
    m = r.model
    g = r.guarantee
    mode = r.mode
    other = mode_of(mode).other.name
    b = r.bounds
    sb = b.get("sound")
    L: list[str] = []
    add = L.append
    add(f"# ctabs report: {m.name}")
    add("")
    if m.description:
        add(m.description)
        add("")
    add(
        f"Network of N = {m.N} subsystems ({m.classes} distinct), coupling "
        f"`{m.coupling}` (nnz(M) = {m.coupling_nnz}), sampling time τ = {_f(m.tau)}, "
        f"{g.kind} over T_d = {g.horizon} steps, ε = {_f(g.eps)} "
        f"({g.eps_source}). Guarantee mode: **{mode}**."
    )
    add("")

    add("## Guarantee")
    add("")
    e2e = g.end_to_end_lower
    spec_words = (
        "stays in its safe set"
        if g.kind == "safety"
        else "is accepted by its automaton (labels read at the sampling instants)"
        if g.kind == "automaton"
        else "reaches its target while staying in its safe set"
    )
    if mode_of(mode).guarantee:
        if g.vacuous:
            add(
                f"**The sound end-to-end guarantee is vacuous at ε = {_f(g.eps)}**: "
                f"P_abs = {_p(g.p_abs)} and the sound closeness bound is "
                f"{_p(g.closeness_bound)}, so P_abs − P_close = "
                f"{_p(g.p_abs - g.closeness_bound)} ≤ 0 and nothing is guaranteed."
            )
            e90 = None if sb is None else sb.eps_for_closeness_09
            e_any = None if sb is None else sb.eps_for_nonvacuous_closeness
            add("")
            add(
                f"The smallest ε with a non-trivial sound closeness bound (< 1) is "
                f"{_f(e_any)}; P(every output coordinate within ε at every kτ) ≥ 0.9 needs "
                f"ε ≥ {_f(e90)} (with the synthesized ||ν̂||∞ = {_f(g.nu_hat_sup)})."
            )
            budget = None if sb is None else sb.budget
            for a in [] if budget is None else budget.advice:
                add(f"- What dominates: {a}.")
            kt = None if budget is None else budget.kappa_tilde_for_closeness_09
            if kt is not None:
                add(
                    f"- At ε = {_f(g.eps)} a sound closeness probability ≥ 0.9 needs "
                    f"κ̃ ≈ {_f(kt)} (inverse query, checked; the gain K grows with κ̃)."
                )
        else:
            add(
                f"With probability at least **{_p(e2e)}** every subsystem of the concrete "
                f"network {spec_words} at every sampling instant kτ, k = 0..{g.horizon}."
            )
    else:
        add(f"Paper-mode number (NOT a guarantee, docs/soundness.md): P_abs − P_close = {_p(e2e)}.")
    add("")
    what = "robust labels at ε" if g.kind == "automaton" else "ε-deflated spec"
    add(f"- P_abs (abstraction, {what}) = {_p(g.p_abs)}: {g.p_abs_rule}.")
    if g.automaton_rule:
        add(f"- Automaton: {g.automaton_rule}.")
    meth = g.closeness_method
    add(
        f"- P_close = P(sup_k ||ζ(kτ) − ζ̂(k)||∞ ≥ ε) ≤ {_p(g.closeness_bound)} "
        f"({_METHOD_WORDS.get(meth, meth)}, {mode} constants, "
        f"||ν̂||∞ = {_f(g.nu_hat_sup)})."
    )
    add(f"- ||ν̂||∞ = {g.nu_hat_sup_rule}.")
    add(f"- Assumptions: {g.assumptions}.")
    add("")
    _closeness_section(add, r)
    add("## Sound and paper numbers side by side")
    add("")
    modes = [x for x in MODE_NAMES if x in b]
    add("| quantity | " + " | ".join(modes) + " |")
    add("|---|" + "---|" * len(modes))

    def row(name: str, fn: Any, fmt: Any = _f) -> None:
        vals = []
        for x in modes:
            try:
                vals.append(fmt(fn(x)))
            except (KeyError, TypeError, IndexError):
                vals.append("—")
        add(f"| {name} | " + " | ".join(vals) + " |")

    c0 = r.classes[0].certificates
    row("κ̃ (Con_1)", lambda x: c0[x].kappa_tilde)
    row("κ̂ = κ̃ − j/π", lambda x: c0[x].kappa_hat)
    row("κ_i", lambda x: c0[x].kappa)
    row("ψ_i", lambda x: c0[x].psi)
    row("ρ_ext,i gain L", lambda x: c0[x].rho_gain)
    row("α_i gain c", lambda x: c0[x].alpha_gain)
    row("Q", lambda x: np.asarray(c0[x].Q).ravel()[0])
    row("H", lambda x: np.asarray(c0[x].H).ravel()[0] if np.size(c0[x].H) else None)
    row("network κ", lambda x: b[x].network.kappa)
    row("network ψ", lambda x: b[x].network.psi)
    row("network ρ_ext gain", lambda x: b[x].network.rho_gain)
    row("network α gain", lambda x: b[x].network.alpha_gain)
    row("Con_1a margin (≤ 0)", lambda x: b[x].network.margin)
    row("V0", lambda x: b[x].V0)
    row("ψ̂ = ρ_ext(||ν̂||∞) + ψ", lambda x: b[x].psi_hat)
    row(f"closeness bound at ε = {_f(g.eps)}", lambda x: b[x].closeness_bound, _p)
    row("P_abs − P_close", lambda x: b[x].end_to_end_lower, _p)
    row("ε for closeness ≥ 0.9", lambda x: b[x].eps_for_closeness_09)
    cc = {} if r.monte_carlo is None else r.monte_carlo.curve_checks
    if cc:

        def contradicted(x: str) -> str:
            chk = cc[_STATED.get(x, x)]
            return _ranges(chk.eps_ranges) if chk.contradicted else "never"

        row("closeness bound contradicted by Monte Carlo at ε ∈", contradicted)
    add("")
    pr = r.paper_reference
    if pr:
        add(
            f"Paper reproduction: with the ||ν̂||∞ = {_f(pr.nu_hat_sup)} of the model's "
            f"`[paper]` table, the paper-mode constants give ψ̂ = {_f(pr.psi_hat)} and "
            f"P(||ζ(kτ) − ζ̂(k)|| ≤ ε ∀k ≤ T_d) ≥ **{_p(pr.closeness_probability_lower)}** "
            f"(the paper prints 0.91). {pr.note}."
        )
        add("")
    for x, err in r.network_errors.items():
        add(f"- {x} mode composition failed: {err}")
    for i, c in enumerate(r.classes):
        for x, err in c.certificate_errors.items():
            add(f"- class {i}: {x} mode certificate failed: {err}")
    add(
        f"Paper mode uses the paper's printed formulas (Gronwall factor τe^(−κ̃τ), κ̃ in "
        f"place of κ̂, κ_K = κ in Kushner's bound); docs/soundness.md shows they are not sound. "
        f"The {other} column is for comparison only."
    )
    add("")

    add("## Abstractions and controllers")
    add("")
    for i, c in enumerate(r.classes):
        gr = c.grid
        mdp = c.mdp
        ro = c.reduced_order
        w = c.w_hat
        add(
            f"- class {i} ({c.members} subsystem(s)): grid of "
            f"{' × '.join(str(int(k)) for k in gr.counts)} cells on X̂ = "
            f"{_box(gr.lower, gr.upper)}, cell widths "
            f"{_vec(gr.widths)}; "
            f"δ used = {_f(c.delta)} ({c.delta_reason}); {c.n_inputs} abstract "
            f"inputs (max norm {_f(c.input_max_norm)}); R̃ noise std "
            f"{_vec(c.noise_std) if c.noise_std is not None else 0}; MDP "
            f"{mdp.n_states} "
            f"states, {mdp.n_choices} choices, {mdp.nnz} nonzeros, largest dropped "
            f"mass {_f(mdp.dropped_mass)}; deflated safe box "
            f"{_box(c.safe_abstract.lower, c.safe_abstract.upper)}"
            f"{' (EMPTY)' if c.safe_abstract_empty else ''} "
            f"({c.n_safe_states} safe cells); engine {c.engine}; P_abs,i = "
            f"{_vals(c.p_abs, _p)}; max ||ν̂_i|| over reachable states = "
            f"{_vals(c.nu_hat_sup)}; build {_f(c.seconds_build)} s, "
            f"value iteration {_f(c.seconds_value_iteration)} s."
            + (
                f" Reduced-order abstraction ({ro.P_source} P, "
                f"{ro.n} × {ro.n_hat}): the abstract state ξ̂ ∈ R^{ro.n_hat} holds "
                f"{', '.join(ro.abstract_coordinates)}; abstracted away: "
                f"{', '.join(ro.abstracted_away)} (carried by the error ξ − Pξ̂, which the "
                "closeness bound covers)."
                if ro.n_hat < ro.n
                else ""
            )
            + (
                f" Internal inputs: D̃ = {_mat(c.D_tilde)}; the MDP's adversarial ŵ "
                "ranges over "
                f"{w.n_points} points covering all {w.n_reachable} "
                f"values ŵ can take (from {_f(w.min[0])} to "
                f"{_f(w.max[0])} on axis 0; {w.source})."
                if w is not None
                else ""
            )
        )
    add("")

    mc = r.monte_carlo
    if mc is not None:
        add("## Monte Carlo check of the closed loop")
        add("")
        add(
            f"{mc.paths} paths (seed {mc.seed}), exact discretization with "
            f"{mc.substeps} sub-steps per period, refined controllers (Eq_405a)."
        )
        add("")
        add(f"- P(sup_k ||ζ(kτ) − ζ̂(k)||∞ < ε) ≈ {_ci(mc.closeness)}")
        add(f"- P(sup_k ||ζ(kτ) − ζ̂(k)||₂ < ε) ≈ {_ci(mc.closeness_2)}")
        for x in modes:
            add(f"  - formal lower bound ({x}): {_p(b[x].closeness_probability_lower)}")
        add(f"- P(concrete network meets the spec at every kτ) ≈ {_ci(mc.concrete_spec)}")
        for x in modes:
            add(f"  - formal lower bound ({x}): {_p(b[x].end_to_end_lower)}")
        if g.kind == "safety":
            add(
                f"- also at every sub-step (between samples, not covered by the guarantee): "
                f"{_ci(mc.concrete_spec_continuous)}"
            )
        abs_words = (
            "the abstraction's robust labels allowed the concrete automaton run, which accepted"
            if g.kind == "automaton"
            else "abstraction meets the deflated spec"
        )
        add(
            f"- {abs_words}: {_ci(mc.abstract_spec)}; value "
            f"iteration says {_p(mc.abstract_spec_formal)}"
        )
        add(f"- some abstraction left X̂: {_ci(mc.abstract_left_X_hat)}")
        add(f"- every concrete state stayed in X at every kτ: {_ci(mc.stayed_in_X)}")
        ds = mc.distance_sup
        add(
            f"- sup_k ||ζ − ζ̂||: mean {_f(ds.mean)}, median {_f(ds.median)}, "
            f"99 % quantile {_f(ds.q99)}, max {_f(ds.max)}"
        )
        for x, chk in mc.bound_checks.items():
            ok = chk["closeness_lower_le_mc_upper"] and chk["end_to_end_lower_le_mc_upper"]
            add(
                f"- {x} bounds ≤ upper end of the Monte Carlo 95 % interval: "
                f"{'yes' if ok else '**NO — the bound is contradicted by the simulation**'}"
            )
        if mc.curve_checks:
            _curve_section(add, mc.curve_checks, r.bound_curve or {})
        add("")
        add("### Concrete inputs ν(t)")
        add("")
        add(f"**Warning:** {mc.inputs_warning}.")
        add("")
        for i, st in enumerate(mc.inputs):
            pc = st.percentiles
            add(
                f"- class {i}: min {_vec(st.min)}, max "
                f"{_vec(st.max)}, max ||ν|| {_f(st.max_norm)}; percentiles "
                f"(over {st.percentile_paths} paths) 1 %: {_vec(pc['1'])}, "
                f"50 %: {_vec(pc['50'])}, 99 %: {_vec(pc['99'])}"
            )
        add("")

    figs = figures or {}
    if figs:
        add("## Figures")
        add("")
        cap = {
            "trajectories": "closed-loop trajectories of a representative subsystem with the "
            "safe band (cf. the paper's Fig. 2)",
            "inputs": "the concrete inputs ν(t) of the refined controller along the same "
            "paths (cf. the paper's Fig. 2)",
            "closeness": "realizations of ||ζ(kτ) − ζ̂(k)|| against ε (cf. Fig. 3)",
            "bound_vs_eps": "closeness bounds as functions of ε (every sound method and the "
            "paper's), with the Monte Carlo estimates of both norms, log axes",
        }
        for k, f in figs.items():
            add(f"![{cap.get(k, k)}]({f})")
            add("")
    t = r.timings
    if t:
        add("## Timings (seconds)")
        add("")
        for k, v in t.items():
            add(f"- {k}: {_f(v)}")
        add("")
    return "\n".join(L)
