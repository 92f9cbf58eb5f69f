"""Per-iteration error measures and the learning-transient diagnostics of a whole run."""

from __future__ import annotations

import numpy as np


def metric_names(channels: list[str], tracked: list[int]) -> list[str]:
    """The columns of metrics.csv, in order."""
    return (["iteration", "max_error", "rms_error"] + [f"max_{channels[j]}" for j in tracked]
            + [f"rms_{channels[j]}" for j in tracked] + ["norm_error"]
            + [f"norm_{channels[j]}" for j in tracked])


def judged_column(on: str) -> str:
    """The metrics column that ``metrics.monotone_on`` judges monotone convergence on."""
    return f"{on}_error"


def iteration_metrics(e: np.ndarray, channels: list[str], tracked: list[int]) -> dict:
    """Metrics of one trial's error e (N+1, ny) over the tracked channels.

    ``max_error`` is max over t of the Euclidean norm of the tracked error, Delchev's e_l^max;
    ``rms_error`` the root mean square over t of that norm; ``norm_error`` the 2-norm of the
    whole trial's error, sqrt(sum over t of |e(t)|^2) = sqrt(N+1) rms (what
    IterativeLearningControl2.jl and most of the literature report as |e_k|), per channel too.
    """
    from ..jit import call
    from .engine import error_stats  # compiled: importing metrics stays numba-free

    e = np.ascontiguousarray(e, dtype=np.float64)
    stats = np.empty(2 + 2 * len(tracked))
    call(error_stats, e, np.asarray(tracked, dtype=np.int64), stats)
    if not np.all(np.isfinite(stats)):
        sub = e[:, tracked]
        scale = float(np.max(np.abs(sub))) if sub.size else 0.0
        if np.isfinite(scale) and scale > 0:
            # the squares overflowed, not the error: the same metrics of e / scale, scaled
            # back (only here: the compiled pass above is bit for bit what it always was)
            call(error_stats, np.ascontiguousarray(e / scale), np.asarray(tracked,
                 dtype=np.int64), stats)
            with np.errstate(over="ignore"):
                stats = stats * scale
    row = {"max_error": float(stats[0]), "rms_error": float(stats[1])}
    for n, j in enumerate(tracked):
        row[f"max_{channels[j]}"] = float(stats[2 + n])
    for n, j in enumerate(tracked):
        row[f"rms_{channels[j]}"] = float(stats[2 + len(tracked) + n])
    root = np.sqrt(len(e))
    with np.errstate(over="ignore"):
        row["norm_error"] = float(stats[1] * root)
        for n, j in enumerate(tracked):
            row[f"norm_{channels[j]}"] = float(stats[2 + len(tracked) + n] * root)
    return row


def summarize(max_errors, status: str, condition=None, tolerance: float = 1e-6,
              stop_tolerance: float | None = None, judged=None, on: str = "max") -> dict:
    """Learning-transient summary of the e_l^max sequence (Delchev's monotonicity question).

    ``monotone``: e_l^max never rose by more than ``monotone_tolerance`` times e_0^max from
    one iteration to the next (wiggles at the integrator's floor are no learning transient);
    with ``judged`` (and its name ``on``: rms, norm) that sequence is judged instead
    (``metrics.monotone_on``: the theory of a law may promise monotone 2-norms only);
    ``first_nonmonotone``: the first iteration l with such a rise. ``cycling``: the error
    alternates up and down in the last iterations instead of converging (a stall in a
    2-cycle). ``iterations_to_tolerance``: the first iteration with e_l^max <= the spec's
    stop tolerance (None without one, or if never reached). ``trials``: trials run (iteration
    0 is the first); ``iterations``: learning updates between them. ``condition``: the
    convergence condition's value, with its verdict and equation.
    """
    e = np.asarray(max_errors, float)
    out = {"e0": None, "e_final": None, "e_peak": None, "peak_ratio": None, "monotone": None,
           "first_nonmonotone": None, "cycling": False, "trials": int(len(e)),
           "iterations": max(0, int(len(e)) - 1), "iterations_to_tolerance": None,
           "monotone_tolerance": tolerance, "monotone_on": on, "status": status,
           "condition": None if condition is None else condition.value,
           "condition_verdict": None if condition is None else condition.verdict,
           "condition_equation": None if condition is None else condition.equation}
    if len(e) == 0:
        return out
    j = e if judged is None else np.asarray(judged, float)
    rises = np.nonzero(j[1:] > j[:-1] + tolerance * j[0])[0]
    out.update(e0=float(e[0]), e_final=float(e[-1]), e_peak=float(np.max(e)),
               peak_ratio=float(np.max(e) / e[0]) if e[0] > 0 else None,
               monotone=bool(len(rises) == 0),
               first_nonmonotone=int(rises[0] + 1) if len(rises) else None,
               cycling=is_cycling(e))
    if stop_tolerance is not None:
        hit = np.nonzero(e <= stop_tolerance)[0]
        out["iterations_to_tolerance"] = int(hit[0]) if len(hit) else None
    return out


def is_cycling(e: np.ndarray, window: int = 8) -> bool:
    """True when the last ``window`` steps of e alternate in sign and do not shrink."""
    if len(e) < window + 2:
        return False
    tail = e[-(window + 1):]
    d = np.diff(tail)
    alternating = np.all(d[1:] * d[:-1] < 0)
    # a converging oscillation shrinks; a cycle keeps its amplitude within 10 %
    amp = np.abs(d)
    return bool(alternating and amp[-1] > 0.5 * amp[0] and np.min(tail) > 0)


def bands(curves, quantiles=(0.05, 0.5, 0.95)) -> dict:
    """Per iteration, the mean and quantiles of several runs' e_l^max (replicates with
    independent noise); a run that stopped early counts up to where it stopped."""
    n = max(len(c) for c in curves)
    stack = np.full((len(curves), n), np.nan)
    for i, c in enumerate(curves):
        stack[i, :len(c)] = c
    q = np.nanquantile(stack, quantiles, axis=0)
    return {"iteration": np.arange(n), "mean": np.nanmean(stack, axis=0),
            **{f"q{round(100 * p):02d}": q[j] for j, p in enumerate(quantiles)}}
