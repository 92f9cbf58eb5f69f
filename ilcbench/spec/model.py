"""The spec's pydantic models: every section of an experiment, without the loading machinery.

Component modules (plants, laws, references, feedback) subclass the base section models
here; :mod:`ilcbench.spec.load` loads YAML into them. This module imports no registry, so there is
no import cycle between the spec and the components.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

Positive = Annotated[float, Field(gt=0)]
# Per trial, memory is about 10 arrays of samples x channels and the reference table of
# steps x 3 x (3 positions) doubles:
MAX_SAMPLES = 10_000_000   # samples per trial
MAX_STEPS = 10_000_000     # integration steps per trial (samples x substeps)
# one path component: letters, digits, _ . -, not '.' or '..', short enough for a file name
SAFE_NAME = r"^[A-Za-z0-9_.\-]{1,100}$"


def safe_name(value: str) -> str:
    """A name that is one safe path component (run and sweep directories are named by it)."""
    import re

    if not re.match(SAFE_NAME, value) or value in (".", ".."):
        raise ValueError(f"{value[:40]!r} is not a safe name: use 1 to 100 letters, digits, "
                         f"'_', '.' or '-', and not '.' or '..'")
    return value


def field_errors(model: str, problems) -> Exception:
    """``(field or (field, index...), message)`` problems found by a model validator, as the
    located errors pydantic raises for a field: raised from the validator, the loader names
    each ``file:line: section.field`` (a ValueError would name the section only)."""
    from pydantic_core import InitErrorDetails, PydanticCustomError, ValidationError

    return ValidationError.from_exception_data(model, [InitErrorDetails(
        type=PydanticCustomError("value_error", "{message}", {"message": message}),
        loc=tuple(loc) if isinstance(loc, tuple | list) else (loc,), input=None)
        for loc, message in problems])


Matrix = float | list[float] | list[list[float]] | list[list[list[float]]]


class StrictModel(BaseModel):
    """Unknown keys are errors; NaN and infinity are not numbers a spec may contain."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=False)


class KindedSpec(StrictModel):
    kind: str


# --------------------------------------------------------------------------------------------
# Sections shared by every experiment
# --------------------------------------------------------------------------------------------


class PlantSpec(KindedSpec):
    """Which plant, which parameter set is the real robot and which the controller believes."""

    actual: str = Field("standard", description="parameter set simulated as the real plant")
    model: str | None = Field(None, description="parameter set the controller and model-based "
                              "laws believe (default: the plant's estimated set, if it has one)")
    overrides: dict[Literal["actual", "model"], dict[str, float]] = Field(
        default_factory=dict, description="per-parameter changes to either set")
    x0: list[float] | None = Field(None, description="initial state (default: desired state)")


class ReferenceSpec(KindedSpec):
    pass


class FeedbackSpec(KindedSpec):
    pass


DESIGNS = ("cutoff", "s", "b", "sos", "fir")


class ContinuousTF(StrictModel):
    num: list[float] = Field(description="numerator in s, highest power first")
    den: list[float] = Field(description="denominator in s, highest power first")


class FilterSpec(StrictModel):
    """The learning filter Q (:mod:`ilcbench.laws.filters` applies it): one design, and how
    it is applied along the trial."""

    cutoff: float | None = Field(None, gt=0, description="Butterworth cut-off frequency [Hz]")
    order: int = Field(2, ge=1, le=12, description="Butterworth order")
    s: ContinuousTF | None = Field(None, description="a continuous transfer function in s")
    sampling: Literal["zoh", "tustin"] = Field(
        "zoh", description="how an s-domain design is sampled at the trial's h")
    b: list[float] | None = Field(None, description="discrete numerator in z^-1")
    a: list[float] | None = Field(None, description="discrete denominator in z^-1 (default "
                                                    "[1]: an FIR)")
    sos: list[list[float]] | None = Field(None, description="second-order sections, rows "
                                                            "[b0, b1, b2, a0, a1, a2]")
    fir: list[float] | None = Field(None, description="FIR taps")
    h: float | None = Field(None, gt=0, description="the sample interval a discrete design "
                                                    "was made for [s] (checked)")
    phase: Literal["zero", "causal"] = Field(
        "zero", description="zero-phase (two passes) or causal (one forward pass)")
    convention: Literal["forward_backward", "backward_forward"] = Field(
        "forward_backward", description="zero-phase: which pass comes first")
    ends: Literal["odd", "even", "constant", "none", "gust"] = Field(
        "odd", description="end handling: an extension, none (zero initial state) or "
                           "Gustafsson's")

    @model_validator(mode="after")
    def _one_design(self):
        given = [d for d in DESIGNS if getattr(self, d) is not None]
        if self.a is not None and self.b is None:
            raise ValueError("'a' needs 'b' (a discrete design is b/a)")
        if len(given) != 1:
            raise ValueError(f"give exactly one design: {', '.join(DESIGNS)} (got "
                             f"{', '.join(given) or 'none'})")
        if self.h is not None and given[0] not in ("b", "sos", "fir"):
            raise ValueError("'h' belongs to a discrete design (b/a, sos, fir)")
        if self.phase == "causal" and self.ends == "gust":
            raise ValueError("ends: gust is a zero-phase method (use phase: zero)")
        return self

    @property
    def design(self) -> str:
        return next(d for d in DESIGNS if getattr(self, d) is not None)



class LawSpec(KindedSpec):
    saturation: Positive | list[Positive] | None = Field(
        None, description="sigma: the learned input is clipped to [-sigma, sigma]")
    interpolation: Literal["hold", "linear"] | None = Field(
        None, description="how the feed-forward is applied between grid samples")
    u0: float | list[float] = Field(0.0, description="initial feed-forward input u_0")
    filter: FilterSpec | None = Field(
        None, description="Q: the next drive is Q[update] (any law; Bristow et al. 2006 (9))")


class Grid(StrictModel):
    """The trial grid: horizon T and either the sample interval h or the number of intervals N.

    A given h is rounded so that N = T/h is a whole number (the actual h is T/N); a run warns
    when that moves h by more than 0.01 % (Delchev's T = 2 pi at h = 1 ms: N = 6283, h moved by
    0.003 %, no warning).
    """

    T: float = Field(gt=0, description="trial length [s]")
    h: float | None = Field(None, gt=0, description="sample interval [s]")
    N: int | None = Field(None, gt=0, description="number of sample intervals")

    @model_validator(mode="after")
    def _one_of(self):
        if (self.h is None) == (self.N is None):
            raise ValueError("give exactly one of 'h' (sample interval) or 'N' (intervals)")
        if self.h is not None and self.h > self.T:
            raise ValueError(f"h = {self.h} is longer than the trial T = {self.T}")
        samples = self.N if self.N is not None else self.T / self.h   # may be inf: 1e308/1e-9
        if not samples <= MAX_SAMPLES:
            raise ValueError(f"{samples:.4g} samples per trial; the limits are {MAX_SAMPLES} "
                             f"samples and {MAX_STEPS} integration steps")
        if not self.T / self.n > 0:   # a step that underflows to zero
            raise ValueError(f"the sample interval T/N = {self.T}/{self.n} is not a number > 0")
        return self

    @property
    def n(self) -> int:
        return self.N if self.N is not None else max(1, round(self.T / self.h))

    @property
    def dt(self) -> float:
        return self.T / self.n


class Integrator(StrictModel):
    method: Literal["rk4", "euler"] = "rk4"
    substeps: int = Field(1, ge=1, le=10_000, description="integration steps per sample")


class NoiseSource(StrictModel):
    bound: float | list[float] = Field(0.0, description="bound b (scalar or per component)")
    distribution: Literal["uniform", "normal"] = Field(
        "uniform", description="uniform on [-b, b], or normal with std b/3 clipped to [-b, b]")
    mode: Literal["fresh", "fixed"] = Field(
        "fresh", description="a new draw every trial, or the same draw in every trial")

    @model_validator(mode="after")
    def _non_negative(self):
        b = self.bound if isinstance(self.bound, list) else [self.bound]
        if any(v < 0 for v in b):
            raise ValueError("noise bounds must be >= 0")
        return self

    @property
    def active(self) -> bool:
        b = self.bound if isinstance(self.bound, list) else [self.bound]
        return any(v > 0 for v in b)


class Noise(StrictModel):
    """Wang 2000 eqs. (36)-(37) and Assumption 4': disturbance eta, noise xi, reset error."""

    disturbance: NoiseSource = Field(default_factory=NoiseSource,
                                     description="state disturbance eta, held over each sample")
    output: NoiseSource = Field(default_factory=NoiseSource,
                                description="output measurement noise xi at each sample")
    reset: NoiseSource = Field(default_factory=NoiseSource,
                               description="initial-state reset error x_i(0) - x_d(0)")


class Stop(StrictModel):
    tolerance: float | None = Field(None, ge=0, description="stop once max_error <= tolerance")
    divergence: float | None = Field(1e3, gt=0, description="max_error above this means "
                                     "diverged; null: no bound (follow a transient out)")


class Metrics(StrictModel):
    channels: list[str] | None = Field(None, description="tracked output channels "
                                       "(default: the plant's position channels)")
    monotone_tolerance: float = Field(
        1e-6, ge=0, description="a rise of e_l^max smaller than this times e_0^max does not "
        "count against monotone convergence (round-off at the floor of the integrator)")
    monotone_on: Literal["max", "rms", "norm"] = Field(
        "max", description="the error measure monotone convergence is judged on: e^max "
        "(Delchev), the RMS, or the trial's 2-norm (what the lifted theory bounds)")


class Storage(StrictModel):
    """Which iterations' trajectories are kept (metrics, summary and meta always are).

    Bytes per kept iteration are (N+1) x (2 nu + 2 ny + nx) x 8 uncompressed: 603 kB for
    Delchev's arm at 1 ms. ``gzip`` (byte shuffle + deflate level 1) saves about 22 % of that
    and costs about 9 ms per iteration, four times a trial's simulation; ``none`` writes it in
    about 1 ms, hence the default.
    """

    trajectories: Literal["all", "every", "first_last", "none"] = Field(
        "all", description="all iterations, every K-th (and the last), the first and the "
        "last, or none")
    every: int = Field(10, ge=1, description="K for trajectories: every")
    compression: Literal["none", "gzip"] = Field(
        "none", description="chunk compression of trials.h5 (gzip: shuffle + deflate 1)")

    def selector(self) -> Selector:
        """A fresh tracker of which completed iterations to keep (one per run)."""
        return Selector(self)


class Selector:
    """Decides, iteration by iteration, what a storage choice keeps: ``offer`` returns the
    iterations to store now; ``last`` the held-back final one (``every``, ``first_last``).
    The memory keeper and the HDF5 writer both use it."""

    def __init__(self, storage: Storage):
        self.storage, self.pending = storage, None

    def offer(self, i: int, item) -> list:
        s = self.storage
        if self.keeps(i):
            self.pending = None
            return [(i, item)]
        if s.trajectories in ("every", "first_last"):
            self.pending = (i, item)
        return []

    def keeps(self, i: int) -> bool:
        """Whether iteration i is stored when it completes (the last one may be as well)."""
        s = self.storage
        return {"all": True, "every": i % s.every == 0, "first_last": i == 0,
                "none": False}[s.trajectories]

    def keeps_any(self) -> bool:
        """Whether iterations past the first are stored as they complete."""
        return self.storage.trajectories in ("all", "every")

    def keep_mask(self, first: int, count: int):
        """``keeps`` for iterations first .. first+count-1, as a boolean array."""
        import numpy as np

        i = np.arange(first, first + count)
        kind = self.storage.trajectories
        if kind == "every":
            return i % self.storage.every == 0
        return i == 0 if kind == "first_last" else np.full(count, kind == "all")

    def last(self) -> list:
        pending, self.pending = self.pending, None
        return [pending] if pending is not None else []


class SweepSection(StrictModel):
    """A gain grid stored with the spec; ``ilcbench sweep SPEC`` uses it (``run`` ignores it)."""

    grid: dict[str, list | str] = Field(
        default_factory=dict, description="dotted key -> values: a list, 'a,b,c', "
        "'linspace(a,b,n)', 'logspace(a,b,n)' or 'range(a,b,step)'")
    zip: bool = Field(False, description="pair the keys' values instead of a full grid")


Limit = Annotated[float, Field(gt=0)]
Limits = Limit | list[Limit] | dict[str, Limit]
Values = float | list[float] | dict[str, float]          # any finite value (StrictModel)


class Safety(StrictModel):
    """Gates every input passes before it reaches a machine: a session's next input and
    every trial of a ``command`` or ``fmu`` plant (``run``, ``sweep``, ``tune``); a
    simulated plant's run ignores them (``validate`` warns). A limit per input channel (a
    number for all, a list in channel order, or channel -> value). A gate named in ``clip``
    clips the input to its limit (recorded); the others refuse it (exit 1: a session keeps
    the trial and its previous next_input; a run ends ``failed``, the input unsent)."""

    amplitude: Limits | None = Field(None, description="|u| <= limit")
    rate: Limits | None = Field(None, description="|du/dt| <= limit [input unit / s], the "
                                "step from rest to u(0) counted as well")
    change: Limits | None = Field(None, description="max over t of |u_{k+1} - u_k| <= limit; "
                                  "the first input's change is from rest")
    rest: Values = Field(0.0, description="the input a machine rests at before a trial "
                         "(where the rate and the first change are measured from); within "
                         "the amplitude limit")
    output: Limits | None = Field(None, description="the model's predicted |y| of the next "
                                  "trial <= limit (needs plant.model)")
    plausible: Limits | None = Field(None, description="a measured |y| above this limit per "
                                     "output channel is not believed (a sensor fault, a "
                                     "runaway): the trial is refused, not learned from")
    growth: float | None = Field(None, gt=1, description="refuse the next input if e^max grew "
                                 "by more than this factor over the last accepted trial")
    clip: list[Literal["amplitude", "rate", "change"]] = Field(
        default_factory=lambda: ["amplitude", "rate"],
        description="the gates that clip; the others refuse")


class Spec(StrictModel):
    name: Annotated[str, AfterValidator(safe_name)] = Field(
        description="letters, digits, _ . - (at most 100; names the results directory)")
    description: str = ""
    plant: PlantSpec
    reference: ReferenceSpec
    grid: Grid
    integrator: Integrator = Field(default_factory=Integrator)
    law: LawSpec
    feedback: FeedbackSpec = Field(default_factory=lambda: FeedbackSpec(kind="none"))
    noise: Noise = Field(default_factory=Noise)
    seed: int = Field(0, ge=0)
    iterations: int = Field(ge=0, le=1_000_000,
                            description="learning updates; trials 0..iterations")
    stop: Stop = Field(default_factory=Stop)
    metrics: Metrics = Field(default_factory=Metrics)
    storage: Storage = Field(default_factory=Storage)
    sweep: SweepSection | None = None
    safety: Safety | None = None

    def to_dict(self) -> dict[str, Any]:
        """The fully resolved spec as plain data (what ``spec.yaml`` of a run holds)."""
        return self.model_dump(mode="json", serialize_as_any=True)

    def to_yaml(self) -> str:
        # libyaml's emitter when present: the same text, four times faster
        dumper = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
        return yaml.dump(self.to_dict(), Dumper=dumper, sort_keys=False,
                         default_flow_style=None)
