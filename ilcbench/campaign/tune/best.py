"""The best design of a study: the best feasible candidate (one objective) or the Pareto front
(several), written as ``best.yaml`` (a complete spec: ``ilcbench run best.yaml`` reproduces
the candidate's run) and ``best.json``."""

from __future__ import annotations

import json
import math
from pathlib import Path

from ...rundir import layout
from .candidates import Evaluation
from .setup import Setup


def best_of(setup: Setup, evaluations: list[Evaluation]) -> list[Evaluation]:
    """The best feasible completed trial (single objective; ties: the earlier trial), or the
    Pareto front of them (several objectives), first objective ascending."""
    ok = [e for e in evaluations if e.usable and e.feasible
          and all(math.isfinite(v) for v in e.values)]
    if not ok:
        return []
    if len(setup.objective_list) == 1:
        return [min(ok, key=lambda e: (e.values[0], e.number))]
    front = [e for e in ok if not any(
        all(a <= b for a, b in zip(o.values, e.values, strict=True)) and o.values != e.values
        for o in ok)]
    return sorted(front, key=lambda e: (e.values, e.number))


def write_best(out: Path, setup: Setup, best: Evaluation, reference: Evaluation | None,
               extra: dict | None = None) -> None:
    """best.yaml: the base spec with the best design's values (and its seed), resolved, with
    the base spec's own storage choice (a tune's trials keep first and last only)."""
    from ...rundir.writer import write_atomic, write_json
    from ...simulation.experiment import build_valid
    from ...spec.load import apply_overrides, parse_yaml, validate

    data, source = parse_yaml(setup.base_text, setup.base_name)
    source.base_dir = Path(setup.base_dir)
    texts = setup.overrides + [f"{k}={json.dumps(v)}" for k, v in best.params.items()]
    if best.summary.get("seed") is not None:
        texts.append(f"seed={best.summary['seed']}")
    exp = build_valid(lambda: (validate(apply_overrides(data, texts, source), source),
                               source))
    scores = ", ".join(f"{q.text} = {v:.6g}"
                       for q, v in zip(setup.objective_list, best.values, strict=True))
    which = "the design the stepwise procedure chose" if setup.method == "stepwise" else \
        "the best design"
    header = (f"# ilcbench tune: {which} of {out} (trial {best.number}, {scores})\n"
              f"# ilcbench run {out / 'best.yaml'}\n")
    write_atomic(out / layout.BEST_SPEC, header + exp.spec.to_yaml())
    info = {"trial": best.number, "params": best.params,
            "objectives": dict(zip([q.text for q in setup.objective_list], best.values,
                                   strict=True)),
            "constraints": dict(zip([c.text for c in setup.constraint_list],
                                    best.violations, strict=True)),
            "summary": {k: best.summary.get(k) for k in
                        ("e0", "e_final", "e_peak", "peak_ratio", "monotone", "status")},
            "run": best.run, "spec_design": None}
    if reference is not None:
        info["spec_design"] = {
            "trial": reference.number, "params": reference.params,
            "objectives": dict(zip([q.text for q in setup.objective_list], reference.values,
                                   strict=True)),
            "feasible": reference.feasible, "run": reference.run}
    info.update(extra or {})
    write_json(out / layout.BEST_JSON, info)


