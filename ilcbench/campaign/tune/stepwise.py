"""The ``stepwise`` method: Delchev 2012's procedure (section 4, the algorithm after "Based on
the above analysis"), literally.

Every tuned gain starts at the low end of its range (his "all gains zero"); then stage by
stage (``--stage "KEYS: TESTS"``, e.g. the feedback gains until an acceptable e_0, then the
learning gains until monotone convergence) each gain of the stage in turn is raised through
its steps (the values listed, or doubling from the low end of ``a:b``; the steps of one gain
run in parallel). The first step that passes every test of the stage fixes the gain and
ends the stage. A gain none of whose steps pass is fixed at the step best on the stage's
*first* test (its quantity lowest), among the steps that meet every ``--constraint``, and
the next gain of the stage is raised from there (as Delchev fixes Kp = 1 where e_0 is least,
then raises Kv). The path is printed and kept in ``path.csv``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ...rundir import layout
from ..sweep import write_results
from .candidates import Candidates, Evaluation, write_table
from .setup import Setup


@dataclass
class Step:
    stage: int
    key: str
    value: object
    decision: str
    ev: Evaluation                      # the design kept after this step
    family: list = field(default_factory=list)   # every step of the gain raised


def run_stepwise(setup: Setup, out: Path, executor, progress=None):
    """Delchev's procedure; returns (evaluations, path, final design)."""
    candidates = Candidates(setup, out, executor)
    seen: dict[str, Evaluation] = {}
    evaluations: list[Evaluation] = []
    extra: dict[int, dict] = {}
    path: list[Step] = []
    counter = {"n": 0}

    def evaluate(designs: list[dict], stage: int, key: str) -> list[Evaluation]:
        todo, order = {}, []
        for d in designs:
            k = json.dumps(d, sort_keys=True)
            order.append(k)
            if k not in seen and k not in todo:
                todo[k] = (counter["n"], d)
                extra[counter["n"]] = {"stage": stage, "raised": key}
                counter["n"] += 1
        for ev in candidates.run_all(list(todo.values()), on_done=lambda e: progress and progress(
                len(evaluations) + 1, None)):
            seen[json.dumps(ev.params, sort_keys=True)] = ev
            evaluations.append(ev)
        write_table(out, setup, evaluations, extra=extra)
        return [seen[k] for k in order]

    constraints = setup.constraint_list
    design = {k: p.start for k, p in setup.params.items()}
    current = evaluate([design], 0, "")[0]
    path.append(Step(0, "", None, "start: every tuned gain at the low end of its range",
                     current))
    def accepted(ev, stage):
        return ev.usable and all(t.holds(ev.errors, ev.summary)
                                 for t in stage.tests + stage.within + constraints)

    for s, stage in enumerate(setup.stage_list, start=1):
        if accepted(current, stage):
            path.append(Step(s, "", None, f"stage {s} ({stage.text}) passes as it is",
                             current))
            continue
        passed = False
        for key in stage.keys:
            steps = [v for v in setup.params[key].steps() if v != design[key]]
            before = current
            evs = evaluate([design | {key: v} for v in steps], s, key)
            for v, ev in zip(steps, evs, strict=True):
                if accepted(ev, stage):
                    design[key], current, passed = v, ev, True
                    tests = ", ".join(t.text for t in stage.tests)
                    path.append(Step(s, key, v, f"{key}={_fmt(v)} passes {tests}", ev,
                                     [before, *evs]))
                    break
            if passed:
                break
            first = stage.tests[0]
            rules = constraints + stage.within
            admissible = [(v, ev) for v, ev in [(design[key], current),
                                                *zip(steps, evs, strict=True)]
                          if ev.usable and all(c.holds(ev.errors, ev.summary) for c in rules)]
            if admissible:
                v, ev = min(admissible, key=lambda p: first.quantity(p[1].errors,
                                                                       p[1].summary))
                design[key], current = v, ev
                why = f"no step passes; kept {key}={_fmt(v)}, the least {first.quantity.text}"
                if rules:
                    why += " among the steps meeting " + ", ".join(c.text for c in rules)
            else:
                why = f"no step passes or meets the constraints; {key} stays {_fmt(design[key])}"
            path.append(Step(s, key, design[key], why, current, [before, *evs]))
        if not passed:
            path.append(Step(s, "", None, f"stage {s} ({stage.text}) not passed with the "
                         f"steps given", current))
    write_path(out, setup, path)
    return evaluations, path, dict(design), current


def _fmt(v) -> str:
    return f"{v:g}" if isinstance(v, int | float) and not isinstance(v, bool) else str(v)


def write_path(out: Path, setup: Setup, path: list[Step]) -> None:
    rows = []
    for n, st in enumerate(path):
        rows.append({"step": n, "stage": st.stage, "key": st.key,
                     "value": None if st.value is None else st.value,
                     **st.ev.params, "e0": st.ev.summary.get("e0"),
                     "e_final": st.ev.summary.get("e_final"),
                     "peak_ratio": st.ev.summary.get("peak_ratio"),
                     "monotone": st.ev.summary.get("monotone"), "trial": st.ev.number,
                     "decision": st.decision, "run": st.ev.run})
    write_results(out, rows, layout.PATH)


