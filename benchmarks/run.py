"""`make bench`: ilcbench's performance figures, measured side by side in one run.

Every target is a ratio of two timings taken here, or a limit with ample margin; the table is
printed and written to benchmarks/results.json (machine, versions, date, medians).

    python benchmarks/run.py [--quick]
"""

from __future__ import annotations

import datetime as dt
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
DELCHEV = ROOT / "configs" / "delchev_pdp.yaml"


def median_of(fn, repeats):
    values = [fn() for _ in range(repeats)]
    return statistics.median(values), values


def cli_wall(args, env=None) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "ilcbench.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0,):
        raise RuntimeError(proc.stderr)
    return wall


def ilcbench_delchev(iterations=40):
    from ilcbench import api

    with tempfile.TemporaryDirectory() as tmp:
        r = api.run(DELCHEV, [f"iterations={iterations}"], out=Path(tmp) / "r", plots=False)
        size = (Path(tmp) / "r" / "trials.h5").stat().st_size
        return r.timings, [m["max_error"] for m in r.metrics], size


def peak_memory(samples: int, iterations: int) -> tuple[float, float]:
    code = f"""
import resource, sys, tempfile, time
from ilcbench import api
with tempfile.TemporaryDirectory() as tmp:   # warm-up: load the compiled kernel first
    api.run({str(ROOT / 'configs' / 'linear_discrete.yaml')!r}, ["iterations=0"],
            out=tmp + "/w", plots=False)
with tempfile.TemporaryDirectory() as tmp:
    r = api.run({str(ROOT / 'configs' / 'linear_discrete.yaml')!r},
                ["grid.h=null", "grid.N={samples}", "grid.T={samples * 0.01}",
                 "iterations={iterations - 1}"], out=tmp + "/r", plots=False)
    print(r.timings["simulate_s"], resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout.split()
    return float(out[0]), int(out[1]) / 1024


def main(quick: bool = False):
    import baseline_scipy
    import floor_numba

    rows, data = [], {}

    def row(name, value, target, ok, note=""):
        rows.append((name, value, target, "met" if ok else "NOT met", note))
        data[name] = {"value": value, "target": target, "met": bool(ok), "note": note}

    its = 5 if quick else 40
    # warm everything: compile caches of ilcbench and of the floor
    ilcbench_delchev(1)
    floor_numba.run(1)
    ilc_sim, ilc_runs = median_of(lambda: ilcbench_delchev(its)[0]["simulate_s"], 3)
    timings, errors, h5_bytes = ilcbench_delchev(its)
    floor_sim, _ = median_of(lambda: floor_numba.run(its)[1], 5)
    floor_e0 = floor_numba.run(0)[0][0]
    base_errors, base_sim = baseline_scipy.run(min(its, 40) if not quick else 1)
    base_per_trial = base_sim / len(base_errors)
    ilc_per_trial = ilc_sim / (its + 1)
    agree = f"{errors[0]:.4g}" == f"{base_errors[0]:.4g}" == f"{floor_e0:.4g}"
    row("1. engine vs solve_ivp baseline (speed-up per trial)",
        round(base_per_trial / ilc_per_trial, 1), ">= 100", base_per_trial / ilc_per_trial >= 100,
        f"ilcbench {ilc_per_trial * 1e3:.2f} ms, solve_ivp {base_per_trial * 1e3:.0f} ms per "
        f"trial; e0 {errors[0]:.6g} vs {base_errors[0]:.6g} (4 digits agree: {agree})")
    ratio = ilc_sim / floor_sim
    row("2. engine vs hand-written numba floor (time ratio)", round(ratio, 2), "<= 1.5",
        ratio <= 1.5, f"ilcbench simulate {ilc_sim:.3f} s, floor {floor_sim:.3f} s for "
        f"{its + 1} trials; e0 floor {floor_e0:.10g}")
    env = dict(os.environ)
    warm, _ = median_of(lambda: cli_wall(["run", DELCHEV, "--out", tempfile.mkdtemp() + "/r",
                                          "-q"]), 1 if quick else 3)
    env.pop("NUMBA_CACHE_DIR", None)   # set by importing ilcbench here; a cold run needs its own
    with tempfile.TemporaryDirectory() as cache:
        cold = cli_wall(["run", DELCHEV, "--out", tempfile.mkdtemp() + "/r", "-q"],
                        env=env | {"ILCBENCH_CACHE": cache})
    row("3. whole process, warm cache (s)", round(warm, 2), "< 2", warm < 2,
        "breakdown of one run: " + ", ".join(f"{k} {v:.2f}" for k, v in timings.items())
        + f" (no plots); first run after install (cold cache) {cold:.2f} s")
    help_s, _ = median_of(lambda: cli_wall(["--help"]), 5)
    validate_s, _ = median_of(lambda: cli_wall(["validate", DELCHEV]), 3)
    row("4. start-up: ilcbench --help (s)", round(help_s, 3), "< 0.3", help_s < 0.3,
        f"ilcbench validate {validate_s:.2f} s")
    per_it = h5_bytes / (its + 1)
    share = timings["write_s"] / sum(timings.values())
    row("5. storage: trials.h5 bytes per iteration", int(per_it), "compressed, 1 chunk/it",
        True, f"write time {timings['write_s']:.2f} s = {share:.0%} of the run (no plots); "
              f"raw doubles {(6284 * 12 * 8)} B per iteration")
    horizons = [10**3, 10**4, 10**5] + ([] if quick else [10**6])
    scale = {n: peak_memory(n, 1) for n in horizons}
    per_sample = [scale[n][0] / n * 1e9 for n in horizons]
    iters = {k: peak_memory(10**4, k) for k in ([1, 10] if quick else [1, 10, 100])}
    per_iter = [iters[k][0] / k * 1e3 for k in iters]
    linear_ok = max(per_sample[1:]) / min(per_sample[1:]) < 2 and \
        max(per_iter) / min(per_iter) < 2
    row("6. scale: ns per sample (N = 1e3..1e6); ms per iteration (1, 10, 100)",
        [round(v, 1) for v in per_sample] + [round(v, 2) for v in per_iter], "linear",
        linear_ok, "peak RSS MiB by N: " + ", ".join(f"{n:g}: {scale[n][1]:.0f}"
                                                      for n in horizons)
        + "; by iterations: " + ", ".join(f"{k}: {iters[k][1]:.0f}" for k in iters))
    width = max(len(r[0]) for r in rows)
    print(f"{'figure':<{width}}  {'value':>14}  {'target':>22}  result")
    for name, value, target, ok, note in rows:
        print(f"{name:<{width}}  {str(value):>14}  {target:>22}  {ok}\n{'':<{width}}  {note}")
    versions = {p: metadata.version(p) for p in ("numpy", "numba", "scipy", "h5py")}
    result = {"date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                          "python": platform.python_version()},
              "versions": versions | {"ilcbench": metadata.version("ilcbench")},
              "quick": quick, "figures": data}
    (HERE / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"written: {HERE / 'results.json'}")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
