"""Linear time-invariant state-space plant, continuous or discrete, for classic ILC studies.

    continuous:  x' = A x + B u,        y = C x + D u
    discrete:    x_{k+1} = A x_k + B u_k, y_k = C x_k + D u_k

A, B, C, D come from the spec. The real plant and the model are the same matrices unless
``model_A`` / ``model_B`` are given. Every output is a position-level channel ``y1, y2, ...``;
the output rate used by derivative laws is C x' (exact when D = 0).

For a discrete plant the lifted map from the input sequence to the output sequence is exact,
so the learning error of a linear law obeys e_{k+1} = (I - P L) e_k to round-off; the tests
check that.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..errors import Invalid
from ..jit import borrowed, inlined, kernel, njit, state_pair, with_item
from ..simulation.engine import (
    BLOWUP,
    RATE_EXACT,
    measure_linear_rate,
    measure_linear_sample,
    stats_end,
    stats_sample,
    stats_start,
)
from ..spec.model import PlantSpec, field_errors
from .base import PLANTS, Plant


@kernel
def linear_row(i, x, u, p):
    """(A x + B u)_i with p = (A row-major, B row-major); x an array or a tuple."""
    nx, nu = len(x), len(u)
    s = 0.0
    for j in range(nx):
        s += p[i * nx + j] * x[j]
    base = nx * nx + i * nu
    for j in range(nu):
        s += p[base + j] * u[j]
    return s


@inlined
def linear_rhs(t, x, u, p, inertia, bias, A, h, out):
    """out = A x + B u with p = (A row-major, B row-major)."""
    for i in range(len(x)):     # x: an array, or a tuple (see engine.STATE_VIEWS)
        out[i] = linear_row(i, x, u, p)


@kernel
def _map_sample(m, x, nxt, u, linear, h, drive, sat, dist, pt, xs, xdots, ufs, ufbs):
    """Sample m of :func:`map_trial`: its input and state recorded, x' (with ``xdots``
    given an array), u_fb = 0 (into ``ufbs`` unless it has no rows: a buffer already zero)
    and the next state: (x_{m+1}, a spare, the input applied, whether the state blew up).
    The state is an array (``nxt`` another: the two swap) or a tuple (in registers, ``nxt``
    = x); so is the input ``u``, sized like ``sat``."""
    n1 = xs.shape[0]
    last = m == n1 - 1
    k = m - 1 if last else m
    frac = 1.0 if (last and linear) else 0.0    # at t = T the input's left limit
    for j in range(len(sat)):
        uf = drive[k, j] + frac * (drive[k + 1, j] - drive[k, j])
        if uf > sat[j]:
            uf = sat[j]
        elif uf < -sat[j]:
            uf = -sat[j]
        ufs[m, j] = uf
        if ufbs.shape[0]:
            ufbs[m, j] = 0.0
        u = with_item(u, j, uf + 0.0)           # the feedback's zero, as the engine adds
    bad = False
    for i in range(len(x)):
        v = linear_row(i, x, u, pt) + dist[k, i]
        xs[m, i] = x[i]
        if xdots.shape[0]:
            xdots[m, i] = np.nan if last else (v - x[i]) / h
        bad |= not (abs(v) < BLOWUP)            # also true for nan
        nxt = with_item(nxt, i, v)
    return nxt, x, u, bad


@njit(cache=True, error_model="numpy")
def map_trial(method, linear, x0, h, substeps, drive, sat, ref, dist, pt, pm, gains, gear,
              xs, xdots, ufs, ufbs):
    """The engine's trial (:func:`~ilcbench.simulation.engine.simulate`, its signature) for
    a discrete linear plant without feedback: the same operations in the same order, so
    the same bits (tested), without the stage machinery: 2x faster a trial, which is what a
    long learning study of a small plant spends its time on."""
    n1 = xs.shape[0]
    (x, nxt), u = state_pair(x0), np.empty(ufs.shape[1])
    for m in range(n1):
        x, nxt, u, bad = _map_sample(m, x, nxt, u, linear, h, drive, sat, dist, pt, xs,
                                     xdots, ufs, ufbs)
        if bad and m < n1 - 1:
            return m + 1
    return n1


@njit(cache=True, error_model="numpy")
def map_trial_measured(sim, drive, meas, w, tracked, stats):
    """:func:`map_trial`, its linear measurement and its metrics in one pass over the samples
    (the measured-trial form of :mod:`ilcbench.simulation.blocks`): the same operations as
    the three kernels one after the other, so the same bits. Given the state ``sim[2]``,
    the bound ``sim[5]`` and ``tracked`` as tuples (sizes the compiler knows), the state,
    the input and the metrics stay in registers: 1.7x faster than arrays. The feedback's
    zeros are not written (``w[3]`` must hold them: 7 % of an iteration of a 100-sample
    study, measured)."""
    linear, x0, h, sat = sim[1], sim[2], sim[3], sim[5]
    # the arrays through views numba does not reference-count (the caller holds them: see
    # ilcbench.jit.borrowed)
    drive, dist, pt = borrowed((drive, sim[7], sim[8]))
    xs, xdots, ufs, ufbs, y, e, edot = borrowed(w[:7])
    (C, D, yd), (yd_dot, hm, rate) = borrowed(meas[:3]), meas[3:]
    n1 = xs.shape[0]
    rates = xdots if rate == RATE_EXACT else xdots[:0]     # x' only where e' needs it
    (x, nxt), (u, zero) = state_pair(x0), state_pair(sat)
    for j in range(len(zero)):
        zero = with_item(zero, j, 0.0)
    acc = stats_start(tracked, stats)
    for m in range(n1):
        state = x
        x, nxt, u, bad = _map_sample(m, x, nxt, u, linear, h, drive, sat, dist, pt, xs, rates,
                                     ufs, ufbs[:0])
        if bad and m < n1 - 1:
            return m + 1
        measure_linear_sample(m, state, u, zero, C, D, yd, y, e)    # u + 0: the same bits
        acc = stats_sample(e, m, tracked, acc)
    measure_linear_rate(xdots, C, yd_dot, hm, rate, y, edot)
    stats_end(acc, n1, stats)
    return n1


def zero_order_hold(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(A_d, B_d) = (e^{Ah}, int_0^h e^{As} ds B): the exponential of [[A, B], [0, 0]] h, as
    scipy.signal.cont2discrete(method="zoh") computes it (the same bits, tested), without
    importing scipy.signal, which costs a run half a second (measured)."""
    from scipy.linalg import expm

    n, m = A.shape[0], B.shape[1]
    block = np.vstack((np.hstack((A, B)), np.zeros((m, n + m))))
    top = expm(h * block)[:n, :]
    return top[:, :n], top[:, n:]


class ChannelNames(PlantSpec):
    """Names and units of a linear plant's channels (default u1.., y1..; no unit)."""

    inputs: list[str] | None = Field(None, description="input channel names (default u1, u2, "
                                                       "...)")
    outputs: list[str] | None = Field(None, description="output channel names (default y1, "
                                                        "y2, ...)")
    units: dict[str, str] = Field(default_factory=dict, description="channel -> unit, e.g. "
                                                                    "{y: rad, u: V}")


class LinearSpec(ChannelNames):
    A: list[list[float]] | float
    B: list[list[float]] | list[float] | float
    C: list[list[float]] | list[float] | float
    D: list[list[float]] | list[float] | float = 0.0
    model_A: list[list[float]] | float | None = None
    model_B: list[list[float]] | list[float] | float | None = None
    time: Literal["continuous", "discrete"] = Field("continuous")

    @model_validator(mode="after")
    def _shapes(self):
        problems = shape_problems({k: getattr(self, k) for k in
                                   ("A", "B", "C", "D", "model_A", "model_B")})
        if problems:
            raise field_errors("linear", problems)
        return self


def _described(value) -> str:
    """A matrix as the spec gives it: '2x3', 'a number', 'a list of 3', 'rows of 2, 1'."""
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, list):
        if not value:
            return "an empty list"
        if all(isinstance(r, list) for r in value):
            lengths = [len(r) for r in value]
            return f"{len(value)}x{lengths[0]}" if len(set(lengths)) == 1 else \
                f"rows of {', '.join(map(str, lengths))} entries"
        if not any(isinstance(r, list) for r in value):
            return f"a list of {len(value)}"
    return "a mix of numbers and lists"


def _as_2d(value, rows: int | None = None) -> np.ndarray | None:
    """value as a 2-D matrix (:func:`_as_matrix`'s reading of a number or a list), None
    where it is not one (ragged rows, an empty matrix)."""
    if isinstance(value, list) and any(isinstance(r, list) for r in value) and (
            not all(isinstance(r, list) for r in value) or len({len(r) for r in value}) > 1):
        return None
    M = np.asarray(value, float)
    M = _as_matrix(M, rows) if rows is not None and M.ndim < 2 else np.atleast_2d(M)
    return M if M.ndim == 2 and M.size else None


def shape_problems(given: dict) -> list[tuple[str, str]]:
    """``(field, message)`` for every matrix of a linear plant (A, B, C, D, model_A, model_B
    and, where the spec has them, model_C and Br) whose shape does not fit the others: the
    field, what it is and what it must be. With ``model_C`` among the fields the model may
    have another number of states (its own model_A, model_B, model_C)."""
    out = []

    def wrong(name, expected):
        out.append((name, f"must be {expected}; got {_described(given[name])}"))

    A = _as_2d(given["A"])
    if A is None or A.shape[0] != A.shape[1]:
        wrong("A", "a non-empty square matrix, states x states")
        return out
    nx = A.shape[0]
    B = _as_2d(given["B"], nx)
    if B is None or B.shape[0] != nx:
        wrong("B", f"{nx} x inputs (a row for each of A's {nx} states)")
        B = None
    C = _as_2d(given["C"])
    if C is None or C.shape[1] != nx:
        wrong("C", f"outputs x {nx} (a column for each of A's {nx} states)")
        C = None
    if B is None or C is None:
        return out
    ny, nu = C.shape[0], B.shape[1]
    D = _as_2d(given["D"])
    if D is None or D.size != 1 and D.shape != (ny, nu):
        wrong("D", f"{ny}x{nu} (C's {ny} outputs x B's {nu} inputs), or a number for every "
                   f"entry")
    out += _model_problems(given, nx, ny, nu)
    if given.get("Br") is not None and getattr(_as_2d(given["Br"]), "shape", None) != (nx, ny):
        wrong("Br", f"{nx}x{ny} (A's {nx} states x C's {ny} outputs: the reference r is the "
                    f"desired output)")
    return out


def _model_problems(given: dict, nx: int, ny: int, nu: int) -> list[tuple[str, str]]:
    """:func:`shape_problems` of the model's matrices (model_A, model_B, model_C)."""
    out = []
    free = "model_C" in given          # the model may have its own order
    nxm = nx
    if given.get("model_A") is not None:
        Am = _as_2d(given["model_A"])
        if free and Am is not None and Am.shape[0] == Am.shape[1]:
            nxm = Am.shape[0]
        elif Am is None or Am.shape != (nx, nx):
            return [("model_A", f"must be {nx}x{nx} like A" + ("" if free else " (the model "
                     "shares C and D)") + f"; got {_described(given['model_A'])}")]
    states = f"{'model_A' if nxm != nx else 'A'}'s {nxm} states"
    for name, expected, what in (("model_B", (nxm, nu), f"{nxm}x{nu} ({states} x B's {nu} "
                                                        f"inputs)"),
                                 ("model_C", (ny, nxm), f"{ny}x{nxm} (C's {ny} outputs x "
                                                        f"{states})")):
        if name not in given:
            continue
        if given[name] is not None:
            if getattr(_as_2d(given[name], nxm), "shape", None) != expected:
                out.append((name, f"must be {what}; got {_described(given[name])}"))
        elif nxm != nx:
            return [("model_A", f"has {nxm} states, A {nx}: a model of another order needs "
                                f"its own model_B ({nxm}x{nu}) and model_C ({ny}x{nxm})")]
    return out


def _names(given, prefix: str, n: int, field: str) -> tuple[str, ...]:
    if given is None:
        return tuple(f"{prefix}{i + 1}" for i in range(n))
    if len(given) != n or len(set(given)) != n:
        raise Invalid.at(field, f"expected {n} distinct names, got {len(given)}"
                         + ("" if len(set(given)) == len(given) else " with repeats"))
    return tuple(given)


def _as_matrix(value, rows: int) -> np.ndarray:
    M = np.asarray(value, float)
    if M.ndim == 0:
        return M.reshape(1, 1)
    if M.ndim == 1:
        return M.reshape(rows, -1) if M.size == rows else M.reshape(1, -1)
    return M


@PLANTS.register("linear", example={
    "plant": {
        "kind": "linear",
        "time": "discrete",
        "A": [[0.6, 0.1], [-0.1, 0.6]],
        "B": [[0.2], [0.1]],
        "C": [[1.0, 0.0]]},
    "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
    "grid": {"T": 1.0, "h": 0.05}})
class Linear(Plant):
    title = "linear state-space plant (A, B, C, D)"
    source = "classic ILC; lifted-system analysis"
    Spec = LinearSpec
    DEFAULT_MODEL_SET = None
    linear = True
    rhs = staticmethod(linear_rhs)
    map_trial = staticmethod(map_trial)       # the engine's fast trial when time: discrete
    map_trial_measured = staticmethod(map_trial_measured)     # ... and with its measurement

    def __init__(self, spec: LinearSpec):
        (A, B, C, D), (self.Am, self.Bm, self.Cm, self.Dm) = self.matrices(spec)
        nx = A.shape[0]
        self.A, self.B, self.C, self.D = A, B, C, D
        self.time = self.time_domain(spec)
        self.state_names = tuple(f"x{i + 1}" for i in range(nx))
        self.input_names = _names(spec.inputs, "u", B.shape[1], "inputs")
        self.position_names = _names(spec.outputs, "y", C.shape[0], "outputs")
        self.layout = tuple((name, i, 0) for i, name in enumerate(self.position_names))
        unknown = sorted(set(spec.units) - set(self.input_names) - set(self.position_names))
        if unknown:
            raise Invalid.at(("units", unknown[0]), f"not a channel of this plant (channels: "
                             f"{', '.join(self.input_names + self.position_names)})")
        self.units = dict(spec.units)
        self.PARAMETER_SETS = {"standard": {}}
        self.spec = spec
        self.model_set_name = self.model_name(spec)
        self.true_values = {}
        self.model_values = {}
        self.p_true = np.concatenate([A.ravel(), B.ravel()])
        self.p_model = np.concatenate([self.Am.ravel(), self.Bm.ravel()])
        if spec.actual != "standard":
            raise Invalid.at("actual", "a linear plant has one parameter set, 'standard' (its "
                             "A, B, C, D); use model_A/model_B for a model")
        self._check_section()

    # --- what a subclass changes: where the matrices come from --------------------------------
    def matrices(self, spec):
        """((A, B, C, D) simulated, (A, B, C, D) the model-based laws believe)."""
        A = np.atleast_2d(np.asarray(spec.A, float))
        nx = A.shape[0]
        B = _as_matrix(spec.B, nx)
        C = np.atleast_2d(np.asarray(spec.C, float))
        D = np.asarray(spec.D, float)
        D = np.zeros((C.shape[0], B.shape[1])) + (D if D.ndim == 0 else np.atleast_2d(D))
        Am = A if spec.model_A is None else _as_matrix(spec.model_A, nx)
        Bm = B if spec.model_B is None else _as_matrix(spec.model_B, nx)
        return (A, B, C, D), (Am, Bm, C, D)

    def time_domain(self, spec) -> str:
        return spec.time

    def model_name(self, spec) -> str:
        return "model_A/model_B" if spec.model_A is not None or spec.model_B is not None \
            else "standard"

    def positions(self, x, xdot, u, p):
        pos = x @ self.C.T + u @ self.D.T
        vel = xdot @ self.C.T if self.time == "continuous" else None
        return pos, vel, None

    def desired_state(self, pd0, vd0, p):
        return np.zeros(self.nx)

    def resolved_spec(self):
        return self.spec

    def gxb_batch(self, X, p):
        """C B for every state (a linear plant's input-output gain is constant)."""
        C, B = (self.C, self.B) if p is self.p_true else (self.Cm, self.Bm)
        return np.broadcast_to(C @ B, (len(X),) + (self.ny, self.nu))

    def condition(self, exp, **options):
        """The exact lifted error map (for laws linear in the error samples)."""
        from ..analysis import lifted_condition

        return lifted_condition(exp)

    def discrete(self, h: float, which: str = "true"):
        """(A_d, B_d, C, D) sampled at h with a zero-order hold (as given if discrete)."""
        A, B, C, D = (self.A, self.B, self.C, self.D) if which == "true" else \
            (self.Am, self.Bm, self.Cm, self.Dm)
        if self.time != "continuous":
            return A, B, C, D
        return (*zero_order_hold(A, B, h), C, D)

    def frequency_response(self, w: np.ndarray, h: float, which: str = "model") -> np.ndarray:
        """G(e^{j w h}) of the sampled plant, (len(w), ny, nu), at angular frequencies w."""
        A, B, C, D = self.discrete(h, which)
        z = np.exp(1j * np.asarray(w) * h)
        pencil = z[:, None, None] * np.eye(A.shape[0]) - A       # one batched solve
        return C @ np.linalg.solve(pencil, np.broadcast_to(B, (len(z),) + B.shape)) + D

    def lifted(self, N: int, h: float, which: str = "true", substeps: int = 1,
               method: str = "zoh") -> np.ndarray:
        """Lifted map P from (u_0..u_{N-1}) to (y_1..y_N): y = P u for x_0 = 0.

        For a continuous plant the input is held over each sample (the exact zero-order-hold
        discretisation), which is what a sampled-data law with ``interpolation: hold`` sees.
        """
        Ad, Bd, C, _ = self.discrete(h, which)
        ny, nu = C.shape[0], Bd.shape[1]
        markov = np.empty((N, ny, nu))          # C A^k B, k = 0..N-1
        x = Bd
        for k in range(N):
            markov[k] = C @ x
            x = Ad @ x
        lag = np.subtract.outer(np.arange(N), np.arange(N))    # y_{i+1} depends on u_j, j <= i
        blocks = np.where((lag >= 0)[:, :, None, None], markov[np.maximum(lag, 0)], 0.0)
        P = blocks.transpose(0, 2, 1, 3).reshape(N * ny, N * nu)
        return P
