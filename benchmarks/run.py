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
    proc = subprocess.run([sys.executable, "-m", "ilcbench", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0,):
        raise RuntimeError(proc.stderr)
    return wall


def ilcbench_delchev(iterations=40, extra=()):
    from ilcbench import api

    with tempfile.TemporaryDirectory() as tmp:
        r = api.run(DELCHEV, [f"iterations={iterations}", *extra], out=Path(tmp) / "r",
                    plots=False)
        size = (Path(tmp) / "r" / "trials.h5").stat().st_size
        return r.timings, list(r.max_errors), size


def floor_two_cores(iterations: int, repeats: int) -> float:
    """Trials per second of the hand-written floor in two processes at once."""
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); import floor_numba, time; "
            f"floor_numba.run(1); t = time.perf_counter(); "
            f"[floor_numba.run({iterations}) for _ in range({repeats})]; "
            f"print(time.perf_counter() - t)")
    # one BLAS thread each, as a sweep's processes run: OpenBLAS's idle threads would spin
    # on the other process's core
    env = os.environ | {name: "1" for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                               "MKL_NUM_THREADS")}
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              env=env) for _ in range(2)]
    seconds = max(float(p.communicate()[0]) for p in procs)
    return 2 * repeats * (iterations + 1) / seconds


def long_study(iterations: int) -> tuple[float, float, float]:
    """(iterations/s in memory, iterations/s writing its run directory, peak RSS MiB) of a
    10^5-iteration study of a 100-sample linear plant, trajectories not stored."""
    code = f"""
import resource, sys, tempfile, time
import ilcbench
from ilcbench import api
spec = {str(ROOT / 'configs' / 'linear_discrete.yaml')!r}
study = ["grid.h=null", "grid.N=100", "grid.T=1", "iterations={iterations}",
         "stop.divergence=null", "storage.trajectories=none"]
with tempfile.TemporaryDirectory() as tmp:
    api.run(spec, ["iterations=0"], out=tmp + "/w", plots=False)     # warm: the kernels
    t = time.perf_counter()
    ilcbench.simulate(spec, study)
    memory = ({iterations} + 1) / (time.perf_counter() - t)
    t = time.perf_counter()
    api.run(spec, study, out=tmp + "/r", plots=False)
    print(memory, ({iterations} + 1) / (time.perf_counter() - t),
          resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout.split()
    return float(out[0]), float(out[1]), int(out[2]) / 1024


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
    # ilcbench and the floor alternate, so that both see the same machine
    pairs = [(ilcbench_delchev(its)[0]["simulate_s"], floor_numba.run(its)[1])
             for _ in range(5)]
    ilc_sim = statistics.median(p[0] for p in pairs)
    floor_sim = statistics.median(p[1] for p in pairs)
    timings, errors, h5_bytes = ilcbench_delchev(its)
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
    # 3b. one run's fixed cost: the run (no figures) against a process that only imports
    # numpy, numba and h5py (and one that also loads a cached compiled function, as any
    # numba program does once), plus the run's own compute, alternating
    def python_wall(code):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, cwd=HERE)
        return time.perf_counter() - t0

    walls, imports, loads = [], [], []
    for _ in range(1 if quick else 5):     # the machine drifts: five of each, alternating
        walls.append(cli_wall(["run", DELCHEV, "--out", tempfile.mkdtemp() + "/r", "-q",
                               "--no-plots"]))
        imports.append(python_wall("import numpy, numba, h5py"))
        loads.append(python_wall("import numpy, numba, h5py, floor_numba; floor_numba.run(0)"))
    wall, imp, load = (statistics.median(v) for v in (walls, imports, loads))
    compute = sum(timings[k] for k in ("simulate_s", "update_s", "write_s", "reference_s"))
    row("3b. one run's fixed cost: run --no-plots vs imports + compute (ratio)",
        round(wall / (imp + compute), 2), "<= 1.5", wall / (imp + compute) <= 1.5,
        f"run {wall:.2f} s; import numpy, numba, h5py {imp:.2f} s; with a cached numba "
        f"function loaded {load:.2f} s (ratio to that + compute "
        f"{wall / (load + compute):.2f}); compute {compute:.2f} s")
    def tf_wall():
        return cli_wall(["run", ROOT / "configs" / "learning_transient.yaml", "--out",
                         tempfile.mkdtemp() + "/r", "-q", "--no-plots", "iterations=40"])

    tf_first = tf_wall()    # compiles this plant's kernels if new, samples it (scipy.signal)
    tf_run, _ = median_of(tf_wall, 1 if quick else 3)
    row("3c. a transfer-function plant's run (learning_transient, 41 iterations, no figures, s)",
        round(tf_run, 2), "measured", True, f"warm: its sampled matrices read back from "
        f"~/.cache/ilcbench/sampled, no scipy.signal; the first of these runs {tf_first:.2f} s "
        "(slower where the plant is new to the caches)")
    help_s, _ = median_of(lambda: cli_wall(["--help"]), 5)
    validate_s, _ = median_of(lambda: cli_wall(["validate", DELCHEV]), 3)
    row("4. start-up: ilcbench --help (s)", round(help_s, 3), "< 0.3", help_s < 0.3,
        f"ilcbench validate {validate_s:.2f} s")
    per_it = h5_bytes / (its + 1)
    share = timings["write_s"] / sum(timings.values())
    row("5. storage: trials.h5 bytes per iteration (default: raw chunks)", int(per_it),
        "1 chunk/it", True, f"write time {timings['write_s']:.2f} s = {share:.0%} of the run "
        f"(no plots); raw doubles {(6284 * 12 * 8)} B per iteration")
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
    # 7. a 64-combination sweep of the Delchev design, trajectories not stored, end to end
    grid = (["law.gains.lp=linspace(0.5,4,8)", "law.gains.lv=linspace(1,8,8)"] if not quick
            else ["law.gains.lp=1,2", "law.gains.lv=4,8"])
    combos = 64 if not quick else 4
    def one_sweep():
        with tempfile.TemporaryDirectory() as tmp:
            return cli_wall(["sweep", ROOT / "configs" / "delchev_pdp_matched.yaml", *grid,
                             "--set", "iterations=40", "--set", "storage.trajectories=none",
                             "--workers", "2", "--out", Path(tmp) / "s"])

    # sweeps and the floor alternate, so that both see the same machine; the floor does the
    # sweep's work (its trials, half on each core), so that both last as long and a drift of
    # the machine's speed within seconds weighs on both alike
    sweeps, floors = [], []
    for _ in range(1 if quick else 5):     # the machine drifts: five pairs, not three
        sweeps.append(one_sweep())
        floors.append(floor_two_cores(40, combos // 2))
    sweep_s = statistics.median(sweeps)
    sweep_rate = combos * 41 / sweep_s
    floor_rate = statistics.median(floors)
    row("7. sweep: 64 Delchev combinations x 41 trials, 2 workers, end to end (trials/s)",
        round(sweep_rate), ">= 500", sweep_rate >= 500,
        f"{sweep_s:.2f} s wall (median of {len(sweeps)}: "
        f"{', '.join(f'{v:.2f}' for v in sweeps)}); the numba floor on two cores: "
        f"{floor_rate:.0f} trials/s, "
        f"ratio {floor_rate / sweep_rate:.1f}x")
    # 7b. several combinations in one compiled call: the floor's kernel, 8 combinations in
    # lockstep against one at a time (what batching a sweep could gain; ilcbench does not)
    one, batched, same = floor_numba.batch_speedup(8, 3 if quick else 7)
    row("7b. 8 Delchev combinations in one compiled call, in lockstep (the floor's kernel)",
        round(one / batched, 2), "> 1 (it pays)", one > batched and same,
        f"{batched * 1e3:.3f} ms a trial batched, {one * 1e3:.3f} ms one at a time (the "
        f"same bits: {same}); ilcbench's engine run so, measured, gains nothing: "
        "docs/performance.md")
    # 7c. a sweep of a small plant (100-200 samples: trials of microseconds), end to end:
    # what is left is each run's own cost (its directory, its condition, building it) and
    # the sweep's start and figures; per run, with the sweep's start and figures removed
    def small_sweep(plots):
        with tempfile.TemporaryDirectory() as tmp:
            return cli_wall(["sweep", ROOT / "configs" / "linear_discrete.yaml",
                             f"law.gains.L=linspace(1,4,{combos})", "--set", "iterations=40",
                             "--workers", "2", "--out", Path(tmp) / "s"]
                            + ([] if plots else ["--no-plots"]))

    small, bare = (statistics.median(small_sweep(p) for _ in range(1 if quick else 3))
                   for p in (True, False))
    one_run = statistics.median(cli_wall(["run", ROOT / "configs" / "linear_discrete.yaml",
                                          "--out", tempfile.mkdtemp() + "/r", "-q",
                                          "--no-plots", "iterations=40"])
                                for _ in range(1 if quick else 3))
    row("7c. sweep of a small plant: 64 combinations of linear_discrete x 41 trials, 2 workers "
        "(s)", round(small, 2), "measured", True,
        f"without figures {bare:.2f} s; one such run alone {one_run:.2f} s; per run in the "
        f"sweep about {2 * (bare - one_run) / combos * 1e3:.0f} ms of a worker (its directory, "
        f"condition and building: the trials take microseconds)")
    # 8. a long study: 10^5 iterations of a 100-sample linear plant, nothing stored, against
    # the hand-written floors (benchmarks/floor_iterations.py), alternating
    import floor_iterations

    n_long = 100_000 if not quick else 10_000
    studies, loops, tight = [], [], []
    for _ in range(1 if quick else 3):
        loops.append(floor_iterations.run(n_long, floor_iterations.study_loops))
        studies.append(long_study(n_long))
        tight.append(floor_iterations.run(n_long, floor_iterations.study))
    memory = statistics.median(s[0] for s in studies)
    on_disk = statistics.median(s[1] for s in studies)
    floor_loops, floor_tight = statistics.median(loops), statistics.median(tight)
    row("8. long study: 10^5 iterations, 100-sample linear plant, in memory (iterations/s)",
        round(memory), ">= 1/3 of the floor", memory >= floor_loops / 3,
        f"the floor (loops over the matrices): {floor_loops:.0f}/s, ratio "
        f"{floor_loops / memory:.1f}x; the two states in registers: {floor_tight:.0f}/s "
        f"({floor_tight / memory:.1f}x); with its run directory (metrics.csv): "
        f"{on_disk:.0f}/s; peak RSS {max(s[2] for s in studies):.0f} MiB")
    # 9. what each storage choice costs, Delchev, 41 iterations
    costs = {}
    for label, extra in (("all, raw", []), ("all, gzip", ["storage.compression=gzip"]),
                         ("every 10", ["storage.trajectories=every"]),
                         ("first and last", ["storage.trajectories=first_last"]),
                         ("none", ["storage.trajectories=none"])):
        timings, _, size = ilcbench_delchev(its, extra)
        costs[label] = (size / (its + 1), timings["write_s"] / (its + 1),
                        timings["simulate_s"] / (its + 1))
    raw = costs["all, raw"]
    row("9. storage: bytes and write time per iteration (all, raw) vs simulation",
        f"{raw[0] / 1e3:.0f} kB, {raw[1] * 1e3:.2f} ms", "write <= simulate", raw[1] <= raw[2],
        "; ".join(f"{k}: {b / 1e3:.0f} kB/it, write {w * 1e3:.2f} ms/it" for k, (b, w, _)
                  in costs.items()) + f"; simulate {raw[2] * 1e3:.2f} ms/it")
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
