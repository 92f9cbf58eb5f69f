"""A validated spec bound to objects: plant, reference, feedback, law, engine, noise.

``build`` does the checks pydantic cannot, those that need the plant (gain shapes, channel
names, Delta on the grid, a law or feedback that needs a mechanical plant...). Components
report problems as :class:`~ilcbench.errors.Invalid` located in their own section; every
problem is reported at once with the spec line (or override) it concerns. ``build`` never
edits the spec it was given: the experiment carries a new, *resolved* spec, what really runs
(the integrator a discrete plant fixes, the interpolation and model set actually used,
reference files named absolutely). That is what a run's ``spec.yaml`` holds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import Invalid, Problem, SpecError
from ..memo import Memo
from ..registry import suggest
from ..spec.load import SECTIONS, Source, _dotted, line_order
from ..spec.model import MAX_STEPS, Spec
from .engine import Engine
from .measurement import MeasurementModel
from .noise import NoiseGenerator


@dataclass
class Experiment:
    spec: Spec                # the resolved spec: what really runs
    plant: object
    reference: object
    feedback: object
    law: object
    engine: Engine
    noise: NoiseGenerator
    measure: MeasurementModel
    t: np.ndarray
    yd: np.ndarray            # (N+1, ny) desired outputs
    yd_dot: np.ndarray
    pd: tuple                 # (p_d, p_d', p_d'') on the samples
    x0: np.ndarray            # nominal initial state
    tracked: list[int]
    warnings: list[str] = field(default_factory=list)
    exogenous: np.ndarray | None = None   # (N, nx) known input added every step
    machine: object = None    # an external plant this experiment models (plants/external.py)
    _no_dist: np.ndarray | None = None

    @property
    def channels(self) -> list[str]:
        return list(self.plant.output_names)

    def trial(self, i: int, drive: np.ndarray):
        """Run trial i with the law's drive; return (TrialData, Measured, measured y), the
        last two None if the state blew up."""
        if self.machine is not None and self.machine.runs_program:
            return self.machine.trial(self, i, drive)     # a program, an FMU
        x0 = self.x0 + self.noise.draw("reset", "reset", i, (self.plant.nx,))
        data = self.engine.run(drive, x0, self.disturbance(i))
        if not data.ok:
            return data, None, None
        return data, *self.measure(i, data)

    def disturbance(self, i: int) -> np.ndarray:
        """What trial i adds to the state's derivative every step (N, nx): its disturbance
        draw plus the known exogenous input (a closed loop's reference)."""
        plant, N = self.plant, self.engine.N
        dist = self.noise.draw("disturbance", "disturbance", i, (N, plant.nx))
        if np.ndim(dist) == 0:            # no disturbance: one array for every trial
            if self._no_dist is None:
                self._no_dist = np.zeros((N, plant.nx)) if self.exogenous is None \
                    else self.exogenous
            return self._no_dist
        return dist if self.exogenous is None else dist + self.exogenous

    def record(self, i, data, m, y, **extra):
        """A trial's trajectories and its row of metrics (``extra`` after the iteration)."""
        from .loop import IterationRecord
        from .metrics import iteration_metrics

        row = {"iteration": i, **extra, **iteration_metrics(m.e, self.channels, self.tracked)}
        return IterationRecord(i, {"u": data.u, "u_fb": data.u_fb, "y": y, "e": m.e,
                                   "x": data.x}, row)

    def condition(self, **options):
        """The convergence condition (memoised; see :func:`ilcbench.analysis.condition_of`)."""
        from ..analysis import condition_of

        return condition_of(self, **options)


class _Problems:
    """Problems found while building, each located in the spec."""

    def __init__(self, source: Source):
        self.source, self.items = source, []

    def add(self, loc, message: str) -> None:
        self.items.append(Problem(tuple(loc), message))

    def collect(self, section: str, make):
        """make(), or None with its Invalid problems recorded under ``section``."""
        try:
            return make()
        except Invalid as exc:
            self.items.extend(exc.within(section))
            return None

    def raise_if_any(self) -> None:
        if self.items:
            raise SpecError([f"{self.source.where(p.loc)}: {_dotted(p.loc)}: {p.message}"
                             for p in self.items])


GRID_ROUNDING = 1e-4     # relative change of h (T/h not whole) that a run warns about
_SAMPLED = Memo(8, 128 << 20)     # a reference at the samples, by (reference, grid)


def _sampled(reference, t, N: int, h: float, problems):
    """(p_d, p_d', p_d'') at the samples, checked finite; memoised per process (a sweep
    builds every combination, and each run again: half of a build's time, measured), read-only
    since experiments share them."""
    key = reference.memo_key("samples", N, h)
    if key and key in _SAMPLED:
        return _SAMPLED[key]
    try:
        with np.errstate(all="ignore"):
            values = reference.evaluate(t)
    except ValueError as exc:              # an expression that cannot be evaluated
        problems.add(("reference",), str(exc))
        problems.raise_if_any()
    for name, v in zip(("position", "rate", "acceleration"), values, strict=True):
        bad = ~np.all(np.isfinite(v), axis=1)
        if bad.any():
            problems.add(("reference",), f"the reference's {name} is not finite at t = "
                         f"{t[np.argmax(bad)]:.6g} s")
    problems.raise_if_any()
    for v in values:
        v.setflags(write=False)
    if key:
        _SAMPLED[key] = values
    return values


def _open_loop_warnings(plant, feedback, h: float) -> list[str]:
    """An unstable linear plant with no feedback section: each trial's error grows. With its
    own ``controller`` (or a loop closed inside A, ``Br``) it is that closed loop which is
    unstable, and the warning says so."""
    if not plant.linear or getattr(feedback, "kind", "none") != "none":
        return []
    try:
        A = plant.discrete(h, "true")[0]
        radius = float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0
    except (np.linalg.LinAlgError, ValueError):
        return []
    if radius <= 1 + 1e-9:
        return []
    spec = getattr(plant, "spec", None)
    if getattr(spec, "controller", None) is not None:
        return [f"the closed loop of the plant and its controller is unstable (a pole at "
                f"|z| = {radius:.6g} at h = {h:g} s): plant.controller does not stabilise the "
                f"plant, so the error grows within every trial and learning alone can hold it only "
                f"over a short trial (check the controller's gains and sign, and "
                f"plant.loop)"]
    if getattr(spec, "Br", None) is not None:
        return [f"the plant's closed loop (closed inside A, with Br) is unstable (a pole at "
                f"|z| = {radius:.6g} at h = {h:g} s): its error grows within every trial, "
                f"and learning alone can hold it only over a short trial (check the loop "
                f"closed in plant.A)"]
    return [f"the plant is open-loop unstable (a pole at |z| = {radius:.6g} at h = {h:g} s) "
            f"and has no feedback: its error grows within every trial, and learning alone "
            f"can hold it only over a short trial (close a loop: feedback or a controller)"]


def build_valid(validated) -> Experiment:
    """``validated()`` -> (spec, source), then :func:`build`. Where validation fails, what
    did validate is checked by the build as well, so one SpecError names every problem."""
    try:
        spec, source = validated()
    except SpecError as exc:
        if exc.partial is None:
            raise
        more = [p for p in semantic_problems(*exc.partial) if p not in exc.problems]
        if not more:
            raise
        raise SpecError(line_order(exc.problems + more)) from None
    return build(spec, source)


def semantic_problems(spec: Spec, source: Source, skip: set[str]) -> list[str]:
    """The problems :func:`build` finds in a spec whose sections ``skip`` failed to
    validate (they stand in unvalidated): the checks that do not depend on them, so that
    one pass names everything wrong."""
    try:
        build(spec, source, skip)
    except SpecError as exc:
        return exc.problems
    except Exception:     # noqa: BLE001 - a check that needed a failed section: say nothing
        pass
    return []


def build(spec: Spec, source: Source, skip: frozenset | set = frozenset()) -> Experiment:  # noqa: C901
    """Bind ``spec`` to objects; raise SpecError with every semantic problem found. With
    ``skip`` (sections that failed validation) it only checks, and returns None."""
    problems = _Problems(source)
    warnings: list[str] = []
    if "plant" in skip:
        return None
    plant = problems.collect("plant", lambda: SECTIONS["plant"].get(spec.plant.kind)(spec.plant))
    problems.raise_if_any()
    machine = None
    if plant.runs_outside:      # a machine: the experiment stands on its model, if it has one
        machine = plant
        problems.collect("plant", lambda: machine.bind_files(source.base_dir))
        problems.raise_if_any()
        warnings += machine.grid_warnings(spec.grid)      # e.g. an FMU's own step too coarse
        plant = machine.model or machine
    if "safety" not in skip and getattr(spec, "safety", None) is not None:
        # a command or FMU plant's gates checked; a simulated plant's: a warning
        from ..machine.gates import at_build

        warnings += problems.collect("safety", lambda: at_build(spec.safety, machine)) or []

    steps = spec.grid.n * spec.integrator.substeps
    if steps > MAX_STEPS:   # before anything allocates per step
        problems.add(("integrator", "substeps"), f"{spec.grid.n} samples x "
                     f"{spec.integrator.substeps} substeps = {steps} integration steps; the "
                     f"limit is {MAX_STEPS}")
        problems.raise_if_any()

    reference = None if "reference" in skip else problems.collect(
        "reference", lambda: SECTIONS["reference"].get(spec.reference.kind)(
            spec.reference, source.base_dir, spec.grid.dt))
    if reference is not None and reference.npos != plant.npos:
        problems.add(("reference", "kind"), f"'{spec.reference.kind}' prescribes "
                     f"{reference.npos} position signal(s) but plant '{plant.kind}' has "
                     f"{plant.npos} ({', '.join(plant.position_names)})")

    def fits_plant(section: str, what: str):
        if section in skip:
            return None
        cls = SECTIONS[section].get(getattr(spec, section).kind)
        if cls.needs_mechanical and not plant.mechanical:
            problems.add((section, "kind"), f"'{getattr(spec, section).kind}' {what} needs a "
                         f"mechanical plant (A(q) qdd + h = u); '{plant.kind}' is not")
            return None
        return cls

    fb_cls = fits_plant("feedback", "feedback")
    feedback = None if fb_cls is None else problems.collect(
        "feedback", lambda: _checked_feedback(fb_cls(spec.feedback, plant)))
    law_cls = fits_plant("law", "learning law")
    law = None if law_cls is None else problems.collect(
        "law", lambda: law_cls(spec.law, plant, spec.grid))

    fixed = plant.fixed_integrator
    method, substeps = spec.integrator.method, spec.integrator.substeps
    if fixed is not None:
        if "integrator" in spec.model_fields_set and (method, substeps) != fixed:
            problems.add(("integrator",), f"plant '{plant.kind}' is itself a discretisation "
                         f"({fixed[0]}, {fixed[1]} step per sample); remove the integrator "
                         f"section")
        method, substeps = fixed
    if plant.time == "discrete":
        substeps = 1
    h_plant = getattr(plant.spec, "h", None)
    if h_plant is not None and abs(h_plant - spec.grid.dt) > 1e-9 * h_plant:
        problems.add(("plant", "h"), f"the plant is sampled at h = {h_plant:g} s but the "
                     f"grid at {spec.grid.dt:.9g} s; make grid.h equal and T a multiple of it")

    tracked = []
    for i, name in enumerate(spec.metrics.channels or plant.tracked_default):
        if name not in plant.output_names:
            problems.add(("metrics", "channels", i), f"unknown channel '{name}'"
                         f"{suggest(name, plant.output_names)}; {plant.kind} has: "
                         f"{', '.join(plant.output_names)}")
        else:
            tracked.append(plant.output_names.index(name))

    for section, names in (("disturbance", plant.state_names),
                           ("output", plant.output_names), ("reset", plant.state_names)):
        bound = getattr(spec.noise, section).bound
        if isinstance(bound, list) and len(bound) != len(names):
            problems.add(("noise", section, "bound"), f"expected a scalar or {len(names)} "
                         f"values ({', '.join(names)}), got {len(bound)}")

    if law is not None:
        warnings += law.warnings
    grid = spec.grid
    # a given h is rounded to T/N; Delchev's T = 2 pi at 1 ms moves h by 0.003 %: no word
    if grid.h is not None and abs(grid.dt - grid.h) > GRID_ROUNDING * grid.h:
        warnings.append(f"grid: T/h = {grid.T / grid.h:.6g} is not whole; using N = {grid.n} "
                        f"intervals, h = {grid.dt:.9g} s")
    if reference is not None and reference.t_range is not None:
        lo, hi = reference.t_range
        if lo > 0 or hi < grid.T:
            warnings.append(f"reference file covers [{lo:g}, {hi:g}] s, the trial [0, "
                            f"{grid.T:g}] s: outside it the spline extrapolates")
    problems.raise_if_any()
    if skip:
        return None

    N, h = grid.n, grid.dt
    t = np.arange(N + 1) * h
    pd, vd, ad = _sampled(reference, t, N, h, problems)

    resolved = spec.model_copy(update={
        "plant": (machine or plant).resolved_spec(), "reference": reference.resolved_spec(),
        "law": law.resolved_spec(),
        "integrator": type(spec.integrator)(method=method, substeps=substeps)})
    yd = plant.assemble(pd, vd)
    yd_dot = plant.assemble(vd, ad)
    x0 = (np.asarray(spec.plant.x0, float) if spec.plant.x0 is not None
          else plant.desired_state(pd[0], vd[0], plant.p_true))
    noise = NoiseGenerator(spec.noise, spec.seed)
    engine = Engine(plant, feedback, reference, grid, method, substeps, law.interpolation,
                    law.saturation, law.input_stage)
    measure = MeasurementModel(plant, noise, t, h, yd, yd_dot, (pd, vd, ad),
                               difference=law.derivative == "difference")
    exogenous = plant.exogenous(yd)       # e.g. the reference into a closed loop
    warnings += _open_loop_warnings(plant, feedback, h)
    exp = Experiment(spec=resolved, plant=plant, reference=reference, feedback=feedback,
                     law=law, engine=engine, noise=noise, measure=measure, t=t, yd=yd,
                     yd_dot=yd_dot, pd=(pd, vd, ad), x0=x0, tracked=tracked,
                     warnings=warnings, exogenous=exogenous, machine=machine)
    law.bind(exp)
    return exp


def _checked_feedback(feedback):
    feedback.gains()      # raises Invalid on wrongly shaped gains
    return feedback
