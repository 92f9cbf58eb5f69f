"""The compiled closed-loop trial kernel: one numba loop over the trial grid.

Per integration step of length hs = h / substeps the kernel evaluates, at each RK4 stage,

    u = sat(ff(drive, t, x)) + fb(x, r(t))              (feed-forward + on-line feedback)
    x' = f(t, x, u; p_true) + eta_k                       (plant + disturbance, Wang (36))

The law's drive is given at the samples; its input stage ``ff`` interpolates it inside the
kernel (``hold``: u(k) over [t_k, t_k+1) up to its left limit at t_k+1, Wang 2000 (41);
``linear``: straight lines) and, for a law with an on-line part, adds it.
The reference is tabulated once per experiment at the three stage times t, t + hs/2 and
t + hs of every step, as an array (steps, 3, 3 npos); the disturbance is held over each
sample. ``cache=True`` keeps the machine code between runs, one specialisation per
(plant, feedback, input stage); it is loaded on the first trial, so building an experiment
(validation, sweep planning) never pays for it.

Methods: 0 = classic RK4, 1 = forward Euler, 2 = discrete map (the plant's rhs returns x_{k+1}).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba.extending
import numpy as np

from ..jit import borrowed, call, keep_alive, kernel, njit, specialise, with_item
from ..memo import Memo

METHODS = {"rk4": 0, "euler": 1, "map": 2}
BLOWUP = 1e100  # a state this large means the trial has diverged (keeps inf/nan out of files)


@kernel
def _bad(x):
    for v in x:
        if not (abs(v) < BLOWUP):  # also true for nan
            return True
    return False


@kernel
def _state_array(x):
    return x


@kernel
def _state_2(x):
    return (x[0], x[1])


@kernel
def _state_4(x):
    return (x[0], x[1], x[2], x[3])


# The stage state as the input stage, the feedback and the plant see it: a tuple for the
# states of the one- and two-joint arms. numba keeps a tuple in registers, so cos q2 and
# sin q2 of A(q) and h(q, q') are computed once a stage for the feedback and the plant
# (from the array, LLVM reloads q2 after the stores in between and calls sincos again):
# 6 % less time per Delchev trial, measured. Other states, and plugins, whose functions may
# use array methods, get the array.
STATE_VIEWS = {2: _state_2, 4: _state_4}

# Bound per (plant, feedback, input stage) by ilcbench.jit.specialise: the template's globals.
rhs = fb = ff = inertia = bias = state = None
# The state's and the input's sizes, where the state view already fixes the size (0: read
# from the arrays): constants, so the loops over them unroll and the state, its stages and
# the inputs stay in registers (a Delchev trial 25 % faster, measured; other sizes stay
# general, so that every size of a linear plant does not compile a kernel of its own).
NX = NU = 0


def simulate(method, linear, x0, h, substeps, drive, sat, ref, dist, pt, pm, gains,  # noqa: C901
             gear, xs, xdots, ufs, ufbs):
    """Run one trial; fill xs, xdots, ufs, ufbs at the N+1 samples; return samples completed.

    A template: ``rhs``, ``fb``, ``ff``, ``inertia``, ``bias`` and ``state`` are globals bound by
    :func:`ilcbench.jit.specialise` (see there why not arguments).

    The stage evaluation is written once, inside the loop over RK4 stages, rather than as a
    helper function: passing ~20 arrays to a helper costs numba an atomic reference-count
    pair per array and call, which measured 3x the arithmetic of the 2-link arm.
    """
    n_samples = xs.shape[0]
    steps = (n_samples - 1) * substeps
    nx = NX if NX else x0.shape[0]
    nu = NU if NU else ufs.shape[1]
    hs = h / substeps
    # the state and the stage's buffers (A, hb, ab: scratch for A(q), h(q, qd) and the
    # computed-torque accelerations), used through views numba does not reference-count
    held = (x0.copy(), np.empty(nx), np.empty((4, nx)), np.empty(nx), np.empty((nu, nu)),
            np.empty(nu), np.empty(nu), np.empty(nu), np.empty(nu), np.empty(nu))
    x, xt, K, kout, A, hb, ab, uf, ufb, u = borrowed(held)
    for m in range(steps + 1):
        last = m == steps          # one more stage-0 evaluation records the sample t = T
        mm = steps - 1 if last else m
        k = mm // substeps
        t = m * hs
        n_stages = 1 if (last or method != 0) else 4
        for st in range(n_stages):
            if st == 0:
                slot = 2 if last else 0   # at t = T the inputs are left limits
                tt = t
                for i in range(nx):
                    xt[i] = x[i]
            elif st == 3:
                slot = 2
                tt = t + hs
                for i in range(nx):
                    xt[i] = x[i] + hs * K[2, i]
            else:
                slot = 1
                tt = t + 0.5 * hs
                for i in range(nx):
                    xt[i] = x[i] + 0.5 * hs * K[st - 1, i]
            # ---- u = sat(ff(drive)) + fb(x, r);  x' = f(t, x, u) + eta ----
            frac = ((mm % substeps) + 0.5 * slot) / substeps if linear else 0.0
            xv = state(xt)
            ff(xv, drive, k, frac, pm, inertia, uf)
            for j in range(nu):
                if uf[j] > sat[j]:
                    uf[j] = sat[j]
                elif uf[j] < -sat[j]:
                    uf[j] = -sat[j]
            fb(xv, ref, mm, slot, pm, gains, gear, inertia, bias, A, hb, ab, ufb)
            for j in range(nu):
                u[j] = uf[j] + ufb[j]
            rhs(tt, xv, u, pt, inertia, bias, A, hb, kout)
            kv = state(kout)     # read back as scalars: a vector load of the values just
            for i in range(nx):  # stored one by one stalls (store forwarding; 10 %, perf)
                K[st, i] = kv[i] + dist[k, i]
            if st == 0 and (last or m % substeps == 0):
                ks = n_samples - 1 if last else m // substeps
                for i in range(nx):
                    xs[ks, i] = x[i]
                    if method == 2:  # discrete map: the difference quotient stands for x'
                        xdots[ks, i] = np.nan if last else (K[0, i] - x[i]) / hs
                    else:
                        xdots[ks, i] = K[0, i]
                for j in range(nu):
                    ufs[ks, j] = uf[j]
                    ufbs[ks, j] = ufb[j]
        if last:
            break
        if method == 2:
            for i in range(nx):
                x[i] = K[0, i]
        elif method == 1:
            for i in range(nx):
                x[i] += hs * K[0, i]
        else:
            for i in range(nx):
                x[i] += hs / 6.0 * (K[0, i] + 2.0 * K[1, i] + 2.0 * K[2, i] + K[3, i])
        if _bad(x):
            return k + 1
    keep_alive(held)
    return n_samples


def stage_times(n: int, h: float, substeps: int) -> np.ndarray:
    """Times (steps, 3) of the three RK4 stage slots of every integration step."""
    hs = h / substeps
    start = np.arange(n * substeps) * hs
    return np.stack([start, start + 0.5 * hs, start + hs], axis=1)


@dataclass
class TrialData:
    """What one trial recorded at the samples."""

    x: np.ndarray       # (N+1, nx) state
    xdot: np.ndarray    # (N+1, nx) state derivative (with the applied input)
    u: np.ndarray       # (N+1, nu) feed-forward actually applied (after saturation)
    u_fb: np.ndarray    # (N+1, nu) on-line feedback
    completed: int      # samples completed; < N+1 if the state blew up

    @property
    def ok(self) -> bool:
        return self.completed == self.x.shape[0]


def stats_start(tracked, out):
    """The zeros :func:`stats_sample` gathers into: ``out`` zeroed, or for ``tracked`` a
    tuple (its length known to the compiler) a tuple of as many zeros as ``out`` holds."""
    if isinstance(tracked, tuple):
        return (0.0,) * (2 + 2 * len(tracked))
    out[:] = 0.0
    return out


@numba.extending.overload(stats_start, inline="always")
def _stats_start(tracked, out):
    if isinstance(tracked, numba.types.UniTuple):
        zeros = (0.0,) * (2 + 2 * tracked.count)
        return lambda tracked, out: zeros
    def zeroed(tracked, out):
        out[:] = 0.0
        return out
    return zeroed


@kernel
def _peak(m, v):
    """max(m, v), a nan v kept (a metric that is nan says so)."""
    return v if v > m or v != v else m


@kernel
def stats_sample(e, k, tracked, out):
    """Sample k's share of :func:`error_stats`, gathered into ``out`` (zeros first) and
    returned: an array, or a tuple that a trial kernel keeps in registers while it runs
    (:func:`~ilcbench.plants.linear.map_trial_measured`). Written without branches around
    ``with_item``: for an array, numba then keeps no reference-count traffic in the loop
    (with them, 20x slower: 390 us for 6284 samples of 2 channels, measured)."""
    nt = len(tracked)
    sq = 0.0
    for n in range(nt):
        v = e[k, tracked[n]]
        sq += v * v
        out = with_item(out, 2 + n, _peak(out[2 + n], abs(v)))
        out = with_item(out, 2 + nt + n, out[2 + nt + n] + v * v)
    out = with_item(out, 0, _peak(out[0], sq))
    return with_item(out, 1, out[1] + sq)


@kernel
def stats_end(acc, samples, out):
    """:func:`error_stats` after its last sample: what :func:`stats_sample` gathered in
    ``acc`` (``out`` itself, or a tuple) into ``out``, and the square roots."""
    for c in range(out.shape[0]):
        out[c] = acc[c]
    nt = (out.shape[0] - 2) // 2
    rows = max(1, samples)
    out[0] = np.sqrt(out[0])
    out[1] = np.sqrt(out[1] / rows)
    for n in range(nt):
        out[2 + nt + n] = np.sqrt(out[2 + nt + n] / rows)


@njit(cache=True, error_model="numpy")
def error_stats(e, tracked, out):
    """One pass over e for every metric of a trial (six numpy passes cost 8x more): out =
    [max_t |e_T(t)|, rms_t |e_T(t)|, max_t |e_j(t)| for j in T, rms_t e_j for j in T].
    ``tracked``: an array, or a tuple (the metrics then gathered in registers)."""
    acc = stats_start(tracked, out)
    for k in range(e.shape[0]):
        acc = stats_sample(e, k, tracked, acc)
    stats_end(acc, e.shape[0], out)


@njit(cache=True, error_model="numpy")
def measure_exact(x, xdot, gear, index, order, yd, yd_dot, pd, vd, ad, y, e, edot, ep, ep_dot,
                  ep_ddot):
    """The noise-free measurement of a mechanical trial in one pass (see
    :class:`~ilcbench.simulation.measurement.MeasurementModel`): position signals p = q/gear,
    p', p'' from the state and its derivative; outputs y by the plant's layout (position or
    rate of a joint); e = y_d - y, e' = y_d' - y', and the position-signal errors."""
    n = gear.shape[0]
    for k in range(x.shape[0]):
        for i in range(n):
            ep[k, i] = pd[k, i] - x[k, i] / gear[i]
            ep_dot[k, i] = vd[k, i] - x[k, n + i] / gear[i]
            ep_ddot[k, i] = ad[k, i] - xdot[k, n + i] / gear[i]
        for c in range(index.shape[0]):
            i = index[c]
            if order[c] == 0:
                value, rate = x[k, i] / gear[i], x[k, n + i] / gear[i]
            else:
                value, rate = x[k, n + i] / gear[i], xdot[k, n + i] / gear[i]
            y[k, c] = value
            e[k, c] = yd[k, c] - value
            edot[k, c] = yd_dot[k, c] - rate


RATE_EXACT, RATE_DIFFERENCE, RATE_NONE = 0, 1, 2     # how measure_linear takes y'


@kernel
def measure_linear_sample(k, x, u, ufb, C, D, yd, y, e):
    """Sample k of :func:`measure_linear` from that sample's state, input and feedback
    (array rows, or tuples in registers): y = C x + D (u + u_fb), e = y_d - y."""
    for c in range(y.shape[1]):
        acc = 0.0
        for i in range(len(x)):
            acc += C[c, i] * x[i]
        feed = 0.0
        for j in range(len(u)):
            feed += D[c, j] * (u[j] + ufb[j])
        y[k, c] = acc + feed
        e[k, c] = yd[k, c] - y[k, c]


@kernel
def measure_linear_rate(xdot, C, yd_dot, h, rate, y, edot):
    """e' = y_d' - y' once y is measured (see :func:`measure_linear`)."""
    n1, ny = y.shape
    if rate == RATE_NONE:
        return
    for k in range(n1):
        for c in range(ny):
            if rate == RATE_EXACT:
                slope = 0.0
                for i in range(xdot.shape[1]):
                    slope += C[c, i] * xdot[k, i]
            elif k == 0:
                slope = (y[1, c] - y[0, c]) / h
            elif k == n1 - 1:
                slope = (y[k, c] - y[k - 1, c]) / h
            else:
                slope = (y[k + 1, c] - y[k - 1, c]) / (2.0 * h)
            edot[k, c] = yd_dot[k, c] - slope


@njit(cache=True, error_model="numpy")
def measure_linear(x, xdot, u, ufb, C, D, yd, yd_dot, h, rate, y, e, edot):
    """The noise-free measurement of a linear plant in one pass: y = C x + D (u + u_fb),
    e = y_d - y, and e' = y_d' - y' with y' = C x' (``rate`` RATE_EXACT: a continuous
    plant) or numpy.gradient's differences of y (RATE_DIFFERENCE: second order inside,
    first order at the ends); RATE_NONE leaves e' alone (a law that never reads it)."""
    for k in range(y.shape[0]):
        measure_linear_sample(k, x[k], u[k], ufb[k], C, D, yd, y, e)
    measure_linear_rate(xdot, C, yd_dot, h, rate, y, edot)


_REF_TABLES = Memo(8, 256 << 20)    # reference tables by (reference, grid): Engine.ref
REF_CHUNK = 1 << 13         # stage times tabulated at a time (Engine._tabulate)


def _is(function, name: str) -> bool:
    """Whether a compiled function is ilcbench's ``name`` (module.function), by its name:
    the engine does not import the components it runs."""
    py = getattr(function, "py_func", function)
    return f"{py.__module__}.{py.__qualname__}" == f"ilcbench.{name}"


class Engine:
    """Binds a plant, a feedback controller and a law's input stage to the compiled kernel
    for one trial grid."""

    def __init__(self, plant, feedback, reference, grid, method: str, substeps: int,
                 interpolation: str, saturation: np.ndarray, input_stage):
        self.plant = plant
        self.feedback = feedback
        self.input_stage = input_stage
        self.N = grid.n
        self.h = grid.dt
        self.substeps = substeps
        self.method = METHODS["map"] if plant.time == "discrete" else METHODS[method]
        self.interpolation = interpolation
        self.sat = np.ascontiguousarray(saturation, dtype=np.float64)
        self.gains = np.ascontiguousarray(feedback.gains(), dtype=np.float64)
        self.gear = np.ascontiguousarray(plant.gear(plant.p_model), dtype=np.float64)
        self.reference = reference
        self._ref = None   # tabulated on the first trial: validation never pays for it
        self._kernel = None

    @property
    def kernel(self):
        """The compiled trial (loaded from numba's cache, or compiled, on first use)."""
        fast = getattr(self.plant, "map_trial", None)   # a linear plant's discrete map
        if self._kernel is None and fast is not None and self.method == METHODS["map"] and \
                self.substeps == 1 and \
                _is(self.plant.rhs, "plants.linear.linear_rhs") and \
                _is(self.feedback.kernel, "feedback.fb_none") and \
                _is(self.input_stage, "laws.base.feedforward"):
            self._kernel = fast
        if self._kernel is None:
            # a plugin's dynamics may write into its state: an array, never a tuple view
            plugin = ":" in self.plant.kind or ":" in getattr(self.feedback, "kind", "")
            view = _state_array if plugin else STATE_VIEWS.get(self.plant.nx, _state_array)
            sizes = {} if view is _state_array else {"NX": self.plant.nx, "NU": self.plant.nu}
            self._kernel = specialise(
                simulate, rhs=self.plant.rhs, fb=self.feedback.kernel,
                ff=self.input_stage, inertia=self.plant.inertia, bias=self.plant.bias,
                state=view, **sizes)
        return self._kernel

    @property
    def ref(self) -> np.ndarray:
        """(p_d, p_d', p_d'') at every stage time, (steps, 3, 3 npos); the same every trial,
        and for every run of a sweep on the same reference and grid (memoised per process;
        not for a plugin, whose code may change between calls, nor a file, which may be
        rewritten)."""
        if self._ref is None:
            key = self.reference.memo_key("stages", self.N, self.h, self.substeps)
            self._ref = _REF_TABLES.get(key) if key else None
            if self._ref is None:
                self._ref = self._tabulate()
                if key:
                    _REF_TABLES[key] = self._ref
        return self._ref

    def _tabulate(self) -> np.ndarray:
        """The reference at the stage times, REF_CHUNK times at a time, into the table:
        for 10^6 samples 0.16 s instead of 0.58 s evaluated whole, in full-size temporaries
        (an expression, measured)."""
        ts = stage_times(self.N, self.h, self.substeps).ravel()
        n = self.reference.npos
        table = np.empty((ts.size, 3 * n))
        for start in range(0, ts.size, REF_CHUNK):
            rows = table[start:start + REF_CHUNK]
            rows[:, :n], rows[:, n:2 * n], rows[:, 2 * n:] = \
                self.reference.evaluate(ts[start:start + REF_CHUNK])
        return table.reshape(-1, 3, 3 * n)

    def run(self, drive: np.ndarray, x0: np.ndarray, dist: np.ndarray,
            p: np.ndarray | None = None) -> TrialData:
        """One trial with the law's drive samples (N+1, columns): the feed-forward, plus any
        on-line part. With ``hold`` the last sample (N) is never applied (it starts at T).
        ``p``: simulate another parameter set than the real plant's (the analysis of a
        model)."""
        n1, nx, nu = self.N + 1, self.plant.nx, self.plant.nu
        xs, xdots = np.empty((n1, nx)), np.empty((n1, nx))
        ufs, ufbs = np.empty((n1, nu)), np.empty((n1, nu))
        done = call(self.kernel, self.method, self.interpolation == "linear",
                    np.ascontiguousarray(x0, dtype=np.float64), self.h,
                    self.substeps, np.ascontiguousarray(drive, dtype=np.float64),
                    self.sat, self.ref, np.ascontiguousarray(dist),
                    self.plant.p_true if p is None else p,
                    self.plant.p_model, self.gains, self.gear, xs, xdots, ufs, ufbs)
        for samples in (xs, xdots, ufs, ufbs):   # the kernel wrote the samples it completed
            samples[done:] = np.nan
        return TrialData(xs, xdots, ufs, ufbs, int(done))

    def step(self, t: int, x: np.ndarray, drive: np.ndarray, p: np.ndarray) -> np.ndarray:
        """x_{t+1} from the state x at sample t, noise-free: sample t of the trial alone (the
        reference and drive at t; the plant's own time argument starts at 0, so this is for
        time-invariant dynamics, as every shipped plant's). The linearisation's one-step map."""
        nx, nu, s = self.plant.nx, self.plant.nu, self.substeps
        xs, xdots = np.empty((2, nx)), np.empty((2, nx))
        ufs, ufbs = np.empty((2, nu)), np.empty((2, nu))
        call(self.kernel, self.method, self.interpolation == "linear",
             np.ascontiguousarray(x, dtype=np.float64), self.h, s,
             np.ascontiguousarray(drive[t:t + 2], dtype=np.float64), self.sat,
             np.ascontiguousarray(self.ref[t * s:(t + 1) * s]), np.zeros((1, nx)), p,
             self.plant.p_model, self.gains, self.gear, xs, xdots, ufs, ufbs)
        return xs[1]


__all__ = ["BLOWUP", "Engine", "TrialData", "simulate", "stage_times"]
