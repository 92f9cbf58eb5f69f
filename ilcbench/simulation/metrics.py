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
    convergence condition's value, with its verdict and equation. ``rising_since``: the
    iteration K from which e_l^max rose at every iteration to the last (:func:`rising_since`),
    None when the run does not end rising.
    """
    e = np.asarray(max_errors, float)
    out = {"e0": None, "e_final": None, "e_peak": None, "peak_ratio": None, "monotone": None,
           "first_nonmonotone": None, "cycling": False, "trials": int(len(e)),
           "iterations": max(0, int(len(e)) - 1), "iterations_to_tolerance": None,
           "monotone_tolerance": tolerance, "monotone_on": on, "status": status,
           "condition": None if condition is None else condition.value,
           "condition_verdict": None if condition is None else condition.verdict,
           "condition_equation": None if condition is None else condition.equation,
           "rising_since": None}
    if len(e) == 0:
        return out
    j = e if judged is None else np.asarray(judged, float)
    rises = np.nonzero(j[1:] > j[:-1] + tolerance * j[0])[0]
    out.update(e0=float(e[0]), e_final=float(e[-1]), e_peak=float(np.max(e)),
               peak_ratio=float(np.max(e) / e[0]) if e[0] > 0 else None,
               monotone=bool(len(rises) == 0),
               first_nonmonotone=int(rises[0] + 1) if len(rises) else None,
               cycling=is_cycling(e), rising_since=rising_since(e, tolerance))
    if stop_tolerance is not None:
        hit = np.nonzero(e <= stop_tolerance)[0]
        out["iterations_to_tolerance"] = int(hit[0]) if len(hit) else None
    return out


RISING_STEPS = 3     # rises in a row at the end of a run that make it "rising"


def rising_since(e, tolerance: float = 1e-6, steps: int = RISING_STEPS) -> int | None:
    """The iteration K from which e_l^max rises at every iteration to the last, if that is
    at least ``steps`` iterations: e_l > e_{l-1} + tolerance e_0 for every l = K..last, and
    not for l = K - 1 (a rise is what breaks ``monotone``, measured the same way). None when
    the run does not end so: a run whose error fell and grows again at a steady rate (a
    violated condition, a learning transient) ends rising, whatever e_final is against e_0;
    one or two rises at the end (noise at the error's floor) do not count."""
    e = np.asarray(e, float)
    if len(e) < steps + 1 or not np.all(np.isfinite(e[-(steps + 1):])):
        return None
    up = e[1:] > e[:-1] + tolerance * e[0]
    if not np.all(up[-steps:]):
        return None
    falls = np.nonzero(~up)[0]
    return int(falls[-1] + 2) if len(falls) else 1


def leading_unreachable(exp) -> int | None:
    """How many samples at the start of a trial no input reaches: d, y_0..y_{d-1} fixed by
    the initial state whatever the input (d the relative degree: the first k with
    C A^(k-1) B non-zero on the tracked outputs, 0 with direct feedthrough D); 1 for a
    simulated mechanical plant (y(0) is the initial state's); None where ilcbench does not
    know (a machine, a plant of its own kind)."""
    plant = exp.plant
    if getattr(exp, "machine", None) is not None:
        return None
    tracked = list(exp.tracked)
    if plant.linear:
        try:
            A, B, C, D = plant.discrete(exp.spec.grid.h, "true")
        except Exception:  # noqa: BLE001 - no model, no claim
            return None
        C = np.asarray(C, float)[tracked]
        if np.any(np.asarray(D, float)[tracked] != 0):
            return 0
        x = np.asarray(B, float)
        scale = np.abs(C).max() * np.abs(x).max()
        N = len(exp.t) - 1
        for k in range(N):
            if np.abs(C @ x).max() > 1e-12 * (scale or 1.0):
                return k + 1
            x = A @ x
        return N + 1
    return 1 if plant.mechanical else None


def reachable_error(e, tracked, d: int | None) -> tuple[float | None, float | None]:
    """(e^max over the samples an input reaches, e^max over the d samples before them) of
    one trial's error e (N+1, ny): max over t of the Euclidean norm of the tracked error."""
    if d is None:
        return None, None
    norm = np.sqrt(np.sum(np.asarray(e, float)[:, tracked] ** 2, axis=1))
    head, tail = norm[:d], norm[d:]
    return (float(tail.max()) if len(tail) else None,
            float(head.max()) if len(head) else 0.0)


def unreachable_note(summary: dict, d: int, unreachable: float, h: float) -> str | None:
    """The warning when the unreachable samples decide e^max (None when they do not): the
    error there is the same at every iteration, so e^max cannot fall below it, and the
    summary's e_final says nothing about learning."""
    e_final, reach = summary.get("e_final"), summary.get("e_final_reachable")
    e0, tol = summary.get("e0") or 0.0, summary.get("monotone_tolerance") or 0.0
    if e_final is None or not unreachable > max(tol * e0, 1e-12 * e0, 0.0) or \
            (reach is not None and unreachable <= reach):
        return None
    where = "t = 0" if d == 1 else f"the first {d} samples (t < {d * h:g} s)"
    why = ("the initial condition: the plant starts where its initial state puts it, "
           "whatever the input" if d == 1 else
           f"the plant's relative degree {d}: no input reaches an output before sample {d}")
    reach_text = "none" if reach is None else f"{reach:.4e}"
    return (f"the error at {where} ({unreachable:.4g}) is out of every input's reach "
            f"({why}) and it is e^max: e_final = {e_final:.4e} cannot fall below it; on the "
            f"samples the input reaches e_final_reachable = {reach_text} (start the "
            f"reference where the plant starts, y_d(0) = y(0), or set plant.x0 to match it)")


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
