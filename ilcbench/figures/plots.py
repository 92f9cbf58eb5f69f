"""Figures drawn from stored results only (``trials.h5`` and ``metrics.csv``), so they can be
redrawn without simulating again. Made for reading: units on axes, log scales for errors."""

from __future__ import annotations

import functools
from pathlib import Path

from ..rundir import layout

# axes.titley fixed: matplotlib otherwise lays out every tick label to find what a title
# must clear above the axes (none of these figures has anything there): 10 % of a figure
STYLE = {"figure.dpi": 110, "savefig.dpi": 150, "axes.grid": True, "grid.alpha": 0.3,
         "axes.spines.top": False, "axes.spines.right": False, "font.size": 9,
         "legend.frameon": False, "axes.titley": 1.0}
# zlib's fastest level: a figure's PNG 10 % larger, saved 15-25 % sooner (20-35 ms, measured)
PNG = {"pil_kwargs": {"compress_level": 1}}
# margins of the single-axis (5.5 x 3.6 in) and per-channel run figures
SINGLE = {"left": 0.14, "right": 0.97, "bottom": 0.14, "top": 0.91}
PANELS = {"left": 0.15, "right": 0.97, "bottom": 0.09, "top": 0.93, "hspace": 0.12}
COLORS = {"reference": "black", "first": "#1f77b4", "last": "#d62728", "max": "#d62728",
          "rms": "#1f77b4"}
# a curve family: the colour-blind-safe cycle of matplotlib's tableau-colorblind10 style (up
# to ten curves), else viridis cut before its yellow end (unreadable on white)
COLORBLIND = ("#006BA4", "#FF800E", "#ABABAB", "#595959", "#5F9ED1", "#C85200", "#898989",
              "#A2C8EC", "#FFBC79", "#CFCFCF")


def family_color(i: int, n: int):
    """The colour of curve i of n in a family (sweeps, replicates)."""
    if n <= len(COLORBLIND):
        return COLORBLIND[i % len(COLORBLIND)]
    import matplotlib

    return matplotlib.colormaps["viridis"](0.85 * i / max(1, n - 1))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(STYLE)
    return plt


def _unit(units: dict, name: str) -> str:
    u = units.get(name)
    return f" [{u}]" if u else ""


def draw_run_plots(result, plot_dir: Path, error_over_time: bool = False,
                   parallel: bool = False) -> list[Path]:
    """The run figures of a :class:`~ilcbench.result.Result` as PNG files in ``plot_dir``:
    convergence, and (where trajectories were kept) tracking and input; ``parallel``: side
    by side (see :func:`draw_side_by_side`)."""
    plot_dir = Path(plot_dir)
    plot_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(plot_dir / "convergence.png",
             lambda path: _save(convergence_figure(result), path, SINGLE))]
    trials = result.trials          # read once, before any copy is made
    if trials is not None and len(trials.iterations):
        jobs += [(plot_dir / "tracking.png",
                  lambda path: _save(tracking_figure(result), path, "keep")),
                 (plot_dir / "input.png", lambda path: _save(input_figure(result), path, "keep"))]
        if error_over_time:
            jobs.append((plot_dir / "error.png", lambda path: _save(error_figure(result), path)))
    return draw_side_by_side(jobs, parallel)


def _info(result) -> dict:
    return result.info or (result.trials.info if result.trials is not None else {})


def error_floor(values, decades: float = 12.0) -> float:
    """A log axis's floor for |e(t)|: ``decades`` below the largest value, or at the
    smallest positive value if that is higher. An error that is exactly zero somewhere (at
    t = 0 of a noise-free run) then does not stretch the axis to 1e-300."""
    import numpy as np

    values = np.asarray(values, float)
    positive = values[np.isfinite(values) & (values > 0)]
    if positive.size == 0:
        return 1e-300
    return float(max(positive.min(), positive.max() * 10.0 ** -decades))


def error_figure(result):
    """|e(t)| of the tracked channels, first, middle and last kept iteration, log scale."""
    import numpy as np

    plt = _plt()
    trials, info = result.trials, _info(result)
    names = list(info["output_channels"])
    tracked = [names.index(c) for c in info.get("tracked_channels", names)]
    t, e = trials.time, trials["e"]
    last = e.shape[0] - 1
    picks = [(0, COLORS["first"]), (last, COLORS["last"]), (last // 2, "#2ca02c")]
    shown = list({it: (it, c) for it, c in reversed(picks)}.values())[::-1]   # each once
    if last < 0:
        shown = []
    if not shown:                 # nothing stored: an empty figure that says so
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        ax.text(0.5, 0.5, "no trajectory stored", ha="center", va="center",
                transform=ax.transAxes)
        return fig
    norms = {it: np.sqrt(np.sum(e[it][:, tracked] ** 2, axis=1)) for it, _ in shown}
    floor = error_floor(np.concatenate(list(norms.values())))
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for it, color in shown:
        ax.semilogy(t, np.maximum(norms[it], floor), color=color, lw=1,
                    label=f"iteration {trials.iterations[it]}")
    top = max(float(np.nanmax(v)) for v in norms.values())
    ax.set_ylim(floor * 0.8, max(top, floor) * 1.5)
    unit = _unit(info.get("units", {}), names[tracked[0]]) if tracked else ""
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(f"|e(t)| of {', '.join(names[j] for j in tracked)}{unit}")
    ax.set_title(_title(result), fontsize=8)
    ax.legend(fontsize=7)
    return fig


def overlay(runs: list[tuple[str, dict]], path: Path) -> Path:
    """Convergence curves of several runs (label, metrics columns) on one axis."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for i, (label, m) in enumerate(runs):
        ax.semilogy(m["iteration"], m["max_error"], "o-", ms=2.5, lw=1.2, color=COLORBLIND[i % 10],
                    label=label)
    ax.set_xlabel("iteration $l$")
    ax.set_ylabel(r"max tracking error $e_l^{\max}$")
    ax.legend(fontsize=7)
    return _save(fig, path)


def _title(result) -> str:
    try:
        spec = result.spec_dict
        law = spec["law"]
        gains = ", ".join(f"{k}={v}" for k, v in (law.get("gains") or {}).items())
        return f"{spec['name']}: {law['kind']} ({gains}), {spec['plant']['kind']}"
    except Exception:
        return ""


def convergence_figure(result):
    """Max and RMS tracking error per iteration, log scale."""
    plt = _plt()
    info = _info(result)
    units = info.get("units", {})
    tracked = list(info.get("tracked_channels", []))
    unit = _unit(units, tracked[0]) if tracked and len({units.get(c) for c in tracked}) == 1 \
        else ""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    it = result.columns.get("iteration", [])
    ax.semilogy(it, result.columns.get("max_error", []), "o-", ms=3, color=COLORS["max"],
                label=r"max error $e_l^{\max}$")
    ax.semilogy(it, result.columns.get("rms_error", []), "s--", ms=3, color=COLORS["rms"],
                label="RMS error")
    accepted = result.columns.get("accepted")       # a machine session: rejected trials
    if accepted is not None and len(accepted) and min(accepted) < 1:
        import numpy as np

        out = np.asarray(accepted) < 1
        ax.semilogy(np.asarray(it)[out], np.asarray(result.columns["max_error"])[out], "x",
                    ms=9, mew=2, color="#d62728", label="rejected (not learned from)")
    ax.set_xlabel("iteration $l$")
    ax.set_ylabel(f"tracking error of {', '.join(tracked)}{unit}")
    ax.set_title(_title(result), fontsize=8)
    ax.legend()
    return fig


def _save(fig, path: Path | None, margins: dict | None = None):
    """Fixed margins for the run figures (tight_layout would draw each figure twice: half of
    the plotting time); measured layouts elsewhere. ``path`` None: the Figure itself, for a
    notebook (``SweepResult.plot()``)."""
    import os

    import matplotlib.pyplot as plt

    if path is None:                 # a notebook's figure: a layout engine keeps every label
        if margins != "keep":        # on it, whatever size it is saved at
            fig.set_layout_engine("constrained")
        return fig
    if margins is None:
        fig.tight_layout()
    elif margins != "keep":          # "keep": the figure set its own margins
        fig.subplots_adjust(**margins)
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:            # renamed into place: an interrupted figure leaves no half a PNG
        fig.savefig(tmp, **PNG if path.suffix == ".png" else {})
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if tmp.exists():
            tmp.unlink()
    return path


def _per_channel(names, units, title, draw, legend_columns):
    """One panel per channel sharing the time axis; ``draw(ax, j)`` plots channel j."""
    plt = _plt()
    fig, axes = plt.subplots(len(names), 1, figsize=(5.5, 1.9 * len(names) + 0.6), sharex=True,
                             squeeze=False)
    for j, (ax, name) in enumerate(zip(axes[:, 0], names, strict=True)):
        draw(ax, j)
        ax.set_ylabel(f"{name}{_unit(units, name)}")
    axes[0, 0].legend(ncol=legend_columns, fontsize=7)
    axes[0, 0].set_title(title, fontsize=8)
    axes[-1, 0].set_xlabel("time t [s]")
    bottom = min(0.3, 0.5 / fig.get_size_inches()[1])       # ~0.5 in for the time axis
    fig.subplots_adjust(**(PANELS | {"bottom": bottom,
                                     "top": 1 - 0.3 / fig.get_size_inches()[1]}))
    return fig


def tracking_figure(result):
    """Reference and outputs of the first and last kept iteration, one panel per output."""
    trials, info = result.trials, _info(result)
    t, y, yd = trials.time, trials["y"], trials.reference
    last = y.shape[0] - 1

    def draw(ax, j):
        ax.plot(t, yd[:, j], color=COLORS["reference"], lw=1.6, label="reference")
        ax.plot(t, y[0, :, j], color=COLORS["first"], lw=1, ls="--",
                label=f"iteration {trials.iterations[0]}")
        if last > 0:
            ax.plot(t, y[last, :, j], color=COLORS["last"], lw=1,
                    label=f"iteration {trials.iterations[last]}")

    return _per_channel(list(info["output_channels"]), info.get("units", {}), _title(result),
                        draw, 3)


def input_figure(result):
    """Learned feed-forward of the first and last kept iteration (and the feedback)."""
    import numpy as np

    trials, info = result.trials, _info(result)
    u, ufb = trials["u"], trials["u_fb"]
    t = trials.time
    last = u.shape[0] - 1
    first_it, last_it = trials.iterations[0], trials.iterations[last]

    def draw(ax, j):
        ax.plot(t, u[0, :, j], color=COLORS["first"], lw=1, ls="--",
                label=f"feed-forward, it. {first_it}")
        if last > 0:
            ax.plot(t, u[last, :, j], color=COLORS["last"], lw=1,
                    label=f"feed-forward, it. {last_it}")
        if np.any(ufb[:, :, j] != 0):
            ax.plot(t, ufb[last, :, j], color="gray", lw=0.8, ls=":",
                    label=f"feedback, it. {last_it}")

    return _per_channel(list(info["input_channels"]), info.get("units", {}), _title(result),
                        draw, 2)


FIGURES = {"convergence": convergence_figure, "tracking": tracking_figure,
           "input": input_figure, "error": error_figure}


def condition_curve(condition, out_dir: Path, name: str) -> Path:
    """A condition's curve over the plant's configurations (Delchev's Fig. 4: ||I - A^(z)
    A(z)^-1|| over z = cos q2)."""
    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}_condition.png"
    curve = condition.details["curve"]
    key = curve["axis"].split(" ")[0]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(curve[key], curve["value"], color="#1f77b4")
    ax.axhline(1.0, color="gray", ls="--", lw=0.8, label="bound 1")
    ax.set_xlabel(r"$z = \cos q_2$" if curve["axis"] == "z = cos q2" else curve["axis"])
    ax.set_ylabel(r"$\|I - \hat A A^{-1}\|$")
    ax.set_title(f"{condition.equation}: max {condition.value:.4f}", fontsize=8)
    ax.set_ylim(0, max(1.1, max(curve["value"]) * 1.1))
    ax.legend()
    return _save(fig, path)


def frequency_curve(condition, out_dir: Path, name: str) -> Path:
    """|Q(1 - L G)| over frequency up to Nyquist, the failing band shaded (the frequency
    test of :func:`ilcbench.analysis.frequency_test`)."""
    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}_frequency.png"
    curve = condition.details["frequency_curve"]
    info = condition.details["frequency"]
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    ax.semilogy(curve["hz"], curve["value"], color="#1f77b4",
                label=r"$|Q(1 - L G)|$ at $e^{j\omega h}$")
    ax.axhline(1.0, color="gray", ls="--", lw=0.8, label="bound 1")
    if info["band_hz"]:
        lo, hi = info["band_hz"]
        ax.axvspan(lo, hi, color="tab:red", alpha=0.12, label=f"fails: {lo:.3g}-{hi:.3g} Hz")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(r"$|Q(1 - L G)|$")
    ax.set_title(f"frequency test: sup {info['sup']:.4g} at {info['at_hz']:.3g} Hz", fontsize=8)
    ax.legend(fontsize=7)
    return _save(fig, path)


def robust_curves(condition, out_dir: Path, name: str) -> Path:
    """The robust frequency test drawn as IterativeLearningControl2.jl's ``ilc_theorem``:
    |1 - L G_i| of every plausible plant under the boundary |Q^-1| (left), and
    |Q (1 - L G_i)| against 1 (right)."""
    import numpy as np

    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}_robust.png"
    robust = condition.details["robust"]
    hz = robust["hz"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9.0, 3.4), layout="constrained")
    left.loglog(hz, robust["inverse_q"], "k--", lw=1.0, label=r"boundary $|Q^{-1}|$")
    for label, p in robust["plants"].items():
        style = {"model": "-", "actual": "-"}.get(label, ":")
        left.loglog(hz, p["one_minus_lg"], style, lw=1.0, label=label)
        right.semilogy(hz, p["value"], style, lw=1.0,
                       label=f"{label}: sup {p['sup']:.3g}")
    right.axhline(1.0, color="gray", ls="--", lw=0.8)
    lg = np.concatenate([p["one_minus_lg"] for p in robust["plants"].values()])
    lg = lg[np.isfinite(lg) & (lg > 0)]
    if lg.size:                     # the boundary runs off to infinity where Q vanishes
        left.set_ylim(0.5 * lg.min(), 10 * lg.max())
    right.set_ylim(bottom=1e-3)
    for ax, ylabel in ((left, r"$|1 - L G|$"), (right, r"$|Q (1 - L G)|$")):
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=6)
    fig.suptitle(robust["summary"], fontsize=8)
    return _save(fig, path, margins="keep")


def sweep_plots(sweep, plot_dir: Path, parallel: bool = False) -> list[Path]:
    """Curve families (Delchev Figs. 6-7) and, for two swept keys, heat maps, from a
    :class:`~ilcbench.campaign.results.SweepResult`; ``parallel``: side by side (see
    :func:`draw_side_by_side`)."""
    plot_dir = Path(plot_dir)
    info, results = sweep.info, sweep.results
    keys = [k for k in info["grid"] if k != "seed"]
    plot_dir.mkdir(parents=True, exist_ok=True)
    fixed = " ".join(o for o in info.get("overrides") or [] if not o.startswith("iterations"))
    title = f"{Path(str(info.get('spec'))).stem}" + (f": {fixed}" if fixed else "")
    axis = "replicate" if int(info.get("replicates") or 1) > 1 else \
        ("seed" if "seed" in info["grid"] else None)
    if axis:
        return [replicate_curves(sweep, keys, plot_dir / "curves.png", title, axis)]
    jobs = [(plot_dir / "curves.png", lambda path: sweep_curves(sweep, keys, path, title))]
    if len(keys) == 2 and not info.get("zip"):
        jobs += [(plot_dir / f"heatmap_{metric}.png",
                  functools.partial(sweep_heatmap, results, keys, metric))
                 for metric in ("e_final", "peak_ratio")]
    return draw_side_by_side(jobs, parallel)


def draw_side_by_side(jobs, parallel: bool = False) -> list[Path]:
    """Draw figures ``(path, draw)`` (``draw(path)`` makes the file); ``parallel``: the first
    here, each other one at the same time in a forked copy of this process (matplotlib is
    loaded once, before; drawing holds the GIL, so threads would not help). A figure whose
    copy failed is drawn again here, so that its error is raised here."""
    import os
    import signal

    if not parallel or len(jobs) <= 1 or not hasattr(os, "fork"):
        return [draw(path) for path, draw in jobs]
    _plt()
    children: dict[int, int] = {}         # pid -> job index
    drawn = [False] * len(jobs)
    try:
        for n, (path, draw) in enumerate(jobs[1:], start=1):
            pid = os.fork()
            if pid == 0:                   # the copy: draw, and leave without any cleanup
                code = 1
                try:
                    draw(path)
                    code = 0
                finally:
                    os._exit(code)
            children[pid] = n
        path, draw = jobs[0]
        draw(path)
        drawn[0] = True
        for pid in list(children):
            drawn[children.pop(pid)] = os.waitpid(pid, 0)[1] == 0
    finally:
        for pid in children:               # interrupted: stop the copies still drawing
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
    return [path if ok else draw(path) for ok, (path, draw) in zip(drawn, jobs, strict=True)]


LEGEND_LIMIT = 12      # curves with a legend; more get a colour bar of their index


def replicate_curves(sweep, keys, path: Path, title: str, axis: str) -> Path:
    """Per combination, the median of e_l^max over its replicates and the 5-95 % band."""
    from ..simulation.metrics import bands

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    results = sweep.results
    groups = results.groupby(keys, sort=False) if keys else [((), results)]
    groups = list(groups)
    for i, (value, rows) in enumerate(groups):
        curves = [sweep.metrics[r]["max_error"] for r in rows["run"] if r in sweep.metrics]
        if not curves:
            continue
        b = bands(curves)
        color = family_color(i, len(groups))
        label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(
            keys, value if isinstance(value, tuple) else (value,), strict=False)) or "all"
        ax.fill_between(b["iteration"], b["q05"], b["q95"], color=color, alpha=0.25, lw=0)
        ax.semilogy(b["iteration"], b["q50"], color=color, lw=1.4,
                    label=f"{label} ({len(curves)} runs)")
    ax.set_xlabel("iteration $l$")
    ax.set_ylabel(r"max tracking error $e_l^{\max}$")
    ax.set_title(f"{title}: median and 5-95 % band over {axis}s", fontsize=8)
    if len(groups) <= LEGEND_LIMIT:
        ax.legend(fontsize=7)
    return _save(fig, path)


def _label(row, keys) -> str:
    return ", ".join(f"{k.split('.')[-1]}={row[k]}" for k in keys)


def sweep_curves(sweep, keys, path: Path, title: str = "") -> Path:
    import numpy as np

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    results = sweep.results
    n = max(1, len(results) - 1)
    few = len(results) <= LEGEND_LIMIT
    curves, colors, styles = [], [], []
    for i, row in results.iterrows():
        m = sweep.metrics.get(row["run"])
        if m is None:
            continue
        style = "-" if row.get("monotone") in (True, "True") else "--"
        if few:
            ax.semilogy(m["iteration"], m["max_error"], style, lw=1.2, marker="o", ms=2.5,
                        color=family_color(i, n + 1), label=_label(row, keys))
        else:
            curves.append(np.column_stack([m["iteration"], m["max_error"]]))
            colors.append(family_color(i, n + 1))
            styles.append(style)
    if not few:     # one collection draws many curves in a fraction of their lines' time
        from matplotlib.collections import LineCollection

        ax.set_yscale("log")
        ax.add_collection(LineCollection(curves, colors=colors, linestyles=styles, lw=1.2))
        ax.autoscale_view()
    ax.set_xlabel("iteration $l$")
    ax.set_ylabel(r"max tracking error $e_l^{\max}$")
    ax.set_title(f"{title} (dashed: not monotone)", fontsize=8)
    if few:
        ax.legend(fontsize=7, ncol=2 if len(results) > 6 else 1)
        return _save(fig, path)
    # many curves: a legend would cover the axes (and take most of the drawing time)
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize

    cut = ListedColormap(matplotlib.colormaps["viridis"](np.linspace(0, 0.85, 256)))
    bar = fig.colorbar(ScalarMappable(Normalize(0, n), cut), ax=ax)
    bar.set_label("combination (index in results.csv)")
    return _save(fig, path, {"left": 0.12, "right": 0.98, "bottom": 0.13, "top": 0.91})


def _tick(value) -> str:
    return f"{value:g}" if isinstance(value, int | float) else str(value)


def sweep_heatmap(results, keys, metric, path: Path) -> Path:
    import numpy as np

    plt = _plt()
    from matplotlib.colors import LogNorm

    xs, ys = list(dict.fromkeys(results[keys[0]])), list(dict.fromkeys(results[keys[1]]))
    grid = np.full((len(ys), len(xs)), np.nan)
    mono = np.zeros_like(grid, dtype=bool)
    for _, row in results.iterrows():
        i, j = ys.index(row[keys[1]]), xs.index(row[keys[0]])
        value = row[metric]
        grid[i, j] = np.nan if value is None or value != value else float(value)
        mono[i, j] = row.get("monotone") in (True, "True")
    fig, ax = plt.subplots(figsize=(5.5, 4))
    positive = grid[np.isfinite(grid) & (grid > 0)]
    norm = LogNorm(positive.min(), positive.max()) if positive.size and \
        positive.max() > positive.min() else None
    image = ax.imshow(grid, origin="lower", cmap="viridis", norm=norm, aspect="auto")
    ax.grid(False)
    for i in range(len(ys)):
        for j in range(len(xs)):
            if np.isfinite(grid[i, j]):
                r, g, b, _ = image.cmap(image.norm(grid[i, j]))
                ink = "black" if 0.3 * r + 0.6 * g + 0.1 * b > 0.5 else "white"
                ax.text(j, i, f"{grid[i, j]:.2g}", ha="center", va="center",
                        fontsize=6 if len(xs) <= 6 else 4.5, color=ink)
            if not mono[i, j]:
                ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="//",
                                           edgecolor="red", lw=0))
    ax.set_xticks(range(len(xs)), [_tick(x) for x in xs])
    ax.set_yticks(range(len(ys)), [_tick(y) for y in ys])
    ax.set_xlabel(keys[0])
    ax.set_ylabel(keys[1])
    label = {"e_final": "final max error $e^{\\max}$", "peak_ratio": "peak / initial error"}
    fig.colorbar(image, ax=ax, label=label.get(metric, metric))
    ax.set_title(f"{metric}; hatched red: not monotone", fontsize=8)
    # fixed margins: tight_layout would draw the figure (every cell's text) twice
    return _save(fig, path, {"left": 0.15, "right": 0.97, "bottom": 0.12, "top": 0.92})


# --- tuning studies ------------------------------------------------------------------------


def tune_history(study):
    """Each candidate's first objective against its number, infeasible ones hollow, the best
    so far as a line (a :class:`~ilcbench.campaign.results.TuneResult`); a Figure."""
    import numpy as np

    plt = _plt()
    table = study.table
    objective = study.setup.objective_list[0].text
    fig, ax = plt.subplots(figsize=(6, 3.6))
    if len(table) and objective in table:
        n = table["trial"].to_numpy()
        v = table[objective].astype(float).to_numpy()
        ok = np.isfinite(v) & (v > 0)
        feasible = table["feasible"].astype(str).eq("True").to_numpy()
        ax.semilogy(n[ok & feasible], v[ok & feasible], "o", ms=4, label="feasible")
        ax.semilogy(n[ok & ~feasible], v[ok & ~feasible], "o", ms=4, mfc="none",
                    label="infeasible")
        best = np.where(ok & feasible, v, np.inf)
        if np.isfinite(best).any():
            ax.step(n, np.minimum.accumulate(best), where="post", lw=1.2, label="best so far")
        ax.legend(fontsize=7)
    ax.set_xlabel("candidate")
    ax.set_ylabel(objective)
    ax.set_title(f"{Path(str(study.path)).name}: {study.setup.method}", fontsize=8)
    return _save(fig, None)


def tune_plots(out: Path, setup, evaluations, best, reference, path=None,
               study=None) -> list[Path]:
    """A tuning study's figures: Optuna's optimisation history and parameter importances
    (method optuna), the path through the gains (stepwise), a map over two gains with the
    infeasible trials marked, and the best design's iteration curve beside the spec's."""
    plot_dir = Path(out) / layout.PLOTS
    plot_dir.mkdir(parents=True, exist_ok=True)
    made = []
    if study is not None:
        made += _optuna_figures(study, setup, plot_dir)
    if path:
        made.append(stepwise_path(setup, path, plot_dir / "path.png"))
    if len(setup.params) >= 2:
        made.append(tune_map(setup, evaluations, best, reference, plot_dir / "map.png"))
    if best:
        made.append(best_curve(setup, best[0], reference, plot_dir / "best.png"))
    return made


def _optuna_figures(study, setup, plot_dir) -> list[Path]:
    import warnings

    from optuna.visualization import matplotlib as ovm

    plt = _plt()
    made = []
    # Optuna's figures set their own style globally: keep it inside this block
    with warnings.catch_warnings(), plt.rc_context():
        warnings.simplefilter("ignore")
        if len(setup.objective_list) == 1:
            ax = ovm.plot_optimization_history(study, target_name=setup.objectives[0])
            ax.set_yscale("log" if _positive(study) else "linear")
            ax.figure.set_size_inches(7.5, 4)
            made.append(_save(ax.figure, plot_dir / "history.png"))
        elif len(setup.objective_list) <= 3:
            ax = ovm.plot_pareto_front(study, target_names=setup.objectives,
                                       constraints_func=None)
            made.append(_save(ax.figure, plot_dir / "pareto.png"))
        complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
        if len(setup.params) >= 2 and len(complete) >= 4 and len(setup.objective_list) == 1:
            keys = (setup.map_keys or list(setup.params))[:2]
            try:
                ax = ovm.plot_contour(study, params=keys, target_name=setup.objectives[0])
                fig = (ax.flat[0] if hasattr(ax, "flat") else ax).figure
                fig.set_size_inches(6.5, 4.5)
                made.append(_save(fig, plot_dir / "contour.png"))
            except (ValueError, RuntimeError):       # e.g. a categorical gain
                pass
        if len(setup.params) >= 2 and len(complete) >= 4:
            try:
                ax = ovm.plot_param_importances(
                    study, target=(lambda t: t.values[0]) if len(setup.objective_list) > 1
                    else None, target_name=setup.objectives[0])
                ax.figure.set_size_inches(6.5, 3.5)
                made.append(_save(ax.figure, plot_dir / "importances.png"))
            except (ValueError, RuntimeError):   # e.g. every trial scored the same
                pass
    plt.close("all")
    return made


def _positive(study) -> bool:
    values = [t.value for t in study.get_trials(deepcopy=False)
              if t.state.name == "COMPLETE" and t.value is not None]
    return bool(values) and min(values) > 0


def tune_map(setup, evaluations, best, reference, path: Path) -> Path:
    """Every trial over two tuned gains, coloured by the first objective; infeasible trials
    (a constraint violated) as red crosses, pruned or failed ones as grey triangles."""
    import numpy as np
    from matplotlib.colors import LogNorm

    plt = _plt()
    kx, ky = (setup.map_keys or list(setup.params))[:2]
    fig, ax = plt.subplots(figsize=(5.8, 4.4))
    name = setup.objective_list[0].text

    def xy(group):
        return [_num(e.params[kx]) for e in group], [_num(e.params[ky]) for e in group]

    good = [e for e in evaluations if e.usable and e.feasible and np.isfinite(e.values[0])]
    bad = [e for e in evaluations if e.usable and not e.feasible]
    lost = [e for e in evaluations if not e.usable]
    if good:
        v = np.array([e.values[0] for e in good])
        norm = LogNorm(v.min(), v.max()) if v.min() > 0 and v.max() > v.min() else None
        sc = ax.scatter(*xy(good), c=v, cmap="viridis", norm=norm, s=28, edgecolors="none",
                        label="feasible")
        fig.colorbar(sc, ax=ax, label=name)
    if bad:
        ax.scatter(*xy(bad), marker="x", color="tab:red", s=24, lw=1.2,
                   label="infeasible (" + ", ".join(c.text for c in setup.constraint_list) + ")")
    if lost:
        ax.scatter(*xy(lost), marker="v", color="0.55", s=22, label="pruned or failed")
    if reference is not None:
        ax.scatter(*xy([reference]), marker="D", facecolors="none", edgecolors="black", s=70,
                   lw=1.3, label="spec's design")
    if best:
        ax.scatter(*xy(best[:1]), marker="*", color="tab:orange", edgecolors="black", s=180,
                   lw=0.8, label="best")
    for key, setter in ((kx, ax.set_xscale), (ky, ax.set_yscale)):
        if setup.params[key].log:
            setter("log")
    ax.set_xlabel(kx)
    ax.set_ylabel(ky)
    ax.set_title(f"{len(evaluations)} trials ({setup.method})", fontsize=8)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def _num(v):
    return float(v) if isinstance(v, int | float) else v


def best_curve(setup, best, reference, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    label = ", ".join(f"{k.split('.')[-1]}={_tick(v)}" for k, v in best.params.items())
    ax.semilogy(range(len(best.errors)), best.errors, "-o", ms=2.5, lw=1.4,
                label=f"best: {label}")
    if reference is not None and reference is not best:
        label = ", ".join(f"{k.split('.')[-1]}={_tick(v)}" for k, v in reference.params.items())
        ax.semilogy(range(len(reference.errors)), reference.errors, "--s", ms=2.5, lw=1.2,
                    color="0.3", label=f"spec's design: {label}")
    ax.set_xlabel("iteration $l$")
    ax.set_ylabel(r"max tracking error $e_l^{\max}$")
    ax.set_title(" vs ".join(q.text for q in setup.objective_list[:1]) + " best design",
                 fontsize=8)
    ax.legend(fontsize=7)
    return _save(fig, path)


def stepwise_path(setup, path, out: Path) -> Path:
    """Delchev's Figs. 5b-7b as the procedure went: one panel per gain it raised, the
    e_l^max curve of every step, the one it kept drawn bold."""
    plt = _plt()
    raised = [st for st in path if st.key]
    panels = max(1, len(raised))
    cols = min(panels, 2)
    rows = (panels + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.2 * rows), squeeze=False)
    for ax, st in zip(axes.ravel(), raised, strict=False):
        for ev in st.family:
            v = ev.params[st.key]
            kept = ev is st.ev
            ax.semilogy(range(len(ev.errors)), ev.errors, "-" if kept else "--",
                        lw=2.2 if kept else 1.0, label=f"{st.key.split('.')[-1]}={_tick(v)}"
                        + (" (kept)" if kept else ""))
        ax.set_title(f"stage {st.stage}: {st.decision}", fontsize=7, wrap=True)
        ax.set_xlabel("iteration $l$")
        ax.set_ylabel(r"$e_l^{\max}$")
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(raised):]:
        ax.set_visible(False)
    return _save(fig, out)
