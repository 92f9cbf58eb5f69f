"""A validated spec bound to objects: plant, reference, feedback, law, engine, noise.

``build`` also does the checks pydantic cannot: those that need the plant (gain shapes,
channel names, Delta on the grid, the law/feedback needing a mechanical plant...). Every
problem is reported with the spec line it concerns.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from .engine import Engine
from .errors import SpecError
from .laws import Measured
from .noise import NoiseGenerator
from .registry import suggest
from .spec import Source, Spec

# Per trial, memory is about 10 arrays of samples x channels and the stage tables of
# steps x 3 x (3 positions + 2 inputs) doubles (~0.2 kB per step for the 2-link arm):
MAX_SAMPLES = 10_000_000   # samples per trial
MAX_STEPS = 10_000_000     # integration steps per trial (samples x substeps)


@dataclass
class Experiment:
    spec: Spec
    plant: object
    reference: object
    feedback: object
    law: object
    engine: Engine
    noise: NoiseGenerator
    t: np.ndarray
    yd: np.ndarray            # (N+1, ny) desired outputs
    yd_dot: np.ndarray
    pd: tuple                 # (p_d, p_d', p_d'') on the samples
    x0: np.ndarray            # nominal initial state
    tracked: list[int]
    warnings: list[str] = field(default_factory=list)
    _no_dist: np.ndarray | None = None

    @functools.cached_property
    def _channel_map(self):
        """Per derivative order: (position index, output column) pairs the plant measures
        directly, and the noise bound of each position's nearest output channel."""
        plant = self.plant
        bound = np.broadcast_to(np.asarray(self.spec.noise.output.bound, float), (plant.ny,))
        col = {(idx, order): c for c, (_, idx, order) in enumerate(plant.layout)}
        out = []
        for order in range(3):
            near = [col.get((idx, min(order, 1)), col[(idx, 0)]) for idx in range(plant.npos)]
            out.append(([(idx, col[(idx, order)]) for idx in range(plant.npos)
                         if (idx, order) in col], bound[near]))
        return out

    @property
    def channels(self) -> list[str]:
        return list(self.plant.output_names)

    def trial(self, i: int, u: np.ndarray, w: np.ndarray | None):
        """Run trial i with feed-forward u; return (TrialData, Measured, measured y)."""
        plant, N = self.plant, self.engine.N
        x0 = self.x0 + self.noise.draw("reset", "reset", i, (plant.nx,))
        dist = self.noise.draw("disturbance", "disturbance", i, (N, plant.nx))
        if np.ndim(dist) == 0:            # no disturbance: one array of zeros for every trial
            if self._no_dist is None:
                self._no_dist = np.zeros((N, plant.nx))
            dist = self._no_dist
        data = self.engine.run(u, x0, dist, w)
        if not data.ok:
            return data, None, None
        return data, *self.measure(i, data)

    def measure(self, i: int, data):
        """What the learning law sees of a trial: outputs with noise, errors and rates."""
        plant, n1 = self.plant, self.engine.N + 1
        u_total = data.u + data.u_fb
        signals = plant.positions(data.x, data.xdot, u_total, plant.p_true)
        y, ydot = plant.outputs(signals)
        y = y + self.noise.draw("output", "output", i, (n1, plant.ny))
        law = self.law
        difference = getattr(law.spec, "derivative", "exact") == "difference"
        if ydot is None or difference:
            ydot = np.gradient(y, self.engine.h, axis=0)
        else:
            ydot = ydot + self.noise.draw("output", "rate", i, (n1, plant.ny))
        m = Measured(t=self.t, h=self.engine.h, e=self.yd - y, edot=self.yd_dot - ydot, x=data.x)
        if plant.mechanical:
            m.ep, m.ep_dot, m.ep_ddot = self._position_errors(i, signals, y, difference)
        return m, y

    def _position_errors(self, i, signals, y, difference):
        """Errors of the position signals and their two derivatives, as measured.

        Where the plant outputs a position (or its rate) as a channel, the noisy channel is
        used, so the law sees one consistent measurement; other derivatives are exact
        (from the recorded state and dynamics) plus noise of the nearest channel's bound.
        """
        plant, n1, h = self.plant, self.engine.N + 1, self.engine.h
        signals = list(signals)
        streams = ("position", "position_rate", "position_acc")
        for order in range(3):
            columns, bounds = self._channel_map[order]
            draw = self.noise.draw("output", streams[order], i, (n1, plant.npos), bounds)
            measured = signals[order] + draw          # a new array: positions() stays
            for idx, col in columns:
                measured[:, idx] = y[:, col]
            signals[order] = measured
        if difference:
            signals[1] = np.gradient(signals[0], h, axis=0)
            signals[2] = np.gradient(signals[1], h, axis=0)
        pd, vd, ad = self.pd
        return pd - signals[0], vd - signals[1], ad - signals[2]


def build(spec: Spec, source: Source) -> Experiment:
    """Bind ``spec`` to objects; raise SpecError with every semantic problem found."""
    from .catalogue import kinded_sections
    from .plants import PlantProblems

    reg = kinded_sections()
    problems: list[tuple[tuple, str]] = []
    warnings: list[str] = []

    def fail(loc, msg):
        problems.append((tuple(loc), msg))

    def raise_if_any():
        if problems:
            raise SpecError([f"{source.where(loc)}: {_dotted(loc)}: {msg}"
                             for loc, msg in problems])

    try:
        plant = reg["plant"].get(spec.plant.kind)(spec.plant)
    except PlantProblems as exc:
        problems.extend(exc.problems)
        raise_if_any()
    except ValueError as exc:
        fail(("plant",), str(exc))
        raise_if_any()

    for name in ("rhs", "inertia", "bias"):   # plugins: the kernel cannot run plain Python
        fn = getattr(plant, name)
        if fn is None:
            fail(("plant", "kind"), f"'{plant.kind}' has no {name}: set mechanical = True and "
                 f"give inertia and bias, or give an rhs (see examples/damped_pendulum.py)")
        elif not hasattr(fn, "py_func"):
            fail(("plant", "kind"), f"'{plant.kind}' {name} is a plain Python function; "
                 f"decorate it with @ilcbench.jit.kernel (see examples/damped_pendulum.py)")
    raise_if_any()

    steps = spec.grid.n * spec.integrator.substeps
    if spec.grid.n > MAX_SAMPLES or steps > MAX_STEPS:   # before anything allocates per sample
        fail(("grid",), f"{spec.grid.n} samples x {spec.integrator.substeps} substeps = {steps} "
             f"integration steps; the limits are {MAX_SAMPLES} samples and {MAX_STEPS} steps")
        raise_if_any()

    try:
        reference = reg["reference"].get(spec.reference.kind)(spec.reference, source.base_dir,
                                                              spec.grid.dt)
    except ValueError as exc:
        fail(("reference",) + (("file",) if hasattr(spec.reference, "file") else ()), str(exc))
        reference = None
    if reference is not None and hasattr(reference, "path"):
        # the resolved spec names the file absolutely, so a rerun from the run dir finds it
        spec.reference.file = str(reference.path.resolve())
    if reference is not None and reference.npos != plant.npos:
        fail(("reference", "kind"), f"'{spec.reference.kind}' prescribes {reference.npos} "
             f"position signal(s) but plant '{plant.kind}' has {plant.npos} "
             f"({', '.join(plant.position_names)})")

    def fits_plant(section: str, cls, what: str) -> bool:
        """Feedback laws and model-based laws need A(q): a mechanical plant."""
        if cls.needs_mechanical and not plant.mechanical:
            fail((section, "kind"), f"'{getattr(spec, section).kind}' {what} needs a mechanical "
                 f"plant (A(q) qdd + h = u); '{plant.kind}' is not")
            return False
        return True

    fb_cls = reg["feedback"].get(spec.feedback.kind)
    feedback = None
    if fits_plant("feedback", fb_cls, "feedback"):
        feedback = fb_cls(spec.feedback, plant)
        try:
            feedback.gains()
        except ValueError as exc:
            fail(("feedback", str(exc).split(":")[0]), str(exc).split(": ", 1)[-1])

    law_cls = reg["law"].get(spec.law.kind)
    law = None
    if fits_plant("law", law_cls, "learning law"):
        try:
            law = law_cls(spec.law, plant, spec.grid)
        except ValueError as exc:
            name, _, msg = str(exc).partition(": ")
            gains = getattr(spec.law, "gains", None)
            if gains is not None and name in type(gains).model_fields:
                fail(("law", "gains", name), msg)
            elif name in type(spec.law).model_fields:
                fail(("law", name), msg)
            else:
                fail(("law",), str(exc))

    fixed = getattr(plant, "fixed_integrator", None)
    method, substeps = spec.integrator.method, spec.integrator.substeps
    if fixed is not None:
        if "integrator" in _explicit(spec) and (method, substeps) != fixed:
            fail(("integrator",), f"plant '{plant.kind}' is itself a discretisation "
                 f"({fixed[0]}, {fixed[1]} step per sample); remove the integrator section")
        method, substeps = fixed
        # the resolved spec (spec.yaml of the run) says what really ran
        spec.integrator = type(spec.integrator)(method=method, substeps=substeps)
    if plant.time == "discrete":
        substeps = 1

    tracked_names = spec.metrics.channels or plant.tracked_default
    tracked = []
    for i, name in enumerate(tracked_names):
        if name not in plant.output_names:
            fail(("metrics", "channels", i), f"unknown channel '{name}'"
                 f"{suggest(name, plant.output_names)}; {plant.kind} has: "
                 f"{', '.join(plant.output_names)}")
        else:
            tracked.append(plant.output_names.index(name))

    for section, names in (("disturbance", plant.state_names),
                           ("output", plant.output_names), ("reset", plant.state_names)):
        bound = getattr(spec.noise, section).bound
        if isinstance(bound, list) and len(bound) != len(names):
            fail(("noise", section, "bound"), f"expected a scalar or {len(names)} values "
                 f"({', '.join(names)}), got {len(bound)}")

    if spec.plant.x0 is not None and len(spec.plant.x0) != plant.nx:
        fail(("plant", "x0"), f"expected {plant.nx} values ({', '.join(plant.state_names)}), "
             f"got {len(spec.plant.x0)}")
    if law is not None and getattr(law, "uses_rate", False) and plant.time == "discrete" \
            and getattr(spec.law, "derivative", "exact") == "exact":
        fail(("law", "derivative"), "a discrete-time plant has no output rate; "
             "use derivative: difference")
    if law is not None and np.any(np.isfinite(law.saturation)) and \
            np.any(np.abs(law.u0) > law.saturation):
        warnings.append("u0 exceeds the saturation sigma; it is clipped")
    grid = spec.grid
    if grid.h is not None and abs(grid.n * grid.h - grid.T) > 1e-9 * grid.T:
        warnings.append(f"grid: T/h = {spec.grid.T / spec.grid.h:.6g} is not whole; "
                        f"using N = {spec.grid.n} intervals, h = {spec.grid.dt:.9g} s")
    if hasattr(reference, "t_range"):
        lo, hi = reference.t_range
        if lo > 0 or hi < spec.grid.T:
            warnings.append(f"reference file covers [{lo:g}, {hi:g}] s, the trial [0, "
                            f"{spec.grid.T:g}] s: outside it the spline extrapolates")
    raise_if_any()

    N, h = spec.grid.n, spec.grid.dt
    t = np.arange(N + 1) * h
    with np.errstate(all="ignore"):
        pd, vd, ad = reference.evaluate(t)
    for name, values in (("position", pd), ("rate", vd), ("acceleration", ad)):
        bad = ~np.all(np.isfinite(values), axis=1)
        if bad.any():
            fail(("reference",), f"the reference's {name} is not finite at t = "
                 f"{t[np.argmax(bad)]:.6g} s")
    raise_if_any()
    yd = plant.assemble(pd, vd)
    yd_dot = plant.assemble(vd, ad)
    x0 = (np.asarray(spec.plant.x0, float) if spec.plant.x0 is not None
          else plant.desired_state(pd[0], vd[0], plant.p_true))
    engine = Engine(plant, feedback, reference, spec.grid, method, substeps,
                    law.interpolation, law.saturation)
    return Experiment(spec=spec, plant=plant, reference=reference, feedback=feedback, law=law,
                      engine=engine, noise=NoiseGenerator(spec.noise, spec.seed), t=t, yd=yd,
                      yd_dot=yd_dot, pd=(pd, vd, ad), x0=x0, tracked=tracked, warnings=warnings)


def _explicit(spec: Spec) -> set[str]:
    return set(spec.model_fields_set)


def _dotted(loc) -> str:
    from .spec import _dotted as dotted

    return dotted(loc)
