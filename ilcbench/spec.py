"""The experiment spec: pydantic models, YAML loading with line numbers, KEY=VALUE overrides.

Validation runs in two stages so that every problem is reported at once with its line:

1. each *kinded* section (``plant``, ``reference``, ``law``, ``feedback``) is validated by the
   model of the class its ``kind:`` names (plugins included);
2. the whole document is validated by :class:`Spec`, with the sections of stage 1 already
   objects.

Problems read ``file:line: field.path: message``; a misspelt key or kind gets a suggestion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import SpecError
from .registry import suggest

Positive = Annotated[float, Field(gt=0)]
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


class LawSpec(KindedSpec):
    saturation: Positive | list[Positive] | None = Field(
        None, description="sigma: the learned input is clipped to [-sigma, sigma]")
    interpolation: Literal["hold", "linear"] | None = Field(
        None, description="how the feed-forward is applied between grid samples")
    u0: float | list[float] = Field(0.0, description="initial feed-forward input u_0")


class Grid(StrictModel):
    """The trial grid: horizon T and either the sample interval h or the number of intervals N.

    A given h is rounded so that N = T/h is a whole number (the actual h is T/N).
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
    divergence: float = Field(1e3, gt=0, description="max_error above this means diverged")


class Metrics(StrictModel):
    channels: list[str] | None = Field(None, description="tracked output channels "
                                       "(default: the plant's position channels)")
    monotone_tolerance: float = Field(
        1e-6, ge=0, description="a rise of e_l^max smaller than this times e_0^max does not "
        "count against monotone convergence (round-off at the floor of the integrator)")


class SweepSection(StrictModel):
    """A gain grid stored with the spec; ``ilcbench sweep SPEC`` uses it (``run`` ignores it)."""

    grid: dict[str, list | str] = Field(
        default_factory=dict, description="dotted key -> values: a list, 'a,b,c', "
        "'linspace(a,b,n)', 'logspace(a,b,n)' or 'range(a,b,step)'")
    zip: bool = Field(False, description="pair the keys' values instead of a full grid")


class Spec(StrictModel):
    name: str = Field(pattern=r"^[A-Za-z0-9_.\-]+$")
    description: str = ""
    plant: PlantSpec
    reference: ReferenceSpec
    grid: Grid
    integrator: Integrator = Field(default_factory=Integrator)
    law: LawSpec
    feedback: FeedbackSpec = Field(default_factory=lambda: FeedbackSpec(kind="none"))
    noise: Noise = Field(default_factory=Noise)
    seed: int = Field(0, ge=0)
    iterations: int = Field(ge=0, le=100_000, description="learning updates; trials 0..iterations")
    stop: Stop = Field(default_factory=Stop)
    metrics: Metrics = Field(default_factory=Metrics)
    sweep: SweepSection | None = None

    def to_dict(self) -> dict[str, Any]:
        """The fully resolved spec as plain data (what ``spec.yaml`` of a run holds)."""
        return self.model_dump(mode="json", serialize_as_any=True)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)


# --------------------------------------------------------------------------------------------
# Loading: text -> (data, where each path stands) -> Spec
# --------------------------------------------------------------------------------------------


@dataclass
class Source:
    """Where a spec came from, for error messages."""

    name: str
    lines: dict[tuple, int] = field(default_factory=dict)   # path -> 1-based line
    overrides: dict[tuple, str] = field(default_factory=dict)  # path -> "key=value" text
    base_dir: Path = field(default_factory=Path)  # relative file references resolve here

    def where(self, loc: tuple) -> str:
        loc = tuple(loc)
        for n in range(len(loc), -1, -1):
            if loc[:n] in self.overrides:
                return f"override '{self.overrides[loc[:n]]}'"
            if loc[:n] in self.lines:
                return f"{self.name}:{self.lines[loc[:n]]}"
        return f"{self.name}:1"


def _walk(node, path: tuple, lines: dict, problems: list, src: str) -> None:
    lines.setdefault(path, node.start_mark.line + 1)
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key_node, value_node in node.value:
            key = key_node.value
            if key in seen:
                problems.append(f"{src}:{key_node.start_mark.line + 1}: "
                                f"{_dotted(path + (key,))}: duplicate key")
            seen.add(key)
            lines[path + (key,)] = key_node.start_mark.line + 1
            _walk(value_node, path + (key,), lines, problems, src)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _walk(item, path + (i,), lines, problems, src)


def parse_yaml(text: str | bytes, name: str) -> tuple[dict, Source]:
    """Safely parse YAML text (no object construction) and record each path's line."""
    if isinstance(text, bytes):
        if b"\x00" in text:
            raise SpecError([f"{name}:1: not a text file (it contains NUL bytes)"])
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise SpecError([f"{name}:1: not UTF-8 text ({exc.reason})"]) from None
    source = Source(name)
    try:
        loader = yaml.SafeLoader(text)
        try:
            node = loader.get_single_node()
            data = loader.construct_document(node) if node is not None else None
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else 1
        raise SpecError([f"{name}:{line}: malformed YAML: {exc.problem or exc}"]) from None
    except yaml.YAMLError as exc:
        raise SpecError([f"{name}:1: malformed YAML: {exc}"]) from None
    if data is None:
        raise SpecError([f"{name}:1: the spec is empty"])
    if not isinstance(data, dict):
        raise SpecError([f"{name}:1: a spec is a mapping of keys (name:, plant:, law:, ...), "
                         f"not a {type(data).__name__}"])
    problems: list[str] = []
    _walk(node, (), source.lines, problems, name)
    if problems:
        raise SpecError(problems)
    return data, source


def read_spec_file(path: str | Path) -> tuple[dict, Source]:
    path = Path(path)
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise SpecError([f"{path}: is a directory; give a spec file (or DIR/spec.yaml)"]) from None
    except OSError as exc:
        raise SpecError([f"{path}: cannot read: {exc.strerror}"]) from None
    data, source = parse_yaml(raw, str(path))
    source.base_dir = path.parent
    return data, source


def apply_overrides(data: dict, overrides: list[str], source: Source) -> dict:
    """Apply ``dotted.path=value`` overrides (values parsed as YAML) to a copy of ``data``."""
    import copy

    data = copy.deepcopy(data)
    problems = []
    for text in overrides:
        key, sep, value_text = text.partition("=")
        key = key.strip()
        if not sep or not key:
            problems.append(f"override '{text}': expected KEY=VALUE, e.g. law.gains.lp=4")
            continue
        try:
            value = yaml.safe_load(value_text) if value_text.strip() else None
        except yaml.YAMLError as exc:
            problems.append(f"override '{text}': value is not valid YAML: {exc}")
            continue
        parts = tuple(int(p) if p.isdigit() else p for p in key.split("."))
        node: Any = data
        ok = True
        for i, part in enumerate(parts[:-1]):
            if isinstance(node, dict):
                node = node.setdefault(part, {})
            elif isinstance(node, list) and isinstance(part, int) and part < len(node):
                node = node[part]
            else:
                problems.append(f"override '{text}': '{_dotted(parts[: i + 1])}' "
                                f"is not a mapping")
                ok = False
                break
        if not ok:
            continue
        last = parts[-1]
        if isinstance(node, dict):
            node[last] = value
        elif isinstance(node, list) and isinstance(last, int) and last < len(node):
            node[last] = value
        else:
            problems.append(f"override '{text}': cannot set '{key}'")
            continue
        source.overrides[parts] = text
    if problems:
        raise SpecError(problems)
    return data


def _dotted(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _model_at(model: type[BaseModel], loc: tuple) -> type[BaseModel] | None:
    """The pydantic model class standing at ``loc`` inside ``model`` (for suggestions)."""
    import typing

    for part in loc:
        if isinstance(part, int) or model is None:
            return None
        info = model.model_fields.get(part)
        if info is None:
            return None
        ann = info.annotation
        candidates = [ann, *typing.get_args(ann)]
        model = next((c for c in candidates
                      if isinstance(c, type) and issubclass(c, BaseModel)), None)
    return model


def _messages(exc: ValidationError, model: type[BaseModel], prefix: tuple, source: Source,
              kinds: dict[tuple, type[BaseModel]]) -> list[str]:
    out = []
    seen = set()
    for err in exc.errors(include_url=False):
        # Drop pydantic's union-branch labels ("float", "list[float]", "constrained-float"):
        # they are not fields.
        kind = err["type"]
        raw = tuple(err["loc"])
        # an unknown key's name is the user's, whatever it looks like: never strip it
        keep_last = kind == "extra_forbidden" and raw
        loc = tuple(p for p in (raw[:-1] if keep_last else raw) if not _is_type_label(p))
        loc = loc + raw[-1:] if keep_last else loc
        full = prefix + loc
        if kind == "extra_forbidden":
            parent = _model_at(model, loc[:-1])
            if parent is None and full[:-1] in kinds:
                parent = kinds[full[:-1]]
            hint = suggest(loc[-1], parent.model_fields) if parent else ""
            msg = f"unknown key '{loc[-1]}'{hint}"
            if parent:
                msg += f"; allowed: {', '.join(parent.model_fields)}"
        elif kind == "missing":
            msg = "required field is missing"
        else:
            msg = err["msg"]
            if msg.startswith("Value error, "):
                msg = msg[len("Value error, "):]
            if kind.endswith("_type") or kind.endswith("_parsing"):
                msg += f" (got {_short(err.get('input'))})"
        key = (full, msg if kind != "extra_forbidden" else kind)
        if (full, "type") in seen and kind.endswith(("_type", "_parsing")):
            continue  # one type error per field is enough, even if the field is a union
        seen.add(key)
        seen.add((full, "type"))
        out.append(f"{source.where(full)}: {_dotted(full)}: {msg}")
    return out


_TYPE_LABELS = {"float", "int", "str", "bool", "literal", "none"}


def _is_type_label(part) -> bool:
    return isinstance(part, str) and (part in _TYPE_LABELS or "[" in part
                                      or part.startswith(("constrained-", "function-")))


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def validate(data: dict, source: Source) -> Spec:
    """Validate plain data into a :class:`Spec`; raise SpecError listing every problem."""
    from . import catalogue

    problems: list[str] = []
    resolved = dict(data)
    failed: set[str] = set()
    kinds: dict[tuple, type[BaseModel]] = {}
    for section, registry in catalogue.kinded_sections().items():
        node = data.get(section)
        if node is None:
            continue
        if not isinstance(node, dict):
            problems.append(f"{source.where((section,))}: {section}: expected a mapping with "
                            f"'kind:' (got {_short(node)})")
            failed.add(section)
            continue
        if "kind" not in node:
            problems.append(f"{source.where((section,))}: {section}.kind: required field is "
                            f"missing; choose one of: {', '.join(registry)}")
            failed.add(section)
            continue
        try:
            cls = registry.get(str(node["kind"]))
        except KeyError as exc:
            problems.append(f"{source.where((section, 'kind'))}: {section}.kind: {exc.args[0]}")
            failed.add(section)
            continue
        model = getattr(cls, "Spec", None)
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            problems.append(f"{source.where((section, 'kind'))}: {section}.kind: "
                            f"'{node['kind']}' has no Spec model (see the plugin docs)")
            failed.add(section)
            continue
        kinds[(section,)] = model
        try:
            resolved[section] = model.model_validate({**node, "kind": cls.kind})
        except ValidationError as exc:
            problems += _messages(exc, model, (section,), source, kinds)
            failed.add(section)
    # a section that failed in stage 1 stands in as an unvalidated object of its base class,
    # so stage 2 reports only the other problems
    for section in failed:
        resolved[section] = Spec.model_fields[section].annotation.model_construct(
            kind="(invalid)")
    try:
        spec = Spec.model_validate(resolved)
    except ValidationError as exc:
        problems += _messages(exc, Spec, (), source, kinds)
        spec = None
    if problems:
        raise SpecError(problems)
    return spec


def load(path: str | Path, overrides: list[str] | None = None) -> tuple[Spec, Source]:
    """Read, override and validate a spec file. Semantic checks against the plant come later
    (:func:`ilcbench.api.build`)."""
    data, source = read_spec_file(path)
    data = apply_overrides(data, overrides or [], source)
    return validate(data, source), source
