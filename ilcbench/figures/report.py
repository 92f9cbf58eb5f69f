"""Reports from stored results only (no simulation): ``report.html`` (self-contained, figures
embedded) and ``report.md`` beside PNG files, for runs, sweeps, or several of them."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..rundir import layout


@dataclass
class Section:
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[str, list[str], list[list]]] = field(default_factory=list)
    figures: list[tuple[str, Path]] = field(default_factory=list)


def kind_of(path: Path) -> str:
    if (path / layout.SWEEP).exists() and (path / layout.RESULTS).exists():
        return "sweep"
    if (path / layout.TUNE).exists() and (path / layout.CANDIDATES).exists():
        return "tune"
    if (path / layout.SUMMARY).exists() and (path / layout.METRICS).exists():
        return "run"
    raise UsageError(f"{path}: not a run directory (summary.json, metrics.csv), a sweep "
                     f"directory (sweep.yaml, results.csv) or a tuning directory (tune.yaml, "
                     f"trials.csv)")


def build(dirs: list[Path], out: Path) -> tuple[Path, Path]:
    dirs = [Path(d) for d in dirs]
    for d in dirs:
        if not d.is_dir():
            raise UsageError(f"{d}: no such directory")
    kinds = [kind_of(d) for d in dirs]
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from ..rundir.writer import _os_failure

        raise _os_failure(out, exc) from None
    sections: list[Section] = []
    if len(dirs) > 1:
        sections.append(_comparison(dirs, kinds, out))
    for i, (d, k) in enumerate(zip(dirs, kinds, strict=True)):
        fig_dir = out / f"{i:02d}-{d.name}"
        section = {"run": _run_section, "sweep": _sweep_section, "tune": _tune_section}[k]
        sections.append(section(d, fig_dir))
    title = "ilcbench report: " + ", ".join(_user(d.name) for d in dirs)
    html_path, md_path = out / "report.html", out / "report.md"
    from ..rundir.writer import write_atomic

    write_atomic(html_path, _html(title, sections))
    write_atomic(md_path, _markdown(title, sections, out))
    return html_path, md_path


def _brief(spec: dict) -> list[list]:
    law = spec["law"]
    gains = law.get("gains") or {}
    fb = spec.get("feedback") or {"kind": "none"}
    noise = spec.get("noise") or {}
    noisy = [f"{k} {v['bound']}" for k, v in noise.items()
             if v and any(b > 0 for b in np.atleast_1d(v.get("bound") or 0))]
    grid = spec["grid"]
    h, N = grid.get("h"), grid.get("N")
    h, N = (h, N or round(grid["T"] / h)) if h else (grid["T"] / N if N else None, N)
    return [
        ["plant", _plant(spec["plant"])],
        ["reference", spec["reference"]["kind"]],
        ["grid", f"T = {grid['T']:g} s, h = {_fmt(h)} s, N = {_fmt(N)} samples"],
        ["law", f"{law['kind']}: " + ", ".join(f"{k} = {v}" for k, v in gains.items())
         + (f", delta = {law['delta']}" if law.get("delta") else "")
         + (f", saturation = {law['saturation']}" if law.get("saturation") else "")],
        ["feedback", fb["kind"] + "".join(f", {k} = {v}" for k, v in fb.items() if k != "kind")],
        ["noise", ", ".join(noisy) or "none"],
        ["iterations", spec["iterations"]], ["seed", spec.get("seed", 0)]]


def _plant(plant: dict) -> str:
    """Which parameters are the plant and which the laws believe: a named set for the
    papers' plants, model_* matrices or the plant itself for linear ones."""
    own = [k for k, v in plant.items() if k.startswith("model_") and v is not None]
    if own:
        return f"{plant['kind']} (model: {'/'.join(own)})"
    if plant.get("model"):
        return f"{plant['kind']} (actual: {plant.get('actual')}, model: {plant['model']})"
    return f"{plant['kind']} (model: the plant itself)"


def _fmt(v) -> str:
    if isinstance(v, float):
        return "-" if v != v else f"{v:.4g}"
    return "-" if v is None else str(v)


def _verdict(summary: dict) -> str:
    """The stored verdict of the run's condition, as the run recorded it (never re-derived
    from the value: an 'asymptotic only' lifted check is not 'violated')."""
    verdict = summary.get("condition_verdict")
    value = summary.get("condition")
    if verdict is None:
        return "no convergence condition was evaluated"
    eq = summary.get("condition_equation") or ""
    shown = f" value {value:.4g}" if isinstance(value, int | float) else ""
    return f"convergence condition{f' {_user(eq)}' if eq else ''}:{shown} {_user(verdict)}"


def _views(details: dict) -> list[list]:
    """The lifted iteration (exact, or of the plant linearised along the reference) and
    the frequency-domain test, as the run's condition recorded them."""
    rows = []
    if "spectral_radius" in details:
        rows.append([f"lifted ({details.get('space', 'error')} iteration)",
                     f"norm {_fmt(details.get('norm'))}, spectral radius "
                     f"{_fmt(details['spectral_radius'])}"])
    lin = details.get("linearised")
    if lin:
        rows.append([f"lifted, linearised along the reference ({lin.get('space')})",
                     f"norm {_fmt(lin['norm'])}, spectral radius "
                     f"{_fmt(lin['spectral_radius'])} (the predicted asymptotic rate)"])
    f = details.get("frequency")
    if f:
        band = f"fails on {f['band_hz'][0]:.4g}-{f['band_hz'][1]:.4g} Hz" if f["band_hz"] \
            else "holds at every frequency"
        rows.append(["frequency test sup|Q(1 - LG)|", f"{_fmt(f['sup'])} at "
                     f"{f['at_hz']:.4g} Hz; {band}"])
    return rows


def _run_section(run_dir: Path, fig_dir: Path) -> Section:
    from ..result import Result
    from .plots import draw_run_plots

    res = Result.from_dir(run_dir)
    spec, summary = res.spec, res.summary
    sec = Section(f"Run {_user(spec.get('name'))} ({_user(run_dir.name)})")
    if spec.get("description"):
        sec.paragraphs.append(_user(spec["description"]))
    trend = "monotone" if summary.get("monotone") else \
        f"not monotone (first rise at iteration {_user(summary.get('first_nonmonotone'))})"
    sec.paragraphs.append(
        f"Status **{_user(res.status)}** after {_user(summary.get('trials'))} trials "
        f"({_user(summary.get('iterations'))} learning updates): e0 = "
        f"{_user(_fmt(summary.get('e0')))}, "
        f"final = {_fmt(summary.get('e_final'))}, peak/e0 = {_fmt(summary.get('peak_ratio'))}, "
        f"{trend} (a rise below {_user(_fmt(summary.get('monotone_tolerance', 1e-6)))} e0 "
        f"does not count)" + ("; the error alternates (2-cycle)" if summary.get("cycling")
                              else "")
        + f". {_verdict(summary)}.")
    views = _views((_meta(run_dir).get("condition") or {}).get("details") or {})
    if views:
        sec.tables.append(("the lifted and frequency-domain views", ["view", "numbers"], views))
    sec.tables.append(("spec", ["", ""], _brief(spec)))
    m = res.metrics
    shown = m if len(m) <= 16 else m.iloc[list(range(8)) + list(range(len(m) - 8, len(m)))]
    sec.tables.append(("metrics per iteration" + (" (first and last 8)" if len(m) > 16 else ""),
                       list(m.columns), [[_fmt(v) if not isinstance(v, int | bool) else v
                                          for v in row] for row in shown.itertuples(index=False)]))
    if (run_dir / layout.NOTEBOOK).exists():          # a machine session: its lab notebook
        import pandas as pd

        nb = pd.read_csv(run_dir / layout.NOTEBOOK, keep_default_na=False)
        sec.paragraphs.append(f"A session on a machine: {len(nb)} trial(s) recorded, "
                              f"{int(nb['accepted'].sum())} accepted; status "
                              f"**{_user(res.status)}**.")
        sec.tables.append(("the lab notebook (each trial: its log, alignment, the gates' "
                           "decisions on the next input, the operator's note)",
                           ["trial", "accepted", "recorded", "max error", "note", "log",
                            "alignment", "gates", "rejected because"],
                           [[r.trial, "yes" if r.accepted else "no", r.recorded_at,
                             _fmt(float(r.max_error)), r.note, r.log, r.alignment, r.gates,
                             r.rejected_why] for r in nb.itertuples(index=False)]))
    figs = draw_run_plots(res, fig_dir, error_over_time=True)
    captions = ["max and RMS tracking error per iteration", "reference and outputs",
                "learned feed-forward (and feedback)", "tracking error over the trial"]
    sec.figures += list(zip(captions, figs, strict=False))
    meta = _meta(run_dir)
    sec.paragraphs.append(f"ilcbench {_user(meta.get('ilcbench_version'))}, git "
                          f"{_user((meta.get('git') or {}).get('commit') or '-')}; started "
                          f"{_user(meta.get('start'))}.")
    return sec


def _meta(run_dir: Path) -> dict:
    from ..rundir.reader import read_json

    return read_json(run_dir / layout.META)


def _sweep_section(sweep_dir: Path, fig_dir: Path) -> Section:
    from ..campaign.results import load_sweep
    from .plots import sweep_plots

    sweep = load_sweep(sweep_dir)
    info, results = sweep.info, sweep.results
    keys = [k for k in info["grid"] if k != "seed"]
    sec = Section(f"Sweep {_user(sweep_dir.name)}: " + ", ".join(map(_user, keys)))
    sec.paragraphs.append(
        f"{len(results)} combinations of {_user(info.get('spec'))} "
        f"({'zipped' if info.get('zip') else 'full grid'}); fixed overrides: "
        f"{_user(' '.join(map(str, info.get('overrides') or [])) or 'none')}.")
    cols = [c for c in ["index", *keys, "status", "e0", "e_final", "peak_ratio", "monotone",
                        "first_nonmonotone", "cycling", "condition_verdict"]
            if c in results.columns]
    sec.tables.append(("results", cols, [[_fmt(r[c]) for c in cols]
                                         for _, r in results.iterrows()]))
    good = results[(results["monotone"].astype(str) == "True") &
                   (results["status"] == "completed")].sort_values("e_final")
    if len(good):
        sec.tables.append(("best monotone combinations by final error", cols,
                           [[_fmt(r[c]) for c in cols] for _, r in good.head(5).iterrows()]))
    else:
        sec.paragraphs.append("No combination converged monotonically.")
    names = {"curves.png": "max error per iteration, one curve per combination (dashed: not "
                           "monotone)",
             "heatmap_e_final.png": "final max error (hatched: not monotone)",
             "heatmap_peak_ratio.png": "peak / initial error (hatched: not monotone)"}
    for path in sweep_plots(sweep, fig_dir):
        sec.figures.append((names.get(path.name, path.stem), path))
    return sec


TUNE_FIGURES = {"history.png": "Optuna's optimisation history",
                "pareto.png": "Optuna's Pareto front",
                "importances.png": "Optuna's parameter importances",
                "contour.png": "Optuna's contour of the objective over two gains",
                "path.png": "the stepwise path: every step of each gain raised, the one kept "
                            "bold (Delchev Figs. 6-7)",
                "map.png": "every trial over two gains (crosses: infeasible)",
                "best.png": "the best design's error per iteration beside the spec's design"}


def _tune_section(tune_dir: Path, fig_dir: Path) -> Section:
    """A tuning study from its files: the command, the best design against the spec's, the
    stepwise path or the best trials, and the figures the study drew."""
    import shutil

    from ..campaign.results import read_table, read_yaml
    from ..rundir.reader import read_json

    info = read_yaml(tune_dir / layout.TUNE)           # damaged: named, exit 1
    trials = read_table(tune_dir / layout.CANDIDATES)
    keys = [p.partition("=")[0] for p in info.get("space", [])]
    sec = Section(f"Tuning study {_user(tune_dir.name)} ({_user(info.get('method'))}): "
                  + ", ".join(map(_user, keys)))
    sec.paragraphs.append(
        f"{len(trials)} trials of {_user(info.get('base_name'))}; search space "
        f"{_user(' '.join(map(str, info.get('space', []))))}; objective(s) "
        f"{_user(', '.join(map(str, info.get('objectives', []))))}"
        f"; constraints {_user(', '.join(map(str, info.get('constraints') or [])) or 'none')}"
        + (f"; stages {_user(' | '.join(map(str, info.get('stages'))))}"
           if info.get("stages") else "") + ".")
    objectives = [o for o in info.get("objectives", []) if o in trials.columns]
    if (tune_dir / "best.json").exists():
        best = read_json(tune_dir / "best.json")
        rows = [[f"best (trial {best['trial']})", *[_fmt(best["params"].get(k)) for k in keys],
                 *[_fmt(v) for v in best["objectives"].values()]]]
        ref = best.get("spec_design")
        if ref:
            rows.append([f"the spec's design (trial {ref['trial']})",
                         *[_fmt(ref["params"].get(k)) for k in keys],
                         *[_fmt(v) for v in ref["objectives"].values()]])
        sec.tables.append(("the design found (**best.yaml**: ilcbench run "
                           f"{_user(tune_dir)}/best.yaml)", ["", *keys, *best["objectives"]],
                           rows))
    else:
        sec.paragraphs.append("No feasible design was found.")
    if (tune_dir / layout.PATH).exists():
        path = read_table(tune_dir / layout.PATH)
        cols = [c for c in ["step", "stage", *keys, "e0", "e_final", "peak_ratio", "monotone",
                            "decision"] if c in path.columns]
        sec.tables.append(("the stepwise path", cols,
                           [[_fmt(r[c]) for c in cols] for _, r in path.iterrows()]))
    elif objectives:
        cols = [c for c in ["trial", *keys, *objectives, "feasible", "state", "e0",
                            "e_final"] if c in trials.columns]
        top = trials[trials["feasible"].astype(str) == "True"].sort_values(
            [*objectives, "trial"]).head(10)
        sec.tables.append(("the ten best feasible trials", cols,
                           [[_fmt(r[c]) for c in cols] for _, r in top.iterrows()]))
    fig_dir.mkdir(parents=True, exist_ok=True)
    for name, caption in TUNE_FIGURES.items():
        src = tune_dir / layout.PLOTS / name
        if src.exists():
            sec.figures.append((caption, Path(shutil.copy2(src, fig_dir / name))))
    return sec


def _comparison(dirs, kinds, out: Path) -> Section:
    from ..result import Result
    from .plots import overlay

    sec = Section("Comparison")
    rows, runs = [], []
    for d, k in zip(dirs, kinds, strict=True):
        if k != "run":
            continue
        res = Result.from_dir(d)
        s = res.summary
        label = f"{res.spec.get('name')} ({res.spec.get('law', {}).get('kind')})"
        runs.append((label, res.columns))
        rows.append([label, res.status, _fmt(s.get("e0")), _fmt(s.get("e_final")),
                     _fmt(s.get("peak_ratio")), s.get("monotone"), _fmt(s.get("condition")),
                     _fmt(s.get("condition_verdict"))])
    if rows:
        sec.tables.append(("side by side", ["run", "status", "e0", "e_final", "peak/e0",
                                            "monotone", "condition", "verdict"], rows))
        sec.figures.append(("convergence of the runs", overlay(runs, out / "overlay.png")))
    return sec


CSS = """body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.2em;font-size:.85em}
td,th{border:1px solid #ccc;padding:.2em .5em;text-align:right}th{background:#f3f3f3}
td:first-child{text-align:left}figure{margin:1em 0}img{max-width:100%}
figcaption{font-size:.85em;color:#555}h2{border-bottom:1px solid #ddd;padding-bottom:.2em}"""

# The page counts its own images once loaded (a browser test reads the attribute).
SELF_CHECK = """<script>window.addEventListener('load',function(){var i=document.images,n=0;
for(var k=0;k<i.length;k++){if(i[k].complete&&i[k].naturalWidth>0)n++;}
document.body.setAttribute('data-images-loaded',n+'/'+i.length);});</script>"""


# A user's string (a spec's name or description, a note, an override, a file's value) inside
# our own text, between these marks: each renderer escapes it whole, so none of our markup
# (**bold**) nor any of Markdown's applies to it.
_U0, _U1 = "\x02", "\x03"


def _user(text) -> str:
    return _U0 + str(text).replace(_U0, "").replace(_U1, "") + _U1


def _segments(text: str):
    """(ours, text) pieces of a string that may hold :func:`_user` strings."""
    for k, piece in enumerate(str(text).replace(_U1, _U0).split(_U0)):
        if piece:
            yield k % 2 == 0, piece


def _h(text) -> str:
    """Our text for HTML, **bold** ours only; a user's string escaped whole."""
    return _bold("".join(html.escape(p) if ours else html.escape(p).replace("*", "&#42;")
                         for ours, p in _segments(text)))


def _html(title: str, sections: list[Section]) -> str:
    plain = "".join(p for _, p in _segments(title))
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>"
             f"{html.escape(plain)}</title><style>{CSS}</style></head><body>",
             f"<h1>{_h(title)}</h1>"]
    for sec in sections:
        parts.append(f"<h2>{_h(sec.title)}</h2>")
        # every string from a spec or a command line is escaped; **bold** is ours
        parts += [f"<p>{_h(p)}</p>" for p in sec.paragraphs]
        for caption, header, rows in sec.tables:
            parts.append(f"<table><caption>{_h(caption)}</caption><tr>"
                         + "".join(f"<th>{html.escape(_plain(h))}</th>" for h in header)
                         + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{html.escape(_plain(c))}</td>" for c in row)
                      + "</tr>" for row in rows]
            parts.append("</table>")
        for caption, path in sec.figures:
            data = base64.b64encode(Path(path).read_bytes()).decode()
            parts.append(f"<figure><img alt='{html.escape(caption)}' "
                         f"src='data:image/png;base64,{data}'><figcaption>"
                         f"{html.escape(caption)}</figcaption></figure>")
    parts.append(SELF_CHECK + "</body></html>")
    return "\n".join(parts)


def _bold(text: str) -> str:
    import re

    return re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", text)


def _plain(text) -> str:
    """A string without the marks of :func:`_user`."""
    return "".join(p for _, p in _segments(text))


# every character Markdown (CommonMark, GitHub's) gives a meaning inside a line: links and
# images ([ ] ( ) !), emphasis (* _ ~), code (`), HTML and autolinks (< >: escaped as
# entities, as & is), tables (|), headings (#), escapes (\\); at a line's start also a
# list's or a rule's mark (- + = and "1." / "1)")
_MD_SPECIAL = str.maketrans({c: "\\" + c for c in "\\`*_{}[]()!#~|"})


def _md(text) -> str:
    """A user's text for Markdown, shown as it is (as report.html shows it): every
    character with a meaning there escaped, so that no link, image, emphasis, inline HTML or
    table break of its own is live; on one line."""
    import html
    import re

    text = _plain(text).replace("\r", " ").replace("\n", " ").strip()
    text = re.sub(r"^[-+=]", r"\\\g<0>", text.translate(_MD_SPECIAL))
    text = re.sub(r"^(\d+)\.(?=\s|$)", r"\1\\.", text)
    return html.escape(text, quote=False)


def _m(text) -> str:
    """Our text for Markdown (its **bold** kept), each user's string in it escaped whole."""
    import html

    return "".join(html.escape(p, quote=False).replace("|", "\\|").replace("\n", " ")
                   if ours else _md(p) for ours, p in _segments(text))


def _markdown(title: str, sections: list[Section], out: Path) -> str:
    from urllib.parse import quote

    lines = [f"# {_m(title)}", ""]
    for sec in sections:
        lines += [f"## {_m(sec.title)}", ""]
        lines += [_m(p) + "\n" for p in sec.paragraphs]
        for caption, header, rows in sec.tables:
            lines += [f"**{_m(caption)}**", "", "| " + " | ".join(map(_md, header)) + " |",
                      "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(_md(c) for c in row) + " |" for row in rows]
            lines.append("")
        for caption, path in sec.figures:      # a folder named after a run: percent-encoded
            lines += [f"![{_md(caption)}]({quote(Path(path).relative_to(out).as_posix())})",
                      ""]
    return "\n".join(lines)
