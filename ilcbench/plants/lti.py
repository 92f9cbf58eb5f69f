"""Linear plants as control engineers write them: transfer functions or continuous state
space, with a sample interval, discretised as python-control discretises them.

``transfer_function``: ``num`` and ``den`` in s, highest power first; a SISO plant as two lists,
a MIMO one as an ny x nu matrix of lists (element (i, j) from input j to output i).
``state_space``: continuous ``A, B, C, D``. Both are sampled at ``h`` as
``control.sample_system`` samples them (``discretisation: zoh``, the default: the input is
held over each sample, as a DAC does; or ``tustin``/``foh``: scipy.signal's cont2discrete,
which python-control calls) and realised in state space as ``control.ss`` realises them
(scipy.signal's tf2ss); a MIMO transfer
matrix is realised element by element and stacked (a non-minimal realisation: python-control
makes a minimal one only with Slycot, which ilcbench does not need). The result is a discrete
``linear`` plant, so the lifted check and the lifted prediction are exact.

A closed loop: ``controller`` (``num``/``den`` in s, e.g. a PID with a derivative filter
Kp + Ki/s + Kd s/(Tf s + 1), sampled the same way) closes the loop u_plant = C(r - y) + u_ilc
with ``inject: input``, or u_plant = C(r + u_ilc - y) with ``inject: reference``; the
reference r is the desired output y_d, fed to the loop through the plant's known
``exogenous`` input, and the learning law sees the closed loop from u_ilc to y.

``loop: digital`` (the default) samples plant and controller apart and closes the loop at the
samples, as a digital controller does; ``loop: continuous`` closes the continuous loop and
samples it as one system (both u_ilc and r held over each sample; what
IterativeLearningControl2.jl's ``c2d(feedback(P*C), h)`` does, for an analogue controller).
A ``state_space`` plant may carry its own loop: ``Br`` is the reference's path into the
state, x' = A x + B u + Br r (r = y_d), sampled with the rest.

``model_num``/``model_den`` (or ``model_A``... for ``state_space``) give the model the
model-based laws believe (e.g. another load inertia); the simulated plant is ``num``/``den``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..errors import Invalid
from ..spec.model import Positive, field_errors
from .base import PLANTS
from .linear import ChannelNames, Linear, shape_problems

Poly = list[float]


class TransferSpec(ChannelNames):
    num: Poly | list[list[Poly]] = Field(description="numerator(s) in s, highest power first")
    den: Poly | list[list[Poly]] = Field(description="denominator(s) in s")
    model_num: Poly | list[list[Poly]] | None = None
    model_den: Poly | list[list[Poly]] | None = None
    h: Positive = Field(description="sample interval [s] (must equal grid.h)")
    discretisation: Literal["zoh", "tustin", "foh"] = "zoh"
    controller: dict[Literal["num", "den"], Poly] | None = Field(
        None, description="a continuous feedback controller C(s) closing the loop")
    inject: Literal["input", "reference"] = Field(
        "input", description="where the learning signal enters the closed loop")
    loop: Literal["digital", "continuous"] = Field(
        "digital", description="digital: plant and controller sampled apart, the loop closed "
        "at the samples; continuous: the continuous closed loop sampled as one system")

    @model_validator(mode="after")
    def _proper(self):
        problems = []
        for num, den, where in ((self.num, self.den, ""),
                                (self.model_num, self.model_den, "model_")):
            if (num is None) != (den is None):
                problems.append((f"{where}{'den' if den is None else 'num'}",
                                 f"give both {where}num and {where}den"))
            elif num is not None:
                try:
                    _elements(num, den)
                except _Bad as exc:
                    problems.append((where + exc.field, str(exc)))
        if self.controller is not None:
            problems += [(("controller", *loc), message)
                         for loc, message in _controller_problems(self.controller)]
        if self.controller is None and self.inject == "reference":
            problems.append(("inject", "inject: reference puts the learning signal into a "
                                       "closed loop: give a controller, or drop inject"))
        if problems:
            raise field_errors("transfer_function", problems)
        return self


class _Bad(ValueError):
    """A problem of one field of a transfer function (num or den)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def _controller_problems(controller: dict) -> list[tuple[tuple, str]]:
    """What a feedback controller C(s) needs: both polynomials, a non-zero numerator (C = 0
    closes no loop), a denominator with a leading coefficient one can divide by, and no
    more zeros than poles (an improper C cannot be sampled)."""
    missing = [k for k in ("num", "den") if k not in controller]
    if missing:
        return [((), f"a controller needs num and den (C(s) = num/den in s, highest power "
                     f"first); {' and '.join(missing)} missing")]
    out = []
    num = np.trim_zeros(np.asarray(controller["num"], float), "f")
    den = np.trim_zeros(np.asarray(controller["den"], float), "f")
    given = {k: "empty" if not controller[k] else "zero" for k in ("num", "den")}
    if not num.size:
        out.append((("num",), f"C(s)'s numerator is {given['num']}: a zero controller closes "
                              f"no loop (for the open plant drop controller and loop; a "
                              f"proportional controller is num: [Kp], den: [1])"))
    if not den.size:
        out.append((("den",), f"C(s)'s denominator is {given['den']} (a proportional "
                              f"controller is den: [1])"))
    elif abs(den[0]) < np.finfo(float).tiny:
        out.append((("den",), f"the leading coefficient {den[0]:g} is subnormal: too small to "
                              f"divide by; scale num and den together"))
    if num.size and den.size and num.size > den.size:
        out.append((("num",), f"C(s) is improper (numerator degree {num.size - 1} > "
                              f"denominator degree {den.size - 1}): it cannot be sampled; "
                              f"filter a derivative, e.g. Kd s/(Tf s + 1)"))
    return out


class StateSpaceSpec(ChannelNames):
    A: list[list[float]]
    B: list[list[float]]
    C: list[list[float]]
    D: list[list[float]] | float = 0.0
    model_A: list[list[float]] | None = None
    model_B: list[list[float]] | None = None
    model_C: list[list[float]] | None = None
    Br: list[list[float]] | None = Field(
        None, description="the reference's path into the state: x' = A x + B u + Br r, with "
        "r the desired output y_d (a loop closed inside A; nx x ny)")
    h: Positive = Field(description="sample interval [s] (must equal grid.h)")
    discretisation: Literal["zoh", "tustin", "foh"] = "zoh"

    @model_validator(mode="after")
    def _shapes(self):
        problems = shape_problems({k: getattr(self, k) for k in (
            "A", "B", "C", "D", "model_A", "model_B", "model_C", "Br")})
        if problems:
            raise field_errors("state_space", problems)
        return self


def _elements(num, den) -> list[list[tuple[Poly, Poly]]]:
    """The (num, den) pairs as an ny x nu matrix; a SISO pair as 1 x 1."""
    siso = all(isinstance(c, int | float) for c in num)
    if siso:
        if not all(isinstance(c, int | float) for c in den):
            raise _Bad("den", "num is SISO (a list of numbers) but den is not")
        grid = [[(list(num), list(den))]]
    else:
        if len(num) != len(den) or any(len(a) != len(b) for a, b in zip(num, den, strict=False)):
            raise _Bad("den", "num and den must be matrices of the same shape (outputs x "
                            "inputs)")
        if len({len(row) for row in num}) != 1 or not num[0]:
            raise _Bad("num", f"every row of num and den needs the same number of entries (an "
                             f"outputs x inputs matrix); the rows have "
                             f"{[len(row) for row in num]}")
        grid = [[(list(n), list(d)) for n, d in zip(rn, rd, strict=True)]
                for rn, rd in zip(num, den, strict=True)]
    for row in grid:
        for n, d in row:
            if not d or abs(d[0]) < np.finfo(float).tiny:
                raise _Bad("den", "a denominator's leading coefficient must be non-zero "
                           f"(and not subnormal); got {d or 'an empty list'}")
            if len(np.trim_zeros(n, "f") or [0]) > len(d):
                raise _Bad("num", f"{n}/{d} is not proper (numerator degree > denominator's)")
    return grid


# python-control's sampling and realisation (control.tf, control.ss, control.sample_system,
# version 0.10 without Slycot), step by step with the scipy.signal functions it calls: the
# same matrices bit for bit (tests/test_modern.py compares them), without importing
# python-control, which costs a run 1.2 s (it loads matplotlib and scipy.stats, measured),
# and the same whether or not Slycot is installed (with it, python-control realises
# transfer functions another way).


def _polynomial(coefficients) -> np.ndarray:
    """A polynomial as control.tf keeps it: floats, leading zeros dropped (all zeros: 0)."""
    c = np.atleast_1d(np.asarray(coefficients, dtype=float))
    nonzero = np.flatnonzero(c)
    return c[nonzero[0]:] if nonzero.size else np.zeros(1)


def _transfer(num, den) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) as control.tf(num, den) holds them (a zero numerator over 1)."""
    num, den = _polynomial(num), _polynomial(den)
    return num, (np.ones(1) if not np.any(num) else den)


def _state_space(num, den, h: float | None, method: str) -> tuple[np.ndarray, ...]:
    """(A, B, C, D) of control.ss(tf) or control.ss(control.sample_system(tf, h, method))."""
    from scipy import signal

    num, den = _transfer(num, den)
    if h is not None:
        numd, dend, _ = signal.cont2discrete((num, den), h, method)
        num, den = _transfer(numd[0, :], dend)
    if len(num) == 1 and len(den) == 1:            # static: a gain
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), \
            np.array([[num[0] / den[0]]])
    return tuple(np.asarray(m, dtype=float) for m in signal.tf2ss(num, den))


def _sampled_ss(A, B, C, D, h: float, method: str) -> tuple[np.ndarray, ...]:
    """(A_d, B_d, C, D) of control.sample_system(control.ss(A, B, C, D), h, method)."""
    from scipy import signal

    Ad, Bd, Cd, Dd, _ = signal.cont2discrete(tuple(np.atleast_2d(np.asarray(m, dtype=float))
                                                   for m in (A, B, C, D)), h, method)
    return Ad, Bd, Cd, Dd


def _guarded(where, build):
    """A realisation scipy refuses is a located spec problem."""
    import warnings

    from scipy.signal import BadCoefficients

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):   # judged by the caller
            warnings.simplefilter("ignore", BadCoefficients)   # leading zeros of a numerator
            return build()
    except Invalid:
        raise
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, TypeError) as exc:
        raise Invalid.at(where, f"cannot be sampled and realised: {exc}") from None


def realise(num, den, h: float | None, method: str) -> tuple[np.ndarray, ...]:
    """(A, B, C, D) of a transfer matrix sampled at h (continuous for h = None)."""
    from scipy.linalg import block_diag

    grid = _elements(num, den)
    ny, nu = len(grid), len(grid[0])
    blocks = []
    for i in range(ny):
        for j in range(nu):
            n, d = grid[i][j]
            blocks.append((i, j, *_state_space(n, d, h, method)))
    A = block_diag(*[b[2] for b in blocks]) if any(b[2].size for b in blocks) else \
        np.zeros((0, 0))
    nx = A.shape[0]
    B, C, D = np.zeros((nx, nu)), np.zeros((ny, nx)), np.zeros((ny, nu))
    at = 0
    for i, j, a, b, c, dd in blocks:
        k = a.shape[0]
        B[at:at + k, j:j + 1] = b
        C[i:i + 1, at:at + k] = c
        D[i, j] += dd[0, 0]
        at += k
    return A, B, C, D


def close_loop(A, B, C, D, controller, h, method, inject):
    """The loop from (u_ilc, r) to y: (A, B_u, C, D_u), B_r, D_r. With h the controller is
    sampled and the loop closed at the samples (A, B, C, D discrete); with h = None the
    continuous loop (A, B, C, D continuous) is closed."""
    Kx, Kb, Kc, Kd = _state_space(controller["num"], controller["den"], h, method)
    if B.shape[1] != 1 or C.shape[0] != 1:
        raise Invalid.at("controller", f"a feedback controller closes SISO loops only; the "
                         f"plant has {B.shape[1]} inputs and {C.shape[0]} outputs (a MIMO loop: "
                         f"close it inside A of a state_space plant, with Br)")
    if np.any(D != 0):
        raise Invalid.at("controller", "a closed loop needs a strictly proper plant (no "
                         "direct feedthrough from u to y)")
    # y = C x (strictly proper); the controller K = (Kx, Kb, Kc, Kd) sees w - y and adds v:
    # u_plant = Kc z + Kd (w - C x) + v,  (w, v) = (r, u_ilc) or (r + u_ilc, 0)
    m = Kx.shape[0]
    Acl = np.block([[A - B @ Kd @ C, B @ Kc], [-Kb @ C, Kx]])
    Bw = np.vstack([B @ Kd, Kb])              # the path of w
    Bv = np.vstack([B, np.zeros((m, 1))])     # the path of v
    Ccl = np.hstack([C, np.zeros((1, m))])
    zero = np.zeros((1, 1))
    if inject == "input":
        return Acl, Bv, Ccl, zero, Bw, zero
    return Acl, Bw, Ccl, zero, Bw, zero


def sample_loop(A, Bu, C, D, Br, h, method):
    """A continuous system with inputs (u, r), sampled as one: (A, B_u, C, D), B_r."""
    Ad, Bd, Cd, Dd = _sampled_ss(A, np.hstack([Bu, Br]), C, np.hstack([D, np.zeros_like(D)]),
                                 h, method)
    nu = Bu.shape[1]
    return (Ad, Bd[:, :nu], Cd, Dd[:, :nu]), Bd[:, nu:]


class Sampled(Linear):
    """A continuous description sampled at the plant's h: a discrete linear plant, with the
    reference's path B_r into it where there is one (a closed loop, or ``Br``)."""

    Br = None

    def matrices(self, spec):
        """(true, model) from :meth:`_sample`, memoised on disk (:func:`~ilcbench.memo.on_disk`,
        keyed by the plant section, this module's code and numpy's and scipy's versions):
        a later run of the same plant reads its matrices back instead of importing
        scipy.signal, 0.55-0.66 s of such a run (measured). Every matrix C-contiguous,
        whether computed or read back."""
        import scipy

        from ..memo import on_disk

        def compute():
            true, model, Br = self._sample(spec)
            out = dict(zip(("A", "B", "C", "D", "Am", "Bm", "Cm", "Dm"),
                           (np.ascontiguousarray(m, dtype=float) for m in (*true, *model)),
                           strict=True))
            return out if Br is None else out | {"Br": np.ascontiguousarray(Br, dtype=float)}

        key = {"plant": spec.model_dump(mode="json"), "numpy": np.__version__,
               "scipy": scipy.__version__}
        m = on_disk("sampled", key, compute, sources=[__file__])
        self.Br = m.get("Br")
        return tuple(m[k] for k in ("A", "B", "C", "D")), \
            tuple(m[k] for k in ("Am", "Bm", "Cm", "Dm"))

    def _sample(self, spec):
        """((A, B, C, D) simulated, (A, B, C, D) the model, B_r or None), sampled."""
        raise NotImplementedError

    def time_domain(self, spec) -> str:
        return "discrete"

    def exogenous(self, yd: np.ndarray) -> np.ndarray | None:
        """The reference's path into the plant, B_r r_k per step (r = y_d, held over each
        sample; with a strictly proper plant it has no direct part in the output)."""
        if self.Br is None:
            return None
        return np.ascontiguousarray(yd[:-1] @ self.Br.T)


@PLANTS.register("transfer_function", example={
    "plant": {
        "kind": "transfer_function",
        "num": [25.0],
        "den": [1.0, 7.0, 25.0],
        "h": 0.05,
        "controller": {"num": [2.0, 1.0], "den": [0.1, 1.0]}},
    "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
    "grid": {"T": 1.0, "h": 0.05}})
class TransferFunction(Sampled):
    title = "transfer function(s) in s, sampled (as python-control); optional feedback loop"
    source = "classic ILC: plants as control engineers write them"
    Spec = TransferSpec

    def _sample(self, spec):
        # the continuous loop is closed before sampling, so the plant stays continuous here
        whole = spec.controller is not None and spec.loop == "continuous"
        h = None if whole else spec.h
        if spec.loop == "continuous" and spec.controller is None:
            raise Invalid.at("loop", "loop: continuous samples a closed loop: give a controller")
        true = _guarded("num", lambda: realise(spec.num, spec.den, h, spec.discretisation))
        model = true if spec.model_num is None else _guarded("model_num", lambda: realise(
            spec.model_num, spec.model_den, h, spec.discretisation))
        for system, where in ((true, "den"), (model, "model_den")):
            if not all(np.all(np.isfinite(m)) for m in system):
                raise Invalid.at(where, "the sampled plant is not finite")
        Br = None
        if spec.controller is not None:
            def closed(system):
                *loop, Br, _ = close_loop(*system, spec.controller, h, spec.discretisation,
                                          spec.inject)
                return sample_loop(*loop, Br, spec.h, spec.discretisation) if whole else \
                    (tuple(loop), Br)

            true, Br = _guarded("controller", lambda: closed(true))
            model, _ = _guarded("controller", lambda: closed(model))
        if not all(np.all(np.isfinite(m)) for m in (*true, *model, *([] if Br is None else
                                                                     [Br]))):
            raise Invalid.at("controller", "the sampled closed loop is not finite (coefficients "
                             "of very different scales in num, den and the controller?)")
        return tuple(true), tuple(model), Br

    def model_name(self, spec) -> str:
        return "model_num/model_den" if spec.model_num is not None else "standard"


@PLANTS.register("state_space", example={
    "plant": {
        "kind": "state_space",
        "A": [[0.0, 1.0], [-4.0, -1.0]],
        "B": [[0.0], [1.0]],
        "C": [[1.0, 0.0]],
        "h": 0.05},
    "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
    "grid": {"T": 1.0, "h": 0.05}})
class StateSpace(Sampled):
    title = "continuous state space (A, B, C, D), sampled (as python-control)"
    source = "classic ILC"
    Spec = StateSpaceSpec

    def _sample(self, spec):
        def sample(A, B, C, D):
            D = np.zeros((np.shape(C)[0], np.shape(B)[1])) + np.asarray(D, float)
            if spec.Br is None:
                return _sampled_ss(A, B, C, D, spec.h, spec.discretisation), None
            return sample_loop(np.asarray(A, float), np.asarray(B, float),
                               np.asarray(C, float), D, np.asarray(spec.Br, float), spec.h,
                               spec.discretisation)

        true, Br = _guarded("A", lambda: sample(spec.A, spec.B, spec.C, spec.D))
        model, _ = _guarded("model_A", lambda: sample(spec.model_A or spec.A, spec.model_B or
                                                      spec.B, spec.model_C or spec.C, spec.D))
        return true, model, Br

    def model_name(self, spec) -> str:
        return "model_A/model_B/model_C" if any(
            getattr(spec, k) is not None for k in ("model_A", "model_B", "model_C")) \
            else "standard"


__all__ = ["StateSpace", "TransferFunction", "close_loop", "realise"]
