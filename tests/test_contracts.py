"""One contract per law (issue 9 part 2), checked over every registered law x plant."""

from __future__ import annotations

import pytest
from conftest import ROOT, cli, config

import ilcbench
from ilcbench import api
from ilcbench.analysis import VERDICTS, Condition
from ilcbench.errors import SpecError
from ilcbench.laws import LAWS
from ilcbench.plants import PLANTS


def example(law: str, plant: str, **extra) -> dict:
    """A short experiment of a registered law on a registered plant, from the examples the
    registrations declare (``Registry.register(name, example=...)``)."""
    return {"name": f"{law}-on-{plant}", "iterations": 2, **PLANTS.get(plant).example,
            "law": {"kind": law, **LAWS.get(law).example}, **extra}


# plants whose example needs a file built at test time (tests/test_machine.py builds an FMU)
BUILT = {"fmu"}
PAIRS = [(law, plant) for law in LAWS for plant in PLANTS if plant not in BUILT]


def test_every_registered_law_and_plant_declares_an_example():
    assert [k for k in LAWS if not isinstance(LAWS.get(k).example, dict)] == []
    assert [k for k in PLANTS if not isinstance(PLANTS.get(k).example, dict)] == sorted(BUILT)
    assert len(PAIRS) == len(list(LAWS)) * (len(list(PLANTS)) - len(BUILT)) >= 13 * 8


def _digest(res) -> str:
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for name in sorted(res.columns):
        h.update(np.asarray(res.columns[name], float).tobytes())
    for name in sorted(res.trials.data):
        h.update(np.ascontiguousarray(res.trials.data[name]).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("law, plant", PAIRS)
def test_law_on_plant_runs_or_is_refused_at_build_time(law, plant):
    """Gymnasium style: every combination either runs a short experiment (with a condition
    verdict) or is refused as a spec error; never an internal error. A run is bit-identical
    run again with the same seed (noise included); its numbers are finite and consistent:
    e0 is e_0^max, and on a linear plant where the lifted model is exact the simulated
    error obeys e_{k+1} = e_k - P (u_{k+1} - u_k) (the plant's own lifted matrix)."""
    import numpy as np

    spec = example(law, plant, noise={"output": {"bound": 1e-4}}, seed=7)
    try:
        res = ilcbench.simulate(spec)
    except SpecError as exc:
        assert all(": " in p for p in exc.problems)
        return
    assert res.status in ("completed", "diverged"), res.message
    assert isinstance(res.condition, Condition) and res.condition.verdict in VERDICTS
    assert res.condition.verdict != "not applicable" or res.condition.reason
    assert res.summary["condition_verdict"] == res.condition.verdict
    program = res.experiment.machine is not None       # trials run by a program: its own noise
    if not program:
        assert _digest(ilcbench.simulate(spec)) == _digest(res)     # same seed, same bits
        assert _digest(ilcbench.simulate(spec | {"seed": 8})) != _digest(res)  # noise matters
    m = res.max_errors
    assert np.all(np.isfinite(m)) and res.summary["e0"] == m[0]
    e = res.trials["e"]
    tracked = [res.info["output_channels"].index(c) for c in res.info["tracked_channels"]]
    assert m[0] == pytest.approx(np.linalg.norm(e[0][:, tracked], axis=1).max(), rel=1e-12)
    exp = res.experiment
    if exp.plant.linear and (exp.plant.time == "discrete" or exp.law.interpolation == "hold") \
            and not exp.plant.spec.model_dump().get("controller"):
        clean = res if program else ilcbench.simulate(example(law, plant))   # noise-free
        N = exp.engine.N
        P = exp.plant.lifted(N, exp.engine.h)
        u, e = clean.trials["u"], clean.trials["e"]
        for k in range(len(u) - 1):
            du = (u[k + 1][:N] - u[k][:N]).ravel()
            predicted = e[k][1:].ravel() - P @ du
            assert np.allclose(e[k + 1][1:].ravel(), predicted, rtol=1e-9, atol=1e-12)


def test_model_based_pdp_on_a_one_joint_plant_has_a_condition():
    """Defect 3: Delchev's (11) on a plant that is not a two-joint arm."""
    spec = example("model_based_pdp", "single_link")
    c = api.check(spec)
    J = 4.0e-3 + 0.80 / 100          # standard: Jm + Jl / n^2
    Jh = 3.5e-3 + 0.90 / 100         # estimated
    assert c.value == pytest.approx(abs(1 - Jh / J)) and c.verdict == "satisfied"
    assert ilcbench.simulate(spec).summary["condition"] == pytest.approx(c.value)


def test_model_based_pdp_on_a_plugin_plant_has_a_condition(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    c = api.check(ROOT / "examples" / "pendulum.yaml",
                  ["law={kind: model_based_pdp, gains: {lp: 1, lv: 1}}"])
    assert c.verdict == "satisfied" and 0 < c.value < 1          # m = 1.1 vs 1.0: 1/11


def test_a_law_breaking_the_contract_is_named(monkeypatch, run):
    monkeypatch.syspath_prepend(str(ROOT / "tests"))
    r = run("linear_discrete", "law.kind=_plugins:WrongShape", "iterations=3")
    assert r.status == "failed" and r.exit_code == 1
    assert "learning law '_plugins:WrongShape'" in r.message and "broke the contract" in \
        r.message and "(201, 1)" in r.message
    assert len(r.max_errors) == 1                      # iteration 0 is kept


def test_an_overflowing_update_is_divergence(run):
    r = run("linear_discrete", "law.gains.L=1e308", "stop.divergence=null", "iterations=5")
    assert r.status == "diverged" and "non-finite" in r.message


@pytest.mark.parametrize("name, extra, code", [
    ("delchev_pdp", [], 0),                                    # (11) satisfied
    ("wang_scara", [], 1),                                     # (43) = 1.011 in the box
    ("compare_noise_p_type", [], 1),                           # not applicable
    ("linear_discrete", ["plant.A=[[0.9,0.2],[-0.2,0.9]]", "plant.B=[[0.01],[0.1]]",
                         "law.gains.L=60"], 1),                # asymptotic only
    ("wang_discrete", ["law.gains.L=oops"], 2),                # bad spec
])
def test_check_exit_codes(tmp_path, name, extra, code):
    proc = cli("check", config(name), *extra, "--plot-dir", tmp_path)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr


def test_condition_is_memoised_across_feedback_noise_and_seed():
    from ilcbench import analysis

    analysis._MEMO.clear()
    a = api.prepare(config("wang_scara")).condition()
    b = api.prepare(config("wang_scara"), ["feedback.kp=10", "seed=3"]).condition()
    assert a is b
    c = api.prepare(config("wang_scara"), ["law.gains.L=[[30, 3, 0, 0], [0, 0, 20, 1]]"]) \
        .condition()
    assert c is not a and c.value != a.value
