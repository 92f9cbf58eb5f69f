"""The learning filter Q: any linear filter, applied along the trial, causal or zero-phase.

Any law takes one (``law.filter``): the next drive is u_{k+1} = Q[ update(u_k, e_k) ], the
Q-filtered form of Bristow, Tharayil & Alleyne 2006, eq. (9), so Q-filtered and inverse-model
ILC are the P-type step and the inverse step with a filter, and a filter can be put on any
other law as well. The design is one of:

* ``cutoff`` (and ``order``): a Butterworth low-pass, cut-off in Hz (today's default);
* ``s: {num, den}``: a continuous transfer function in s, sampled at the trial's h by
  ``sampling: zoh`` (the zero-order hold, as ``c2d`` does by default) or ``tustin``;
* ``b`` and ``a``: a discrete transfer function in z^-1 (scipy's convention, b0 + b1 z^-1 + ...);
* ``sos``: second-order sections, rows [b0, b1, b2, a0, a1, a2] (scipy's);
* ``fir``: the taps of an FIR filter.

A discrete design (``b``/``a``, ``sos``, ``fir``) may name the sample interval it was made for,
``h``; it must then be the trial's. Every design is converted to second-order sections and
applied as such: a high-order filter at a low cut-off in (b, a) form turns round-off into
visible error (order 8 at 0.04 of Nyquist: a 1e-15 change of the plant became a 1.2e-6
change of the error; in sections 4e-13). Gustafsson's method alone works on (b, a).

How it is applied along the trial (the conventions of the tools people compare with):

* ``phase: causal``: one forward pass, magnitude |Q|, with Q's phase lag. Its initial state is
  Q's steady state for the first sample (a constant passes unchanged), or zero with
  ``ends: none``.
* ``phase: zero`` (default): two passes, magnitude |Q|^2 and no phase. ``convention``:
  ``forward_backward`` (scipy's ``filtfilt``, the default) or ``backward_forward`` (the
  backward pass first, as IterativeLearningControl2.jl's ``lsim_zerophase``). ``ends``:

  - ``odd`` (scipy's default), ``even``, ``constant``: the trial extended at both ends by
    3 max(len a, len b) samples (odd reflection, even reflection, the end sample repeated),
    each pass started at its first sample's steady state; the trial must be longer;
  - ``none``: no extension, each pass started from zero (IterativeLearningControl2.jl's
    convention): the ends are pulled towards zero;
  - ``gust``: Gustafsson's initial conditions (the two passes' states chosen so that
    forward-backward and backward-forward agree), no extension.

Q runs compiled (:func:`apply_sos`, scipy's ``sosfilt`` on numpy's ``pad`` in their
operations and order, bit for bit: tested), so that the iterations of a filtered law can run
in compiled blocks; Gustafsson's ends use scipy's ``filtfilt`` itself.

Which suits what: a signal that is not zero at the trial's ends (a learned input holding a
load, a ramp) wants ``even`` or ``constant``, or ``gust``; ``odd`` continues the slope and
can extrapolate wildly for a low cut-off (on ``configs/learning_transient_q.yaml`` the
floor is 0.16 with ``odd`` and 0.034 with ``even``); ``none`` suits signals that start and
end at zero, and reproduces IterativeLearningControl2.jl; for a first-order design on a
learned input that does not end at zero it can diverge where ``none``'s zero start is
wrong (the measured example is in docs/laws.md).
"""

from __future__ import annotations

import numpy as np

from ..errors import Invalid
from ..jit import njit
from ..spec.model import FilterSpec

# how apply_sos extends the trial (ends: odd, even, constant; none and gust: not at all)
ENDS = {"odd": 0, "even": 1, "constant": 2, "none": 3}


@njit(cache=True, error_model="numpy")
def _sos_pass(sos, zi, x, steady, out):
    """scipy.signal.sosfilt along axis 0, column by column, in its operations and their
    order (direct form II transposed), from rest or from the steady state of x[0]."""
    z = np.empty((sos.shape[0], 2))
    for c in range(x.shape[1]):
        for s in range(sos.shape[0]):
            z[s, 0] = zi[s, 0] * x[0, c] if steady else 0.0
            z[s, 1] = zi[s, 1] * x[0, c] if steady else 0.0
        for n in range(x.shape[0]):
            x_cur = x[n, c]
            for s in range(sos.shape[0]):
                x_new = sos[s, 0] * x_cur + z[s, 0]
                z[s, 0] = sos[s, 1] * x_cur - sos[s, 4] * x_new + z[s, 1]
                z[s, 1] = sos[s, 2] * x_cur - sos[s, 5] * x_new
                x_cur = x_new
            out[n, c] = x_cur


@njit(cache=True, error_model="numpy")
def apply_sos(x, sos, zi, zero_phase, ends, pad, backward_first, out):
    """Q applied to x (n, columns) into out: one causal pass, or two passes (zero phase) on
    the trial extended by ``pad`` samples at each end (numpy.pad's odd or even reflection,
    or the end sample: ``ENDS``), each pass from its first sample's steady state (from rest
    with ends: none), as scipy's sosfilt and numpy's pad compute them."""
    n, cols = x.shape
    steady = ends != 3
    if not zero_phase:
        _sos_pass(sos, zi, x, steady, out)
        return
    p = pad if ends != 3 else 0
    ext = np.empty((n + 2 * p, cols))
    for c in range(cols):
        for k in range(n):
            ext[p + k, c] = x[k, c]
        for j in range(p):            # ext[p - 1 - j] mirrors x[j + 1], the right side x[n - 2 - j]
            if ends == 0:
                ext[p - 1 - j, c] = 2 * x[0, c] - x[j + 1, c]
                ext[p + n + j, c] = 2 * x[n - 1, c] - x[n - 2 - j, c]
            elif ends == 1:
                ext[p - 1 - j, c] = x[j + 1, c]
                ext[p + n + j, c] = x[n - 2 - j, c]
            else:
                ext[p - 1 - j, c] = x[0, c]
                ext[p + n + j, c] = x[n - 1, c]
    first = np.empty_like(ext)
    second = np.empty_like(ext)
    if backward_first:
        _sos_pass(sos, zi, ext[::-1], steady, first)
        _sos_pass(sos, zi, first[::-1], steady, second)
        for k in range(n):
            for c in range(cols):
                out[k, c] = second[p + k, c]
    else:
        _sos_pass(sos, zi, ext, steady, first)
        _sos_pass(sos, zi, first[::-1], steady, second)
        m = n + 2 * p
        for k in range(n):
            for c in range(cols):
                out[k, c] = second[m - 1 - p - k, c]


def _sections(spec: FilterSpec, h: float, where) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sos, b, a) of the design at the trial's sample interval h, checked."""
    def bad(field, msg):
        return Invalid.at((*where, field), msg)

    design = spec.design
    if spec.h is not None and not np.isclose(spec.h, h, rtol=1e-9, atol=0):
        raise bad("h", f"the filter was designed for h = {spec.h:g} s; the trial's sample "
                       f"interval is {h:g} s (a discrete filter's frequencies scale with h)")
    field = {"cutoff": "cutoff", "s": "s", "sos": "sos", "fir": "fir"}.get(design, "a")
    try:
        with np.errstate(all="ignore"):
            sos, b, a = _DESIGNS[design](spec, h, bad)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise bad(field, f"the filter cannot be designed at h = {h:g} s: {exc}") from None
    if not (np.all(np.isfinite(sos)) and np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
        raise bad(design, "the filter's coefficients are not finite once normalised (a[0] = 1):"
                          " coefficients of very different scales? scale them together")
    poles = np.concatenate([np.roots(row[3:]) for row in sos])
    if poles.size and np.max(np.abs(poles)) >= 1:
        hint = " (the cut-off is too low for h: its poles round to the unit circle)" \
            if design == "cutoff" else ""
        raise bad(field, f"the filter is unstable at h = {h:g} s: a pole at |z| = "
                         f"{np.max(np.abs(poles)):.6g} >= 1{hint}")
    return sos, np.atleast_1d(b), np.atleast_1d(a)


def _negligible(c: np.ndarray) -> bool:
    """No coefficient one can use: all zero, or subnormal (below the smallest normal float:
    1/c overflows, c carries no precision)."""
    return not np.any(np.abs(c) >= np.finfo(float).tiny)


def _butterworth(spec, h, bad):
    from scipy import signal

    nyquist = 0.5 / h
    if not spec.cutoff < nyquist:
        raise bad("cutoff", f"cutoff {spec.cutoff:g} Hz must be below the Nyquist frequency "
                            f"{nyquist:g} Hz (h = {h:g} s)")
    b, a = signal.butter(spec.order, spec.cutoff, fs=1.0 / h)
    return signal.butter(spec.order, spec.cutoff, fs=1.0 / h, output="sos"), b, a


def _continuous(spec, h, bad):
    """Q(s) sampled by ZOH or Tustin (scipy's cont2discrete, as control's c2d)."""
    from scipy import signal

    num = np.trim_zeros(np.asarray(spec.s.num, float), "f")
    den = np.trim_zeros(np.asarray(spec.s.den, float), "f")
    if den.size == 0 or num.size == 0 or _negligible(num):
        raise bad("s", "the numerator and the denominator must not be zero (Q = 0 learns "
                       "nothing)")
    if _negligible(den[:1]):
        raise bad("s", f"the denominator's leading coefficient {den[0]:g} is subnormal: too "
                       f"small to divide by; scale num and den together")
    if num.size > den.size:
        raise bad("s", f"Q(s) is improper (numerator degree {num.size - 1} > denominator "
                       f"degree {den.size - 1}): it cannot be sampled")
    if den.size > 1 and np.any(np.roots(den).real >= 0):
        raise bad("s", "Q(s) has a pole with Re(s) >= 0: a learning filter must be stable")
    method = {"zoh": "zoh", "tustin": "bilinear"}[spec.sampling]
    bd, a, _ = signal.cont2discrete((num, den), h, method=method)
    b = np.atleast_1d(np.squeeze(bd))
    b = np.concatenate([np.zeros(len(a) - len(b)), b]) if len(b) < len(a) else b
    return _tf2sos(b, a), b, a


def _sections_given(spec, h, bad):
    from scipy import signal

    sos = np.asarray(spec.sos, float)
    if sos.ndim != 2 or sos.shape[1] != 6 or len(sos) == 0:
        raise bad("sos", f"second-order sections are rows of 6 numbers [b0, b1, b2, a0, a1, a2];"
                         f" got shape {sos.shape}")
    small = [i for i, a0 in enumerate(sos[:, 3]) if _negligible(a0)]
    if small:
        raise bad("sos", f"a section's a0 must be non-zero (and not subnormal: too small to "
                         f"divide by); section {small[0]} has a0 = {sos[small[0], 3]:g}")
    if _negligible(sos[:, :3]):
        raise bad("sos", "the numerators are zero: Q = 0 learns nothing")
    return (sos, *signal.sos2tf(sos))


def _discrete(spec, h, bad):
    fir = spec.design == "fir"
    b = np.asarray(spec.fir if fir else spec.b, float)
    a = np.asarray([1.0] if fir or spec.a is None else spec.a, float)
    if b.size == 0 or _negligible(b):
        raise bad("fir" if fir else "b", "the numerator is empty or zero: Q = 0 learns nothing")
    if a.size == 0 or _negligible(a[:1]):
        raise bad("a", f"a[0] must be non-zero and not subnormal (too small to divide by); "
                       f"got {a[0] if a.size else 'an empty list'}: scale b and a together "
                       f"(a[0] = 1 is usual)")
    return _tf2sos(b, a), b, a


_DESIGNS = {"cutoff": _butterworth, "s": _continuous, "sos": _sections_given, "b": _discrete,
            "fir": _discrete}


def _tf2sos(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Second-order sections of b/a in z^-1, delays kept: scipy's ``tf2sos`` drops the
    leading zeros of b (a ZOH-sampled filter's one-sample delay, b = [0, 1 - p]), so they are
    taken off first and put back as delay sections (IterativeLearningControl2.jl's Q keeps
    its delay; the backward pass undoes it)."""
    import warnings

    from scipy import signal

    scale = np.max(np.abs(b))
    lead = int(np.argmax(np.abs(b) > 1e-13 * scale))          # leading (near-)zeros: delays
    core = b[lead:]
    n = max(len(core), len(a))
    core, den = np.pad(core, (0, n - len(core))), np.pad(a, (0, n - len(a)))
    if n == 1:
        sos = np.array([[core[0] / den[0], 0, 0, 1.0, 0, 0]])
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", signal.BadCoefficients)
            sos = signal.tf2sos(core, den)
    delays = [[0, 0, 1, 1, 0, 0]] * (lead // 2) + [[0, 1, 0, 1, 0, 0]] * (lead % 2)
    return np.vstack([sos, *delays]) if delays else sos


class LearningFilter:
    """Q as an operator on trial signals (N+1, n) and as a frequency response; the identity
    when no filter is given."""

    def __init__(self, spec: FilterSpec | None, h: float, samples: int, where=("filter",)):
        self.spec, self.h = spec, h
        if spec is None:
            return
        from scipy import signal

        self.sos, self.b, self.a = _sections(spec, h, where)
        self.padlen = 3 * max(len(self.a), len(self.b))
        padded = spec.ends in ("odd", "even", "constant")
        if padded and spec.phase == "zero" and samples <= self.padlen:
            raise Invalid.at((*where, "ends"), f"zero-phase filtering with ends: {spec.ends} "
                             f"extends the trial by {self.padlen} samples and needs more than "
                             f"that; the trial has {samples} (use ends: none or gust)")
        self.zi = signal.sosfilt_zi(self.sos)           # (sections, 2), for a unit step

    @property
    def active(self) -> bool:
        return self.spec is not None

    @property
    def compiled(self) -> tuple | None:
        """The arguments of :func:`apply_sos` after x (Gustafsson's ends: None, scipy's
        filtfilt)."""
        spec = self.spec
        if spec is None or spec.ends == "gust":
            return None
        return (np.ascontiguousarray(self.sos, dtype=np.float64),
                np.ascontiguousarray(self.zi, dtype=np.float64), spec.phase == "zero",
                ENDS[spec.ends], int(self.padlen), spec.convention == "backward_forward")

    def kernel_args(self) -> tuple:
        """(active, :attr:`compiled`) as a compiled loop takes Q; inactive, arguments of
        the right types that are never used."""
        args = self.compiled
        return (args is not None, args or (np.zeros((1, 6)), np.zeros((1, 2)), False, 3, 0,
                                           False))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.spec is None:
            return x
        args = self.compiled
        if args is None:            # Gustafsson's ends: scipy's filtfilt on (b, a)
            from scipy import signal

            if self.spec.convention == "backward_forward":   # the same on the reversed trial
                return signal.filtfilt(self.b, self.a, x[::-1], axis=0, method="gust")[::-1]
            return signal.filtfilt(self.b, self.a, x, axis=0, method="gust")
        from ..jit import call

        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty_like(x)
        call(apply_sos, x.reshape(len(x), -1), *args, out.reshape(len(x), -1))
        return out

    def response(self, w: np.ndarray) -> np.ndarray:
        """Q(e^{j w h}) at angular frequencies w [rad/s]: Q (causal) or |Q|^2 (zero)."""
        if self.spec is None:
            return np.ones_like(w, dtype=complex)
        from scipy import signal

        _, H = signal.sosfreqz(self.sos, worN=np.asarray(w) * self.h)
        return np.abs(H) ** 2 + 0j if self.spec.phase == "zero" else H


__all__ = ["FilterSpec", "LearningFilter"]
