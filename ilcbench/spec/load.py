"""Loading a spec: YAML with line numbers and budgets, KEY=VALUE overrides, validation.

Validation runs in two stages so that every problem is reported at once with its line:

1. each *kinded* section (``plant``, ``reference``, ``law``, ``feedback``) is validated by the
   model of the class its ``kind:`` names (plugins included);
2. the whole document is validated by :class:`~ilcbench.spec.model.Spec`, with the sections of
   stage 1 already objects.

Problems read ``file:line: field.path: message`` (or ``override 'k=v': field: message``); a
misspelt key or kind gets a suggestion. The models themselves live in :mod:`ilcbench.spec.model`.

Hostile input is refused before it costs anything: a spec (or an override value) larger than
``MAX_BYTES``, nested deeper than ``MAX_DEPTH``, or expanding through YAML aliases to more than
``MAX_NODES`` nodes (a "billion laughs" bomb), or holding a recursive alias.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import BaseModel, ValidationError

from ..errors import SpecError
from ..feedback import FEEDBACK
from ..laws import LAWS
from ..plants import PLANTS
from ..references import REFERENCES
from ..registry import suggest
from .model import Spec

SECTIONS = {"plant": PLANTS, "reference": REFERENCES, "law": LAWS, "feedback": FEEDBACK}
"""Every registry a spec's ``kind:`` can name, by spec section."""

MAX_BYTES = 1 << 20      # a spec file or override value (1 MiB parses in about 2 s)
MAX_NODES = 250_000      # YAML nodes after expanding aliases
MAX_DEPTH = 50           # nesting of mappings and lists


class _Loader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):   # libyaml when present: 2x
    """YAML 1.1 (PyYAML's) reads 5e-4 as a string, since its float needs a dot (5.0e-4);
    specs, overrides and sweep values read it as the number every other tool means: the
    YAML 1.2 float resolver, on this loader only."""


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", __import__("re").compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""", __import__("re").X), list("-+0123456789."))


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
                return f"override '{_short_text(self.overrides[loc[:n]])}'"
            if loc[:n] in self.lines:
                return f"{self.name}:{self.lines[loc[:n]]}"
        return f"{self.name}:1"


def _short_text(text: str, limit: int = 80) -> str:
    text = text.replace("\n", "\\n")
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _Budget:
    """Counts nodes as a walk expands aliases; refuses bombs, deep nesting and cycles."""

    def __init__(self, name: str):
        self.name, self.nodes = name, 0
        self.walked: dict[int, tuple[int, int]] = {}   # id(node) -> its (nodes, height)

    def refuse(self, node, why: str):
        raise SpecError([f"{self.name}:{node.start_mark.line + 1}: {why}"])

    def count(self, node, nodes: int, depth: int):
        self.nodes += nodes
        if self.nodes > MAX_NODES:
            self.refuse(node, f"the spec expands to more than {MAX_NODES} YAML nodes (aliases "
                              f"repeated inside aliases?); refused")
        if depth > MAX_DEPTH:
            self.refuse(node, f"nested more than {MAX_DEPTH} levels deep; refused")


def _walk(node, path: tuple, lines: dict, problems: list, budget: _Budget,
          path_ids: frozenset = frozenset()) -> int:
    """Record each path's line and check the budgets; the height of ``node``'s tree."""
    lines.setdefault(path, node.start_mark.line + 1)
    if id(node) in path_ids:
        budget.refuse(node, "a recursive alias (a node that contains itself); refused")
    known = budget.walked.get(id(node))
    if known:           # an alias of a tree walked already: counted again, not walked again
        budget.count(node, known[0], len(path) + known[1])   # (a bomb costs microseconds)
        return known[1]
    before = budget.nodes
    budget.count(node, 1, len(path))
    if not isinstance(node, yaml.MappingNode | yaml.SequenceNode):
        return 0
    inner, height = path_ids | {id(node)}, 0
    if isinstance(node, yaml.MappingNode):
        seen = set()
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                what = "list" if isinstance(key_node, yaml.SequenceNode) else "mapping"
                problems.append(f"{budget.name}:{key_node.start_mark.line + 1}: "
                                f"{_dotted(path)}: a key must be a name, not a {what}")
                continue
            key = key_node.value
            if key in seen:
                problems.append(f"{budget.name}:{key_node.start_mark.line + 1}: "
                                f"{_dotted(path + (key,))}: duplicate key")
            seen.add(key)
            lines.setdefault(path + (key,), key_node.start_mark.line + 1)
            height = max(height, 1 + _walk(value_node, path + (key,), lines, problems, budget,
                                           inner))
    else:
        for i, item in enumerate(node.value):
            height = max(height, 1 + _walk(item, path + (i,), lines, problems, budget, inner))
    budget.walked[id(node)] = (budget.nodes - before, height)
    return height


def parse_yaml(text: str | bytes, name: str, document: bool = True) -> tuple[Any, Source]:
    """Safely parse YAML text (no object construction), within the budgets, recording each
    path's line. ``document``: the text is a whole spec (a mapping), not a value."""
    if len(text) > MAX_BYTES:
        raise SpecError([f"{name}:1: {len(text)} bytes; a spec (or a value) may have at most "
                         f"{MAX_BYTES} (give large arrays in a file)"])
    if isinstance(text, bytes):
        if b"\x00" in text:
            raise SpecError([f"{name}:1: not a text file (it contains NUL bytes)"])
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise SpecError([f"{name}:1: not UTF-8 text ({exc.reason})"]) from None
    source = Source(name)
    problems: list[str] = []
    try:
        loader = _Loader(text)
        try:
            node = loader.get_single_node()
            if node is not None:
                _walk(node, (), source.lines, problems, _Budget(name))
                if problems:
                    raise SpecError(problems)
            data = loader.construct_document(node) if node is not None else None
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else 1
        raise SpecError([f"{name}:{line}: malformed YAML: {exc.problem or exc}"]) from None
    except yaml.YAMLError as exc:
        raise SpecError([f"{name}:1: malformed YAML: {exc}"]) from None
    except RecursionError:
        raise SpecError([f"{name}:1: nested more than {MAX_DEPTH} levels deep; refused"]) \
            from None
    except (ValueError, OverflowError) as exc:   # e.g. an integer of 5000 digits
        raise SpecError([f"{name}:1: unreadable value: {exc}"]) from None
    if not document:
        return data, source
    if data is None:
        raise SpecError([f"{name}:1: the spec is empty"])
    if not isinstance(data, dict):
        raise SpecError([f"{name}:1: a spec is a mapping of keys (name:, plant:, law:, ...), "
                         f"not a {type(data).__name__}"])
    return data, source


def _shipped_hint(path: Path) -> str:
    """For a missing configs/NAME.yaml that ilcbench ships: how to get it here."""
    from ..shipped import DATA

    if path.exists() or path.parent.name != "configs" or \
            not (DATA / "configs" / path.name).is_file():
        return ""
    return (f" (ilcbench ships {path.name}: `ilcbench examples {path.parent.parent}` copies "
            f"the shipped configs into {path.parent})")


def read_spec_file(path: str | Path) -> tuple[dict, Source]:
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:    # refused before reading a byte of it
            raise SpecError([f"{path}:1: {size} bytes; a spec may have at most {MAX_BYTES}"])
        raw = path.read_bytes()
    except IsADirectoryError:
        raise SpecError([f"{path}: is a directory; give a spec file (or DIR/spec.yaml)"]) from None
    except OSError as exc:
        raise SpecError([f"{path}: cannot read: {exc.strerror or exc}{_shipped_hint(path)}"]) \
            from None
    data, source = parse_yaml(raw, str(path))
    source.base_dir = path.parent
    return data, source


def _path_part(part: str):
    """A dotted-path component: an index if it is ASCII digits, else a key."""
    return int(part) if part.isascii() and part.isdigit() else part


def apply_overrides(data: dict, overrides: list[str], source: Source) -> dict:
    """Apply ``dotted.path=value`` overrides (values parsed as YAML) to a copy of ``data``.

    Every key an override creates is recorded as coming from that override, so a problem with
    it (a misspelt ``lawx.gains=4``) names the override, not a line of the file."""
    data = copy.deepcopy(data)
    problems = []
    for text in overrides:
        key, sep, value_text = str(text).partition("=")
        key = key.strip()
        label = f"override '{_short_text(str(text))}'"
        if not sep or not key:
            problems.append(f"{label}: expected KEY=VALUE, e.g. law.gains.lp=4")
            continue
        parts = tuple(_path_part(p) for p in key.split("."))
        if any(p == "" for p in parts):
            problems.append(f"{label}: '{key}' has an empty component")
            continue
        try:
            value = parse_yaml(value_text, label, document=False)[0] \
                if value_text.strip() else None
        except SpecError as exc:
            problems.append(f"{label}: value is not valid YAML: "
                            + exc.problems[0].split(": ", 1)[-1])
            continue
        node: Any = data
        ok = True
        for i, part in enumerate(parts):
            last = i == len(parts) - 1
            if isinstance(node, dict):
                if part not in node:
                    source.overrides.setdefault(parts[: i + 1], text)
                if last:
                    node[part] = value
                else:
                    node = node.setdefault(part, {})
            elif isinstance(node, list) and isinstance(part, int) and part < len(node):
                if last:
                    node[part] = value
                else:
                    node = node[part]
            else:
                problems.append(f"{label}: '{_dotted(parts[:i])}' is not a mapping"
                                if i else f"{label}: cannot set '{key}'")
                ok = False
                break
        if ok:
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
    problems: list[str] = []
    resolved = dict(data)
    failed: set[str] = set()
    kinds: dict[tuple, type[BaseModel]] = {}
    for section, registry in SECTIONS.items():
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
        spec = _partial(resolved, exc)
    except RecursionError:
        problems.append(f"{source.name}:1: nested too deeply to validate")
        raise SpecError(problems) from None
    if problems:
        error = SpecError(sorted(problems, key=_line_of))
        # what stands without the failed fields: the build's checks of the rest, for one
        # pass that names every problem (ilcbench.simulation.experiment.build_valid)
        error.partial = None if spec is None else (spec, source, failed)
        raise error
    return spec


def line_order(problems: list[str]) -> list[str]:
    """Problems as a spec file lists them, top to bottom."""
    return sorted(problems, key=_line_of)


def _line_of(problem: str) -> int:
    """A problem's line number in its file (the list reads top to bottom)."""
    match = re.match(r"[^\n]*?:(\d+): ", problem)
    return int(match.group(1)) if match else 0


def _partial(resolved: dict, exc: ValidationError) -> Spec | None:
    """The spec without its failed top-level fields, for the checks that do not depend on
    them: each other field validated on its own, a failed one left at its default (or unset:
    a check that reads it fails and says nothing); None if nothing stands."""
    from pydantic import TypeAdapter

    bad = {str(err["loc"][0]) for err in exc.errors() if err["loc"]}
    good = {}
    try:
        for name, info in Spec.model_fields.items():
            if name in resolved and name not in bad:
                adapter = TypeAdapter(Annotated[info.annotation, *info.metadata]) \
                    if info.metadata else TypeAdapter(info.annotation)
                good[name] = adapter.validate_python(resolved[name])
    except (ValidationError, RecursionError):
        return None
    return Spec.model_construct(**good)


def load(path: str | Path, overrides: list[str] | None = None) -> tuple[Spec, Source]:
    """Read, override and validate a spec file. Semantic checks against the plant come later
    (:func:`ilcbench.simulation.experiment.build`)."""
    data, source = read_spec_file(path)
    data = apply_overrides(data, overrides or [], source)
    return validate(data, source), source


def load_data(data: dict, name: str = "spec", base_dir: Path | None = None,
              overrides: list[str] | None = None) -> tuple[Spec, Source]:
    """Validate a spec given as data (a worker's resolved spec, a notebook's dict)."""
    source = Source(name, base_dir=Path(base_dir) if base_dir else Path())
    data = apply_overrides(data, overrides or [], source)
    return validate(data, source), source
