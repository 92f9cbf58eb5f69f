"""Reports from stored results only (no simulation): ``report.html`` (self-contained, figures
embedded) and ``report.md`` beside PNG files, for runs, sweeps, or several of them."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UsageError


@dataclass
class Section:
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[tuple[str, list[str], list[list]]] = field(default_factory=list)
    figures: list[tuple[str, Path]] = field(default_factory=list)


def kind_of(path: Path) -> str:
    if (path / "sweep.yaml").exists() and (path / "results.csv").exists():
        return "sweep"
    if (path / "summary.json").exists() and (path / "metrics.csv").exists():
        return "run"
    raise UsageError(f"{path}: neither a run directory (summary.json, metrics.csv) nor a sweep "
                     f"directory (sweep.yaml, results.csv)")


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
        from .storage import _os_failure

        raise _os_failure(out, exc) from None
    sections: list[Section] = []
    if len(dirs) > 1:
        sections.append(_comparison(dirs, kinds, out))
    for i, (d, k) in enumerate(zip(dirs, kinds, strict=True)):
        fig_dir = out / f"{i:02d}-{d.name}"
        sections.append(_run_section(d, fig_dir) if k == "run" else _sweep_section(d, fig_dir))
    title = "ilcbench report: " + ", ".join(d.name for d in dirs)
    html_path, md_path = out / "report.html", out / "report.md"
    from .storage import write_atomic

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
    plant = spec["plant"]
    return [
        ["plant", f"{plant['kind']} (actual: {plant.get('actual')}, model: {plant.get('model')})"],
        ["reference", spec["reference"]["kind"]],
        ["grid", f"T = {spec['grid']['T']:g} s, h = {spec['grid'].get('h') or '-'}, "
                 f"N = {spec['grid'].get('N') or '-'}"],
        ["law", f"{law['kind']}: " + ", ".join(f"{k} = {v}" for k, v in gains.items())
         + (f", delta = {law['delta']}" if law.get("delta") else "")
         + (f", saturation = {law['saturation']}" if law.get("saturation") else "")],
        ["feedback", fb["kind"] + "".join(f", {k} = {v}" for k, v in fb.items() if k != "kind")],
        ["noise", ", ".join(noisy) or "none"],
        ["iterations", spec["iterations"]], ["seed", spec.get("seed", 0)]]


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
    return f"convergence condition{f' {eq}' if eq else ''}:{shown} {verdict}"


def _run_section(run_dir: Path, fig_dir: Path) -> Section:
    from .plots import draw_run_plots
    from .results import Result

    res = Result.from_dir(run_dir)
    spec, summary = res.spec, res.summary
    sec = Section(f"Run {spec.get('name')} ({run_dir.name})")
    if spec.get("description"):
        sec.paragraphs.append(str(spec["description"]))
    trend = "monotone" if summary.get("monotone") else \
        f"not monotone (first rise at iteration {summary.get('first_nonmonotone')})"
    sec.paragraphs.append(
        f"Status **{res.status}** after {summary.get('trials')} trials "
        f"({summary.get('iterations')} learning updates): e0 = {_fmt(summary.get('e0'))}, "
        f"final = {_fmt(summary.get('e_final'))}, peak/e0 = {_fmt(summary.get('peak_ratio'))}, "
        f"{trend} (a rise below {summary.get('monotone_tolerance', 1e-6):g} e0 does not count)"
        + ("; the error alternates (2-cycle)" if summary.get("cycling") else "")
        + f". {_verdict(summary)}.")
    sec.tables.append(("spec", ["", ""], _brief(spec)))
    m = res.metrics
    shown = m if len(m) <= 16 else m.iloc[list(range(8)) + list(range(len(m) - 8, len(m)))]
    sec.tables.append(("metrics per iteration" + (" (first and last 8)" if len(m) > 16 else ""),
                       list(m.columns), [[_fmt(v) if not isinstance(v, int | bool) else v
                                          for v in row] for row in shown.itertuples(index=False)]))
    figs = draw_run_plots(res, fig_dir, error_over_time=True)
    captions = ["max and RMS tracking error per iteration", "reference and outputs",
                "learned feed-forward (and feedback)", "tracking error over the trial"]
    sec.figures += list(zip(captions, figs, strict=False))
    meta = _meta(run_dir)
    sec.paragraphs.append(f"ilcbench {meta.get('ilcbench_version')}, git "
                          f"{(meta.get('git') or {}).get('commit') or '-'}; started "
                          f"{meta.get('start')}.")
    return sec


def _meta(run_dir: Path) -> dict:
    from .results import read_json

    return read_json(run_dir / "meta.json")


def _sweep_section(sweep_dir: Path, fig_dir: Path) -> Section:
    from .plots import sweep_plots
    from .results import load_sweep

    sweep = load_sweep(sweep_dir)
    info, results = sweep.info, sweep.results
    keys = [k for k in info["grid"] if k != "seed"]
    sec = Section(f"Sweep {sweep_dir.name}: " + ", ".join(keys))
    sec.paragraphs.append(
        f"{len(results)} combinations of {info.get('spec')} "
        f"({'zipped' if info.get('zip') else 'full grid'}); fixed overrides: "
        f"{' '.join(info.get('overrides') or []) or 'none'}.")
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


def _comparison(dirs, kinds, out: Path) -> Section:
    from .plots import overlay
    from .results import Result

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


def _html(title: str, sections: list[Section]) -> str:
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>"
             f"{html.escape(title)}</title><style>{CSS}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    for sec in sections:
        parts.append(f"<h2>{html.escape(sec.title)}</h2>")
        # every string from a spec or a command line is escaped; **bold** is ours
        parts += [f"<p>{_bold(html.escape(p))}</p>" for p in sec.paragraphs]
        for caption, header, rows in sec.tables:
            parts.append(f"<table><caption>{html.escape(caption)}</caption><tr>"
                         + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>")
            parts += ["<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                      for row in rows]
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


def _markdown(title: str, sections: list[Section], out: Path) -> str:
    lines = [f"# {title}", ""]
    for sec in sections:
        lines += [f"## {sec.title}", ""]
        lines += [p + "\n" for p in sec.paragraphs]
        for caption, header, rows in sec.tables:
            lines += [f"**{caption}**", "", "| " + " | ".join(map(str, header)) + " |",
                      "|" + "---|" * len(header)]
            lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
            lines.append("")
        for caption, path in sec.figures:
            lines += [f"![{caption}]({Path(path).relative_to(out)})", ""]
    return "\n".join(lines)
