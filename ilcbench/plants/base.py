"""What every plant supplies, and the dynamics shared by all mechanical plants.

A plant is parameters as data (a named float64 vector, one for the real plant and one for the
model the controller believes) plus functions the compiled trial kernel calls. Every kernel
function has one signature family, as python-control's ``updfcn(t, x, u, params)``, writing
into ``out`` so that the kernel never allocates inside its time loop:

* ``rhs(t, x, u, p, inertia, bias, A, h, out)``: dx/dt (or x_{k+1} for a discrete plant);
  A (n, n) and h (n,) are scratch buffers for plants with more than two joints;
* ``inertia(x, p) -> tuple`` and ``bias(x, p) -> tuple``: A(q) (n*n values, row by row) and
  h(q, qd) (n values) of a mechanical plant A(q) qdd + h(q, qd) = u with x = (q, qd)
  (Coriolis, friction and gravity all in h). Computed-torque feedback and model-based laws
  call them with the *model* parameters.

Tuples, not arrays written in place: numba keeps tuples in registers, and the kernel ran
1.65x faster per trial with them (measured on Delchev's experiment, results bit-identical).
Kernel functions index whole arrays instead of slicing them: in numba every array view costs
about 50 ns, several times the arithmetic of a 2-link arm.

Outputs are built from *position signals* p (what the reference prescribes) and their time
derivatives: a mechanical plant with gear ratios n has p = q / n; its output channels are
positions and, for some plants, velocities (``Plant.layout``).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ..errors import Invalid
from ..jit import call, inlined, kernel, specialise
from ..registry import Registry, suggest
from ..spec.model import PlantSpec

PLANTS: Registry = Registry("plant")


@kernel
def solve_small(A, b, out, offset):
    """Solve A out[offset:] = b for a small dense A by Gaussian elimination with pivoting.

    A and b are overwritten. Written out by hand because LAPACK's call overhead dominates
    for the 1x1 and 2x2 inertia matrices of the plants here; those two have closed forms.
    """
    n = b.shape[0]
    if n == 1:
        out[offset] = b[0] / A[0, 0]
        return
    if n == 2:
        det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
        out[offset] = (A[1, 1] * b[0] - A[0, 1] * b[1]) / det
        out[offset + 1] = (A[0, 0] * b[1] - A[1, 0] * b[0]) / det
        return
    for c in range(n):
        piv = c
        for r in range(c + 1, n):
            if abs(A[r, c]) > abs(A[piv, c]):
                piv = r
        if piv != c:
            for j in range(n):
                A[c, j], A[piv, j] = A[piv, j], A[c, j]
            b[c], b[piv] = b[piv], b[c]
        for r in range(c + 1, n):
            f = A[r, c] / A[c, c]
            for j in range(c, n):
                A[r, j] -= f * A[c, j]
            b[r] -= f * b[c]
    for r in range(n - 1, -1, -1):
        s = b[r]
        for j in range(r + 1, n):
            s -= A[r, j] * out[offset + j]
        out[offset + r] = s / A[r, r]


# One right-hand side per number of joints: numba checks constant tuple indices when it
# compiles, so the 2x2 closed form cannot share a function with the 1x1 one.


@inlined
def mechanical_rhs_1(t, x, u, p, inertia, bias, A, h, out):
    """x = (q, qd), one joint:  qd' = (u - h) / A."""
    a = inertia(x, p)
    b = bias(x, p)
    out[0] = x[1]
    out[1] = (u[0] - b[0]) / a[0]


@inlined
def mechanical_rhs_2(t, x, u, p, inertia, bias, A, h, out):
    """x = (q, qd), two joints:  qd' = A(q)^-1 (u - h(q, qd)) by Cramer's rule."""
    a = inertia(x, p)
    b = bias(x, p)
    r0 = u[0] - b[0]
    r1 = u[1] - b[1]
    det = a[0] * a[3] - a[1] * a[2]
    out[0] = x[2]
    out[1] = x[3]
    out[2] = (a[3] * r0 - a[1] * r1) / det
    out[3] = (a[0] * r1 - a[2] * r0) / det


@inlined
def mechanical_rhs_n(t, x, u, p, inertia, bias, A, h, out):
    """x = (q, qd), n joints:  qd' = A(q)^-1 (u - h(q, qd)) by elimination in scratch A, h."""
    a = inertia(x, p)
    b = bias(x, p)
    n = h.shape[0]
    for i in range(n):
        h[i] = u[i] - b[i]
        out[i] = x[n + i]
        for j in range(n):
            A[i, j] = a[i * n + j]
    solve_small(A, h, out, n)


def mechanical_rhs_for(n: int):
    return {1: mechanical_rhs_1, 2: mechanical_rhs_2}.get(n, mechanical_rhs_n)


@kernel
def no_inertia(x, p):
    """Stand-in for plants that are not mechanical (never called: validation forbids it)."""
    return (np.nan,)


@kernel
def no_bias(x, p):
    return (np.nan,)


inertia = bias = None   # bound per plant by ilcbench.jit.specialise (see inertia_rows)


def inertia_rows(X, p, out):
    """out[k] = A(X[k]; p) row by row, for every state X[k]: the analysis's batch of A(q)."""
    for k in range(X.shape[0]):
        a = inertia(X[k], p)
        for j in range(out.shape[1]):
            out[k, j] = a[j]


def bias_rows(X, p, out):
    """out[k] = h(X[k]; p), the bias (Coriolis, gravity, friction) of A(q) qdd + h = u."""
    for k in range(X.shape[0]):
        b = bias(X[k], p)
        for j in range(out.shape[1]):
            out[k, j] = b[j]


class Plant:
    """Base class of every plant (as SciPy's ``OdeSolver`` lists what a solver defines).

    An implementer **must** define:

    1. ``kind`` (the registry name), ``title``, ``source``, and ``Spec`` (a subclass of
       :class:`~ilcbench.spec.model.PlantSpec`) if the section has fields of its own;
    2. ``PARAMETERS`` (name -> "unit: meaning", in packing order) and ``PARAMETER_SETS``
       (at least the set the spec's ``actual`` names, e.g. ``standard``);
    3. ``state_names``, ``input_names``, ``position_names`` and ``layout`` (output channel ->
       position signal and derivative order);
    4. the kernel functions, decorated with :func:`ilcbench.jit.kernel`: either
       ``mechanical = True`` with ``inertia(x, p)`` and ``bias(x, p)`` (A(q) qdd + h = u),
       or an ``rhs(t, x, u, p, inertia, bias, A, h, out)``.

    and **may** define (each declared here, so nothing is probed with ``hasattr``):

    5. ``time = "discrete"`` (``rhs`` returns x_{k+1}); ``fixed_integrator`` = (method,
       substeps) for a plant that is itself a discretisation (Wang 1998's Euler link);
    6. ``units`` (channel -> unit) for tables, figures and ``trials.h5``;
    7. ``linear = True`` with ``lifted(N, h, which)`` and ``frequency_response(w, h, which)``:
       the lifted and frequency analyses and the model-based laws then use them;
    8. ``runs_outside = True`` for a machine ilcbench does not simulate (its ``model``, a
       plant, stands in for the analysis and the model-based laws; see plants/external.py);
    9. ``condition(exp)``: a condition this plant knows better than the law's;
       ``exogenous(yd)``: a known input besides u; ``_validate_values``: physical checks.

    A plant reports problems with its spec section by raising :class:`~ilcbench.errors.Invalid`
    with locations relative to the section (``("overrides", "actual", "alpa")``).
    """

    kind: ClassVar[str]
    Spec: ClassVar[type[PlantSpec]] = PlantSpec
    title: ClassVar[str] = ""
    source: ClassVar[str] = ""
    time: ClassVar[str] = "continuous"           # or "discrete": rhs returns x_{k+1}
    mechanical: ClassVar[bool] = False
    PARAMETERS: ClassVar[dict[str, str]] = {}     # name -> "unit: meaning", packing order
    PARAMETER_SETS: ClassVar[dict[str, dict[str, float]]] = {}
    DEFAULT_MODEL_SET: ClassVar[str | None] = "estimated"
    # --- capabilities (see the list above) ---
    linear: ClassVar[bool] = False                # lifted() and frequency_response() exist
    fixed_integrator: ClassVar[tuple[str, int] | None] = None
    units: dict[str, str] = {}                    # channel -> unit
    runs_outside: ClassVar[bool] = False          # a machine: its trials are logged, not run
    model = None                                  # a machine's model plant, if it has one

    rhs = None                     # a mechanical plant gets mechanical_rhs_for(its joints)
    inertia = staticmethod(no_inertia)
    bias = staticmethod(no_bias)

    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    position_names: tuple[str, ...] = ()
    # output channel -> (position index, derivative order)
    layout: tuple[tuple[str, int, int], ...] = ()

    def __init__(self, spec: PlantSpec):
        self.spec = spec
        if self.rhs is None and self.mechanical:
            self.rhs = mechanical_rhs_for(len(self.position_names))
        problems: list[tuple] = []
        true_set = self._set(spec.actual, "actual", problems)
        model_name = spec.model or self.DEFAULT_MODEL_SET or spec.actual
        if model_name not in self.PARAMETER_SETS and spec.model is None:
            model_name = spec.actual
        model_set = self._set(model_name, "model", problems)
        for which, values in spec.overrides.items():
            target = true_set if which == "actual" else model_set
            for name, value in values.items():
                if name not in self.PARAMETERS:
                    problems.append((("overrides", which, name),
                                     f"unknown parameter '{name}'{suggest(name, self.PARAMETERS)}"
                                     f"; {self.kind} has: {', '.join(self.PARAMETERS)}"))
                else:
                    target[name] = float(value)
        if problems:
            raise Invalid(*problems)
        self.model_set_name = model_name
        self.true_values = true_set
        self.model_values = model_set
        self.p_true = self.pack(true_set)
        self.p_model = self.pack(model_set)
        self._validate_values(problems)
        if problems:
            raise Invalid(*problems)
        self._check_section()

    def _check_section(self) -> None:
        """What every plant checks of its section once built: x0 fits the state, and a
        plugin's dynamics are compiled functions (the kernel cannot call Python)."""
        problems = []
        x0 = self.spec.x0
        if x0 is not None and len(x0) != self.nx:
            problems.append((("x0",), f"expected {self.nx} values "
                             f"({', '.join(self.state_names)}), got {len(x0)}"))
        for name in ("rhs", "inertia", "bias"):
            fn = getattr(self, name)
            if fn is None:
                problems.append((("kind",), f"'{self.kind}' has no {name}: set mechanical = "
                                 f"True and give inertia and bias, or give an rhs (see "
                                 f"examples/damped_pendulum.py)"))
            elif not hasattr(fn, "py_func"):
                problems.append((("kind",), f"'{self.kind}' {name} is a plain Python "
                                 f"function; decorate it with @ilcbench.jit.kernel (see "
                                 f"examples/damped_pendulum.py)"))
        if problems:
            raise Invalid(*problems)

    def _set(self, name, which, problems) -> dict[str, float]:
        if name not in self.PARAMETER_SETS:
            problems.append(((which,), f"unknown parameter set '{name}'"
                             f"{suggest(name, self.PARAMETER_SETS)}; {self.kind} has: "
                             f"{', '.join(self.PARAMETER_SETS)}"))
            return {}
        return dict(self.PARAMETER_SETS[name])

    def _validate_values(self, problems):
        """Subclasses add physical checks (positive inertia, ...) as (loc, message)."""

    def resolved_spec(self):
        """The plant section as it really ran: the model set actually used."""
        return self.spec.model_copy(update={"model": self.model_set_name})

    def pack(self, values: dict[str, float]) -> np.ndarray:
        return np.array([values.get(k, np.nan) for k in self.PARAMETERS], dtype=np.float64)

    # --- dimensions --------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.state_names)

    @property
    def nu(self) -> int:
        return len(self.input_names)

    @property
    def npos(self) -> int:
        return len(self.position_names)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(name for name, _, _ in self.layout)

    @property
    def ny(self) -> int:
        return len(self.layout)

    @property
    def tracked_default(self) -> list[str]:
        return [name for name, _, order in self.layout if order == 0]

    # --- numpy-side maps (vectorised over the trial grid) ---------------------------------------
    def gear(self, p: np.ndarray) -> np.ndarray:
        """Gear ratios n (p = q / n) of a mechanical plant."""
        return np.ones(self.npos)

    def positions(self, x, xdot, u, p):
        """Position signals and their first two derivatives, each (samples, npos)."""
        n = self.npos
        g = self.gear(p)
        return x[:, :n] / g, x[:, n:] / g, xdot[:, n:] / g

    def assemble(self, pos, vel, acc=None):
        """Output channels from position signals (and their derivatives, for y-dot)."""
        signals = (pos, vel, acc)
        return np.stack([signals[order][:, i] for _, i, order in self.layout], axis=1)

    def outputs(self, signals):
        """(y, y-dot) on the grid from the position signals (p, p', p'') of ``positions``."""
        pos, vel, acc = signals
        ydot = None if vel is None or (acc is None and any(o for _, _, o in self.layout)) \
            else self.assemble(vel, acc)
        return self.assemble(pos, vel), ydot

    def desired_state(self, pd0, vd0, p) -> np.ndarray:
        """State at which the desired trajectory starts (x_d(0), Assumption 4)."""
        g = self.gear(p)
        return np.concatenate([pd0 * g, vd0 * g])

    def exogenous(self, yd: np.ndarray) -> np.ndarray | None:
        """A known input the plant receives every step besides u, (N, nx), added to the
        state's derivative (or map); None for none. A closed loop's reference enters here."""
        return None

    # --- analysis (vectorised over states) -------------------------------------------------
    def lifted(self, N: int, h: float, which: str = "true", substeps: int = 1) -> np.ndarray:
        """The lifted input-output matrix P (y = P u on the samples) of a ``linear`` plant."""
        raise NotImplementedError(f"plant '{self.kind}' is not linear (no lifted model)")

    def frequency_response(self, w: np.ndarray, h: float, which: str = "model") -> np.ndarray:
        """G(e^{jwh}) (len(w), ny, nu) of a ``linear`` plant."""
        raise NotImplementedError(f"plant '{self.kind}' is not linear (no frequency response)")

    def condition(self, exp, **options):
        """A condition this plant knows better than the law's (None: ask the law)."""
        return None

    def inertia_batch(self, X: np.ndarray, p: np.ndarray) -> np.ndarray:
        """A(q) row by row for every state X[k]: (len(X), npos * npos)."""
        rows = specialise(inertia_rows, inertia=self.inertia)
        out = np.empty((len(X), self.npos * self.npos))
        call(rows, np.ascontiguousarray(X, dtype=np.float64), p, out)
        return out

    def inverse_dynamics(self, X: np.ndarray, qdd: np.ndarray, p: np.ndarray) -> np.ndarray:
        """u = A(q) qdd + h(q, qd) for every state X[k] (a mechanical plant): the input that
        moves the plant along a trajectory."""
        n = self.npos
        rows = specialise(bias_rows, bias=self.bias)
        h = np.empty((len(X), n))
        call(rows, np.ascontiguousarray(X, dtype=np.float64), p, h)
        A = self.inertia_batch(X, p).reshape(-1, n, n)
        return np.einsum("kij,kj->ki", A, qdd) + h

    def output_jacobian(self, p) -> np.ndarray:
        """g_x = dy/dx (ny, nx) of a mechanical plant: outputs are q/gear and qd/gear."""
        n = self.npos
        g = self.gear(p)
        G = np.zeros((self.ny, self.nx))
        for row, (_, i, order) in enumerate(self.layout):
            G[row, i + n * order] = 1.0 / g[i]
        return G

    def gxb_batch(self, X: np.ndarray, p: np.ndarray) -> np.ndarray:
        """g_x B(x) (len(X), ny, nu) with dx/dt = f(x) + B(x) u, B = [0; A(q)^-1]."""
        n = self.npos
        Ainv = np.linalg.inv(self.inertia_batch(X, p).reshape(-1, n, n))
        return self.output_jacobian(p)[None, :, n:] @ Ainv

    def inertia_configurations(self, exp):
        """States covering where A(q) varies, for Delchev's (11): (axis or None, states).
        By default the reference trajectory."""
        from ..analysis import reference_states

        return None, reference_states(exp)


PLANTS.base = Plant

__all__ = ["PLANTS", "Plant", "mechanical_rhs_for", "solve_small"]
