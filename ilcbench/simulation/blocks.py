"""Iterations in compiled blocks: many trials of the learning loop in one compiled call.

Where the trial, its measurement and the law's update are all compiled (a simulated plant
without noise, a measurement in :mod:`.engine`, a law whose ``compiled_update`` gives its
kernel: the papers' error-shift laws, Delchev's PD-P, gradient and Q-filtered ILC, any of
them with a learning filter Q), one call of
:func:`run_block` runs a block of
iterations: trial, measurement, metrics (``error_stats``), the stop rules and the storage
selection, then the update, exactly the kernels the per-iteration path of
:func:`~ilcbench.simulation.loop.iterate` calls one by one, so both give the same bits.

The kernel hands back to the per-iteration path at the first iteration that is not plain
(the state blows up, a metric or the update is not finite): that path redoes the iteration
from the same drive and says what happened, as it always did. Blocks are sized to take
about :data:`BLOCK_SECONDS` each (their size never changes a result), so that a Ctrl-C or
SIGTERM, which waits for the block in progress, ends the run within that time, every
completed iteration kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..jit import borrowed, call, keep_alive, kernel, njit, specialise
from ..laws.filters import apply_sos
from .engine import RATE_NONE, error_stats, measure_exact, measure_linear

ENABLED = True           # False: every run on the per-iteration path (tests compare them)
BLOCK_SECONDS = 0.02     # a block's wall time, the most a signal waits
MAX_BLOCK = 1 << 16      # iterations in one block, at most
MAX_BLOCK_BYTES = 32 << 20   # trajectories a block may hold for storage
REGISTER_STATE = 8       # states (inputs, tracked outputs) a fused trial keeps in registers

# run_block's outcomes
DONE, STOPPED, HANDOVER = 0, 1, 2

# Bound per (plant, feedback, input stage, measurement, law) by ilcbench.jit.specialise.
trial = measure = update = None


@kernel
def _plain(stats, root, nt):
    """Every metric finite, the norms sqrt(N+1) rms included."""
    ok = np.isfinite(stats[1] * root)
    for c in range(stats.shape[0]):
        ok = ok and np.isfinite(stats[c]) and (c < 2 + nt or np.isfinite(stats[c] * root))
    return ok


@kernel
def _kept(w, stored, n):
    """Trial buffers ``w`` with the stored arrays of kept iteration n (u, u_fb, y, e, x) in
    place of their own: its trial writes them where they are kept, not copied there after
    (0.1 ms an iteration of a Delchev run, which keeps every iteration by default)."""
    xs, xdots, ufs, ufbs, y, e, edot, ep, ep_dot, ep_ddot = w
    return (stored[4][n], xdots, stored[0][n], stored[1][n], stored[2][n], stored[3][n], edot,
            ep, ep_dot, ep_ddot)


@kernel
def _clipped(nxt, sat):
    """nxt = sat(nxt) in place, as Law.update clips; False (nxt left as it is) if nxt is not
    finite."""
    finite = True
    for k in range(nxt.shape[0]):
        for j in range(nxt.shape[1]):
            finite &= np.isfinite(nxt[k, j])        # no branch: the loop stays short
    bounded = False
    for j in range(sat.shape[0]):
        bounded |= sat[j] < np.inf
    if finite and bounded:      # sat(v) = v for a finite v: nothing to do unbounded
        for k in range(nxt.shape[0]):
            for j in range(nxt.shape[1]):
                nxt[k, j] = min(max(nxt[k, j], -sat[j]), sat[j])
    return finite


def measured_trial(sim, drive, meas, w, tracked, stats):
    """A block's trial: the engine's ``trial`` (``sim``: its arguments around the drive),
    then, if it completed, ``measure`` and the metrics; the samples completed. A plant may
    give this in one pass (``map_trial_measured`` of a discrete linear plant)."""
    xs, xdots, ufs, ufbs, y, e, edot, ep, ep_dot, ep_ddot = w
    done = trial(sim[0], sim[1], sim[2], sim[3], sim[4], drive, *sim[5:], xs, xdots, ufs,
                 ufbs)
    if done == xs.shape[0]:
        measure(xs, xdots, ufs, ufbs, meas, y, e, edot, ep, ep_dot, ep_ddot)
        error_stats(e, tracked, stats)
    return done


def run_block(first, count, last, drive, sim, meas, law, q, sat, tracked, bounds, keep,
              rows, stored, work):
    """Iterations first .. first+count-1 (at most up to ``last``); returns (outcome, done,
    stored): DONE (all of them, or ``last`` reached), STOPPED (a stop rule after ``done``
    iterations) or HANDOVER (iteration first+done is left to the per-iteration path).

    ``drive`` is trial ``first``'s drive and becomes the next one's; ``sim`` and ``meas``
    the trial's and the measurement's arguments; ``law`` the update's; ``q`` = (filtered,
    the learning filter's arguments of :func:`~ilcbench.laws.filters.apply_sos`); ``bounds`` =
    (divergence, tolerance, sqrt(N+1)); ``keep[b]``: store iteration first+b in
    ``stored`` (u, u_fb, y, e, x; rows in order; zeros beforehand: a fused trial leaves u_fb
    as it is); ``rows``: the metrics rows, columns as
    :func:`~ilcbench.simulation.metrics.metric_names` (the norms sqrt(N+1) rms); ``work``:
    two sets of trial buffers used in turn, so the last completed iteration's trajectories
    are intact when the block ends.
    """
    n1, nt = drive.shape[0], len(tracked)
    # every array through views numba does not reference-count in the calls of the loop
    # (ilcbench.jit.borrowed): the caller holds the arguments, ``held`` the block's own
    sim, meas, law, q, stored, work = borrowed((sim, meas, law, q, stored, work))
    held = (np.empty(2 + 2 * nt), np.empty(drive.shape), np.empty(drive.shape))
    stats, nxt, filtered = borrowed(held)
    cur, home = borrowed(drive), True   # the next drive is made in a spare buffer, swapped in
    outcome, done, n_stored = DONE, count, 0
    for b in range(count):
        i = first + b
        w = _kept(work[b % 2], stored, n_stored) if keep[b] else work[b % 2]
        xs, xdots, ufs, ufbs, y, e, edot, ep, ep_dot, ep_ddot = w
        if trial(sim, cur, meas, w, tracked, stats) < n1 or \
                not _plain(stats, bounds[2], nt):
            outcome, done = HANDOVER, b
            break
        rows[b, 0] = i            # the row as iteration_metrics makes it: the norms last
        rows[b, 1:3 + 2 * nt] = stats
        rows[b, 3 + 2 * nt] = stats[1] * bounds[2]
        for n in range(nt):
            rows[b, 4 + 2 * nt + n] = stats[2 + nt + n] * bounds[2]
        n_stored += keep[b]
        if stats[0] > bounds[0] or stats[0] <= bounds[1]:
            outcome, done = STOPPED, b + 1
            break
        if i == last:
            done = b + 1
            break
        update(ufs, (e, edot, xs, ep, ep_dot, ep_ddot), *law, nxt)
        if q[0]:
            apply_sos(nxt, *q[1], filtered)
            if not _clipped(filtered, sat):
                outcome, done = HANDOVER, b
                break
            cur, filtered = filtered, cur
        else:
            if not _clipped(nxt, sat):
                outcome, done = HANDOVER, b
                break
            cur, nxt = nxt, cur
        home = not home
    if not home:
        drive[:] = cur
    keep_alive(held)
    return outcome, done, n_stored


@dataclass
class Block:
    """Iterations ``first`` .. ``first + len(rows) - 1`` run in one compiled call: their
    metrics rows (columns ``names``), the trajectories the storage choice keeps
    (``stored``: (iteration, arrays)) and the last iteration's (``last``: its arrays)."""

    first: int
    names: list[str]
    rows: np.ndarray
    stored: list[tuple[int, dict]]
    last: dict

    def __len__(self) -> int:
        return len(self.rows)

    def row(self, b: int) -> dict:
        """Row b as the per-iteration path writes it (``iteration`` an int)."""
        values = self.rows[b]
        return {"iteration": int(values[0]), **{k: float(v) for k, v in
                                                 zip(self.names[1:], values[1:], strict=True)}}

    def offers(self):
        """(iteration, arrays) to offer a storage selector: the stored ones, then the last
        iteration if it is not among them (held back, in case it ends the run)."""
        last = self.first + len(self) - 1
        yield from self.stored
        if not self.stored or self.stored[-1][0] != last:
            yield last, self.last


class Plan:
    """An experiment whose loop runs in compiled blocks (see :func:`plan`)."""

    def __init__(self, exp, update_kernel, update_args):
        engine, m, plant = exp.engine, exp.measure, exp.plant
        n1, nx, nu, ny = len(exp.t), plant.nx, plant.nu, plant.ny
        if m.linear:             # e' only for a law that reads it (Law.uses_rate)
            self.meas = m.linear_args[:5] + (m.linear_args[5] if exp.law.uses_rate
                                             else RATE_NONE,)
            mkernel, npos = measure_linear_args, 0
        else:
            self.meas = (m.gear, *m.layout, m.yd, m.yd_dot, *m.pd)
            mkernel, npos = measure_exact_args, plant.npos
        # a discrete linear plant's trial, measurement and metrics in one pass
        fused = plant.map_trial_measured if m.linear and \
            engine.kernel is getattr(plant, "map_trial", None) else None
        self.kernel = specialise(run_block, trial=fused or specialise(
            measured_trial, trial=engine.kernel, measure=mkernel), update=update_kernel)
        self.exp, self.law = exp, update_args
        self.q = exp.law.Q.kernel_args()
        x0 = exp.x0 + exp.noise.draw("reset", "reset", 0, (nx,))     # 0.0: noise-free
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        self.tracked = np.asarray(exp.tracked, dtype=np.int64)
        sat = engine.sat
        if fused and max(nx, nu, len(self.tracked)) <= REGISTER_STATE:   # in registers
            x0, sat, self.tracked = (tuple(v.tolist()) for v in (x0, sat, self.tracked))
        self.sim = (engine.method, engine.interpolation == "linear", x0, engine.h,
                    engine.substeps, sat, engine.ref, np.ascontiguousarray(exp.disturbance(0)),
                    plant.p_true, plant.p_model, engine.gains, engine.gear)
        self.sat = np.ascontiguousarray(exp.law.saturation, dtype=np.float64)
        self.widths = {"u": nu, "u_fb": nu, "y": ny, "e": ny, "x": nx}
        # zeros: a fused trial leaves u_fb (3) as it is, zero
        self.work = tuple(tuple(np.zeros((n1, w)) for w in (nx, nx, nu, nu, ny, ny, ny, npos,
                                                           npos, npos))
                          for _ in range(2))
        self.per_iteration = n1 * sum(self.widths.values()) * 8     # bytes, if stored
        from .metrics import metric_names

        self.names = metric_names(exp.channels, exp.tracked)
        self.root = np.sqrt(n1)

    def blocks(self, first: int, drive: np.ndarray, iterations: int, stop, storage):
        """Blocks from iteration ``first`` with its drive (updated in place), while the
        iterations are plain: yields (:class:`Block`, seconds) and returns (outcome, the
        next iteration): DONE or STOPPED (at the last row), or HANDOVER (the next iteration
        is the per-iteration path's)."""
        from ..interrupts import Terminated, deferred_signals

        bounds = np.array([np.inf if stop.divergence is None else stop.divergence,
                           -np.inf if stop.tolerance is None else stop.tolerance, self.root])
        # a block holds what it stores: at most MAX_BLOCK_BYTES of it (one iteration at least)
        cap = max(1, MAX_BLOCK_BYTES // self.per_iteration) if storage.keeps_any() else MAX_BLOCK
        size, i = min(4, cap), first
        while i <= iterations:
            count = min(size, iterations - i + 1)
            keep = storage.keep_mask(i, count)
            stored = tuple(np.zeros((int(keep.sum()), drive.shape[0], w))
                           for w in self.widths.values())
            rows = np.empty((count, len(self.names)))
            pending = None
            t0 = time.perf_counter()
            try:
                with deferred_signals():   # a signal waits for the block, then ends the run
                    outcome, done, _ = call(self.kernel, i, count, iterations, drive,
                                            self.sim, self.meas, self.law, self.q,
                                            self.sat,
                                            self.tracked, bounds, keep, rows, stored,
                                            self.work)
            except (KeyboardInterrupt, Terminated) as exc:     # raised once it returned
                pending = exc
            elapsed = time.perf_counter() - t0
            if done:
                yield self._block(i, rows[:done], keep[:done], stored, done), elapsed
            if pending is not None:
                raise pending
            i += done
            if outcome != DONE or i > iterations:
                return outcome, i
            if elapsed < BLOCK_SECONDS / 2 and 2 * size <= min(MAX_BLOCK, cap):
                size *= 2
            elif elapsed > 2 * BLOCK_SECONDS and size > 1:
                size //= 2
        return DONE, i

    def _block(self, first, rows, keep, stored, done) -> Block:
        names = list(self.widths)
        kept = (first + np.flatnonzero(keep[:done])).tolist()
        stored_list = [(j, {name: stored[c][n] for c, name in enumerate(names)})  # fresh
                       for n, j in enumerate(kept)]
        b = done - 1
        if keep[b]:
            last = stored_list[-1][1]
        else:
            xs, _, ufs, ufbs, y, e = self.work[b % 2][:6]
            last = {"u": ufs.copy(), "u_fb": ufbs.copy(), "y": y.copy(), "e": e.copy(),
                    "x": xs.copy()}
        return Block(first, self.names, rows, stored_list, last)


@njit(cache=True, error_model="numpy")
def measure_linear_args(x, xdot, u, ufb, a, y, e, edot, ep, ep_dot, ep_ddot):
    """:func:`~.engine.measure_linear` in the block's form (its arguments as one tuple)."""
    measure_linear(x, xdot, u, ufb, *a, y, e, edot)


@njit(cache=True, error_model="numpy")
def measure_exact_args(x, xdot, u, ufb, a, y, e, edot, ep, ep_dot, ep_ddot):
    """:func:`~.engine.measure_exact` in the block's form (its arguments as one tuple)."""
    measure_exact(x, xdot, *a, y, e, edot, ep, ep_dot, ep_ddot)


def plan(exp, law) -> Plan | None:
    """A :class:`Plan` when this experiment's loop can run in compiled blocks, else None:
    a simulated plant without noise, a compiled measurement, a law with a compiled update
    (``Law.compiled_update``) and no probe experiments."""
    if not ENABLED or getattr(exp, "engine", None) is None or exp.machine is not None or \
            law.probes:
        return None
    noise = exp.noise.spec
    if any(getattr(noise, s).active for s in ("disturbance", "output", "reset")):
        return None
    if not (exp.measure.compiled or exp.measure.linear):
        return None
    compiled = law.own_kernel()
    if compiled is None or law.drive_width != exp.plant.nu or \
            (law.Q.active and law.Q.compiled is None):     # Gustafsson's ends: scipy's
        return None
    return Plan(exp, *compiled)


__all__ = ["Block", "Plan", "plan", "run_block"]
