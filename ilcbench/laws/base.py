"""What every learning law shares: the update contract, gains as arrays, saturation.

A law maps the measured trial i to the *drive* of trial i+1: the feed-forward samples
(N+1, nu), or more columns for a law with an on-line part, which its ``input_stage`` kernel
turns into the applied input during the trial (Delchev's A^(q(t)) w(t)). Public ``update``
checks what ``_update_impl`` returns and saturates it (SciPy's ``step`` / ``_step_impl``);
``condition`` evaluates the law's convergence condition (the law owns its theory).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from ..errors import Invalid
from ..jit import inlined
from ..registry import Registry
from ..spec.model import LawSpec
from .filters import apply_sos

LAWS: Registry = Registry("learning law")


@inlined
def feedforward(xt, drive, k, frac, pm, inertia, uf):
    """The applied feed-forward between samples k and k+1: the drive samples interpolated
    (``frac`` = 0 holds sample k, Wang 2000 (41))."""
    for j in range(uf.shape[0]):
        uf[j] = drive[k, j] + frac * (drive[k + 1, j] - drive[k, j])


class LawContractError(Exception):
    """A law's ``_update_impl`` returned something that is not a drive for the next trial."""


class NonFiniteUpdate(Exception):
    """The update overflowed: the learning diverged."""


class Law:
    """Base class of every learning law.

    An implementer **must** define:

    1. ``kind`` (the registry name), ``title`` and ``equation`` (the paper's update with its
       equation number), and ``Spec`` (a subclass of :class:`~ilcbench.spec.model.LawSpec`)
       for the law's own fields (gains, filters, ...);
    2. ``_update_impl(u, m)``: the drive of the next trial, a float array (N+1,
       drive_width), from the applied input u and the measured trial m (``m.e``, ``m.edot``,
       ...). The public ``update`` checks its shape and finiteness, applies the spec's
       learning filter Q (``law.filter``, on every law) and saturates it.

    and **may** define (each declared here, so nothing is probed with ``hasattr``):

    3. ``__init__(spec, plant, grid)`` checks of its own section, raising
       :class:`~ilcbench.errors.Invalid` located in it; ``bind(exp)`` for what needs the whole
       experiment (the reference, the model set);
    4. ``condition(exp)``: its convergence condition (the law owns its theory);
    5. ``lifted = True`` when the update is linear in the error samples (the lifted check
       then probes it), ``frequency(G, w)`` -> (Q, L) for the frequency test, and
       ``lifted_note()`` for a bound of its own beside the lifted norm;
    6. an on-line part: ``drive_width`` > nu and an ``input_stage`` kernel (Delchev's
       A^(q(t)) w(t));
    7. ``probes`` > 0 extra experiments per iteration with ``probe_drive`` and
       ``take_probe`` (model-free gradient ILC);
    8. ``uses_rate`` / ``needs_mechanical`` / ``default_interpolation``, and
       ``condition_inputs`` (the fields its condition reads, so a sweep over the others
       reuses the memoised condition).
    """

    kind: ClassVar[str]
    Spec: ClassVar[type[LawSpec]] = LawSpec
    title: ClassVar[str] = ""
    equation: ClassVar[str] = ""
    default_interpolation: ClassVar[str] = "linear"
    needs_mechanical: ClassVar[bool] = False
    uses_rate: ClassVar[bool] = False      # needs measured output rates (D-type terms)
    lifted: ClassVar[bool] = False         # the update is linear in the error samples
    # the law-spec fields its convergence condition reads (None: all of them); a sweep over
    # the others reuses the memoised condition
    condition_inputs: ClassVar[tuple[str, ...] | None] = None
    probes: ClassVar[int] = 0              # extra experiments on the plant per iteration
    input_stage = staticmethod(feedforward)

    def __init__(self, spec: LawSpec, plant, grid):
        self.spec = spec
        self.plant = plant
        self.N = grid.n
        self.h = grid.dt
        self.interpolation = spec.interpolation or self.default_interpolation
        self.saturation = _per_input(spec.saturation, plant.nu, np.inf, "saturation")
        self.u0 = np.broadcast_to(_per_input(spec.u0, plant.nu, 0.0, "u0"),
                                  (self.N + 1, plant.nu)).copy()
        self.warnings: list[str] = []
        from .filters import LearningFilter

        self.Q = LearningFilter(spec.filter, self.h, self.N + 1)
        if self.uses_rate and plant.time == "discrete" and self.derivative == "exact":
            raise Invalid.at("derivative", "a discrete-time plant has no output rate; use "
                                           "derivative: difference")
        if np.any(np.isfinite(self.saturation)) and np.any(np.abs(self.u0) > self.saturation):
            self.warnings.append("law.u0 exceeds the saturation sigma; it is clipped")

    @property
    def drive_width(self) -> int:
        """Columns of the drive: the inputs, plus any on-line part."""
        return self.plant.nu

    @property
    def derivative(self) -> str:
        """How the law measures rates: ``exact`` or by ``difference``."""
        return getattr(self.spec, "derivative", "exact")

    def resolved_spec(self):
        """The law section as it really ran (the interpolation actually used)."""
        return self.spec.model_copy(update={"interpolation": self.interpolation})

    def initial_drive(self) -> np.ndarray:
        drive = np.zeros((self.N + 1, self.drive_width))
        drive[:, :self.plant.nu] = np.clip(self.u0, -self.saturation, self.saturation)
        return drive

    def learn(self, u: np.ndarray, m) -> np.ndarray:
        """The unsaturated drive of the next trial: Q[_update_impl(u, m)], checked (the
        analysis probes this linear map)."""
        v = self._update_impl(u, m)
        want = (self.N + 1, self.drive_width)
        if not isinstance(v, np.ndarray) or v.shape != want or v.dtype.kind != "f":
            got = (f"{type(v).__name__} of shape {getattr(v, 'shape', '?')} and dtype "
                   f"{getattr(v, 'dtype', '?')}")
            raise LawContractError(
                f"learning law '{self.kind}' ({type(self).__module__}.{type(self).__qualname__})"
                f" broke the contract: _update_impl returned {got}; expected a float array of "
                f"shape {want} (samples, drive columns)")
        return self.Q(v) if self.Q.active else v

    def linear_update(self, u: np.ndarray, m) -> np.ndarray:
        """The linear map the analysis probes: ``learn``, or for a law that is linear only
        without its constraints (constrained ILC) that law without them."""
        return self.learn(u, m)

    def update(self, u: np.ndarray, m) -> np.ndarray:
        """The drive of the next trial from the applied input u and the measured trial m.
        Saturation sat() of Wang (10)/(42) clips the input columns."""
        v = self.learn(u, m)
        if not np.all(np.isfinite(v)):
            raise NonFiniteUpdate(f"the learning law '{self.kind}' produced a non-finite input "
                                  f"(overflow)")
        nu = self.plant.nu
        if np.any(np.isfinite(self.saturation)):
            v = v.copy()
            v[:, :nu] = np.clip(v[:, :nu], -self.saturation, self.saturation)
        return v

    def _update_impl(self, u, m) -> np.ndarray:
        raise NotImplementedError

    def compiled_update(self):
        """(kernel, args) when ``_update_impl`` is the compiled ``kernel(u, measured, *args,
        out)`` (``measured``: :func:`measured_arrays`), so that many iterations can run in
        one compiled call (:mod:`ilcbench.simulation.blocks`, which applies Q as well);
        None (the default): the Python path. Such a law's ``_update_impl`` is
        :meth:`compiled_step`, so both paths run the same kernel."""
        return None

    def own_kernel(self) -> tuple | None:
        """``compiled_update()`` when it is all there is to this law's learning step: the
        class that gives it also gives ``_update_impl``, and ``learn``, ``update`` and
        ``linear_update`` are the base law's. A subclass that changes any of them (a plugin's
        law built on a shipped one) is run and probed through Python."""
        cls = type(self)

        def owner(name):
            return next(c for c in cls.__mro__ if name in c.__dict__)

        if owner("compiled_update") is not owner("_update_impl") or \
                {owner(n) for n in ("learn", "update", "linear_update")} != {Law}:
            return None
        return self.compiled_update()

    def lifted_probe(self, t, nx: int, with_input: bool):
        """(offset, M, K) of :func:`ilcbench.analysis.lifted_iteration` in one compiled call:
        the law's kernel (and Q) on every unit input and error, as that function probes it a
        column at a time (the same bits; 1-2 ms for 200 samples where 400 calls from Python
        took 9, measured); None where the step is not one compiled kernel (Gustafsson's ends
        included: Q is scipy's there)."""
        compiled = self.own_kernel()
        if compiled is None or (self.Q.active and self.Q.compiled is None):
            return None
        from ..jit import call, specialise

        kernel, args = compiled
        n1, nu, ny = self.N + 1, self.plant.nu, self.plant.ny
        u = np.zeros((n1, self.drive_width))
        measured = (np.zeros((n1, ny)), np.zeros((n1, ny)), np.zeros((n1, nx))) + \
            (np.empty((n1, 0)),) * 3
        Mt = np.empty((n1 * nu if with_input else 0, n1 * nu))
        Kt = np.empty(((n1 - 1) * ny, n1 * nu))
        offset = np.empty(n1 * nu)
        probe = specialise(probe_lifted, update=kernel)
        call(probe, u, measured, args, self.Q.kernel_args(), Mt, Kt, offset,
             np.empty(u.shape), np.empty(u.shape))
        return offset, np.ascontiguousarray(Mt.T) if with_input else None, \
            np.ascontiguousarray(Kt.T)

    def compiled_step(self, u, m, step: tuple | None = None) -> np.ndarray:
        """``compiled_update``'s kernel (or ``step``'s: a law whose kernel changes from
        trial to trial) on (u, m): the next drive before Q."""
        from ..jit import call

        kernel, args = step or self.compiled_update()
        out = np.empty((self.N + 1, self.drive_width))
        call(kernel, np.ascontiguousarray(u, dtype=np.float64), measured_arrays(m), *args, out)
        return out

    def bind(self, exp) -> None:
        """Called once the experiment is built (a law that needs more than its plant)."""

    def probe_drive(self, u: np.ndarray, m) -> np.ndarray:
        """The drive of an extra experiment after the trial (u, m), for laws with probes."""
        raise NotImplementedError

    def take_probe(self, m) -> None:
        """What the extra experiment measured; the next ``update`` uses it."""
        raise NotImplementedError

    def frequency(self, G: np.ndarray, w: np.ndarray):
        """(Q, L) on the frequencies w for the plant's response G (SISO), for the test
        sup |Q (1 - L G)| < 1; None where the law has no such form (the default)."""
        return None

    def lifted_operators(self):
        """The lifted iteration as operators, for trials too long for its matrix: a dict of
        callables on flat vectors, ``K``/``Kt`` (e(1..N) -> du(0..N-1) and its transpose) and
        optionally ``M``/``Mt`` (u -> the next u without error; default the identity); or
        None (the default: only the dense check, and the frequency test)."""
        return None

    def lifted_note(self) -> tuple[dict, str] | None:
        """A bound of the law's own beside the lifted norm (details, text); None: none."""
        return None

    def condition(self, exp, **options):
        """This law's convergence condition on exp's plant (default: none known)."""
        from ..analysis import Condition

        return Condition.not_applicable(f"no convergence condition is known to ilcbench for "
                                        f"'{self.kind}' on '{exp.plant.kind}'")


LAWS.base = Law


update = None     # bound per law by ilcbench.jit.specialise (probe_lifted's kernel)


def probe_lifted(u, measured, args, q, Mt, Kt, offset, out, filtered):
    """Probe ``update`` (a law's compiled step, then Q: ``q`` = (active, the arguments of
    :func:`~.filters.apply_sos`)) at u = 0, e = 0 into ``offset``, then at each unit input
    sample (the rows of Mt, M's transpose, if it has any) and each unit error sample
    e(1..N) (the rows of Kt), minus the offset: u and e (``measured[0]``, zeros) are left as
    they came. Rows, not columns: written along memory (3x faster for 1000 samples)."""
    e = measured[0]
    n1, ny = u.shape[0], e.shape[1]
    nu = Kt.shape[1] // n1
    inputs = Mt.shape[0]
    for p in range(-1, inputs + Kt.shape[0]):
        c = p - inputs
        if 0 <= p < inputs:
            u[p // nu, p % nu] = 1.0
        elif c >= 0:
            e[1 + c // ny, c % ny] = 1.0
        update(u, measured, *args, out)
        v = out
        if q[0]:
            apply_sos(out, *q[1], filtered)
            v = filtered
        for k in range(n1):
            for j in range(nu):
                r = v[k, j]
                if p < 0:
                    offset[k * nu + j] = r
                elif c < 0:
                    Mt[p, k * nu + j] = r - offset[k * nu + j]
                else:
                    Kt[c, k * nu + j] = r - offset[k * nu + j]
        if 0 <= p < inputs:
            u[p // nu, p % nu] = 0.0
        elif c >= 0:
            e[1 + c // ny, c % ny] = 0.0


def measured_arrays(m) -> tuple:
    """A measured trial as a compiled update reads it: (e, e', x, e_p, e_p', e_p''), each
    C-contiguous float (N+1, n); the position-signal errors (N+1, 0) where the plant has
    none."""
    none = np.empty((len(m.e), 0))

    def c(a):
        return none if a is None else np.ascontiguousarray(a, dtype=np.float64)

    return c(m.e), c(m.edot), c(m.x), c(m.ep), c(m.ep_dot), c(m.ep_ddot)


def _per_input(value, nu: int, default: float, name: str) -> np.ndarray:
    if value is None:
        return np.full(nu, default)
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(nu, float(arr))
    if arr.shape != (nu,):
        raise Invalid.at(name, f"expected a scalar or {nu} values (one per input), "
                               f"got {arr.size}")
    return arr


def as_gain(value, nu: int, ny: int, n_samples: int, name: str) -> np.ndarray:
    """A gain as an array (n_samples, nu, ny): scalar, vector, matrix or time-varying.

    * scalar s: s I when nu == ny; s on every channel when nu == 1 (Wang's l1 = l2 = 2);
    * vector: one row (nu == 1), or the diagonal (nu == ny);
    * matrix (nu, ny); time-varying (N+1, nu, ny) or (N, nu, ny) (last sample repeated).

    Problems are :class:`Invalid` at ``("gains", name)``.
    """
    def bad(msg):
        return Invalid.at(("gains", name), msg)

    try:
        arr = np.asarray(value, dtype=float)
    except ValueError:
        raise bad("a gain is a number or a (nested) list of numbers of equal lengths") from None
    if arr.ndim == 0:
        if nu == ny:
            g = float(arr) * np.eye(nu)
        elif nu == 1:
            g = np.full((1, ny), float(arr))
        else:
            raise bad(f"a scalar gain needs as many inputs as channels ({nu} inputs, {ny} "
                      f"channels); give a {nu}x{ny} matrix")
    elif arr.ndim == 1:
        if nu == 1 and arr.size == ny:
            g = arr.reshape(1, ny)
        elif nu == ny and arr.size == nu:
            g = np.diag(arr)
        else:
            raise bad(f"a gain vector needs {ny} values (got {arr.size}); or give a {nu}x{ny} "
                      f"matrix")
    elif arr.ndim == 2:
        if arr.shape != (nu, ny):
            raise bad(f"gain matrix must be {nu}x{ny} (inputs x channels), got "
                      f"{arr.shape[0]}x{arr.shape[1]}")
        g = arr
    elif arr.ndim == 3:
        if arr.shape[1:] != (nu, ny) or arr.shape[0] not in (n_samples, n_samples - 1):
            raise bad(f"a time-varying gain must be ({n_samples}, {nu}, {ny}), got {arr.shape}")
        if arr.shape[0] == n_samples - 1:
            arr = np.concatenate([arr, arr[-1:]])
        return arr
    else:
        raise bad("a gain has at most 3 dimensions")
    return np.broadcast_to(g, (n_samples, nu, ny))
