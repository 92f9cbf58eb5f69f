"""A study's command as data (:class:`Setup`): what ``tune.yaml`` and ``base.yaml`` hold, so
that ``--resume DIR`` needs nothing else, and the spec's own design of the tuned keys."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from ...errors import EnvironmentFailure, SpecError, UsageError
from ...rundir import layout
from ..objectives import Constraint, Quantity, parse_constraint, parse_quantity
from .space import parse_param, parse_stage

MAX_CANDIDATES = 10_000


@dataclass
class Setup:
    """Everything a study needs; ``tune.yaml`` holds it, so a resume reads nothing else."""

    base_text: str
    base_name: str
    base_dir: str
    overrides: list[str]
    space: list[str]
    objectives: list[str] = field(default_factory=lambda: ["e_final"])
    constraints: list[str] = field(default_factory=list)
    method: str = "optuna"
    trials: int = 100
    seed: int = 0
    stages: list[str] = field(default_factory=list)
    prune_above: float | None = None
    map_keys: list[str] = field(default_factory=list)

    def __post_init__(self):
        if self.method not in ("optuna", "stepwise"):
            raise UsageError(f"--method {self.method}: choose optuna or stepwise")
        if not self.space:
            raise UsageError("nothing to tune: give KEY=RANGE, e.g. feedback.kp=0:8")
        self.params = {}
        for text in self.space:
            p = parse_param(text)
            if p.key in self.params:
                raise UsageError(f"'{p.key}' is tuned twice")
            self.params[p.key] = p
        self.objective_list: list[Quantity] = [parse_quantity(o) for o in self.objectives]
        if not self.objective_list:
            raise UsageError("give an --objective")
        self.constraint_list: list[Constraint] = [parse_constraint(c)
                                                  for c in self.constraints]
        self.stage_list = [parse_stage(s, self.params) for s in self.stages]
        if self.method == "stepwise" and not self.stage_list:
            raise UsageError("--method stepwise needs its stages, e.g. --stage "
                             "'feedback.kp,feedback.kv: e0<=0.061' --stage "
                             "'law.gains.lp,law.gains.lv: monotone'")
        if self.prune_above is not None and not (math.isfinite(self.prune_above)
                                                 and self.prune_above > 0):
            raise UsageError(f"--prune-above {self.prune_above}: give a positive number")
        if not 1 <= self.trials <= MAX_CANDIDATES:
            raise UsageError(f"--trials {self.trials}: give 1..{MAX_CANDIDATES}")
        for k in self.map_keys:
            if k not in self.params:
                raise UsageError(f"--map: '{k}' is not a tuned key")

    def to_dict(self) -> dict:
        keys = ("base_name", "base_dir", "overrides", "space", "objectives", "constraints",
                "method", "trials", "seed", "stages", "prune_above", "map_keys")
        return {k: getattr(self, k) for k in keys}

    def save(self, out: Path) -> None:
        from ...rundir.writer import write_atomic

        write_atomic(out / layout.BASE, self.base_text)
        write_atomic(out / layout.TUNE, yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def load(cls, out: Path) -> Setup:
        """The study in ``out``; a missing study is a usage error, a damaged ``tune.yaml``
        an :class:`~ilcbench.errors.EnvironmentFailure` that names it and what it holds."""
        out = Path(out)
        where = out / layout.TUNE
        try:
            info = yaml.safe_load(where.read_text(encoding="utf-8"))
            base = (out / layout.BASE).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise UsageError(f"--resume {out}: not a tuning directory (no {layout.TUNE} and "
                             f"{layout.BASE} there)") from None
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise EnvironmentFailure(f"{where}: damaged ({exc})") from None
        fields = set(cls.__dataclass_fields__) - {"base_text"}
        if not isinstance(info, dict):
            raise EnvironmentFailure(f"{where}: damaged (not a study's command: expected a "
                                     f"mapping of {', '.join(sorted(fields))})")
        unknown = sorted(set(info) - fields)
        if unknown or not {"base_name", "base_dir", "overrides", "space"} <= set(info):
            what = f"unknown field(s) {', '.join(map(str, unknown))}" if unknown else \
                "base_name, base_dir, overrides or space missing"
            raise EnvironmentFailure(f"{where}: damaged ({what})")
        try:
            return cls(base_text=base, **info)
        except UsageError as exc:
            raise EnvironmentFailure(f"{where}: damaged ({exc})") from None
        except (TypeError, ValueError, AttributeError) as exc:
            raise EnvironmentFailure(f"{where}: damaged ({type(exc).__name__}: {exc})") \
                from None


def same_study(setup: Setup, out: Path) -> bool:
    """Whether ``out`` holds a study of exactly this command (rerunning it continues it).
    The number of trials may grow: a rerun with more trials extends the study."""
    try:
        other = Setup.load(out)
    except (UsageError, OSError, EnvironmentFailure):
        return False
    a, b = setup.to_dict(), other.to_dict()
    a.pop("trials"), b.pop("trials")
    return a == b and setup.base_text == other.base_text


def spec_design(setup: Setup) -> dict | None:
    """The values the tuned keys have in the spec itself (the paper's design), if all of
    them lie in the search space."""
    from ...simulation.experiment import build_valid
    from ...spec.load import apply_overrides, parse_yaml, validate

    data, source = parse_yaml(setup.base_text, setup.base_name)
    source.base_dir = Path(setup.base_dir)
    try:
        spec = build_valid(lambda: (validate(apply_overrides(data, setup.overrides, source),
                                             source), source)).spec.to_dict()
    except SpecError as exc:
        raise SpecError(exc.problems) from None
    design = {}
    for key, param in setup.params.items():
        node = spec
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                return None
            node = node[part]
        if not param.contains(node):
            return None
        design[key] = node
    return design


