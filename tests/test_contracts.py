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

PLANT_SPECS = {
    "single_link": {"plant": {"kind": "single_link"},
                    "reference": {"kind": "wang_single_link"}, "grid": {"T": 1.0, "h": 0.05},
                    "integrator": {"substeps": 5}},
    "single_link_discrete": {"plant": {"kind": "single_link_discrete"},
                             "reference": {"kind": "wang_single_link", "rate": "euler"},
                             "grid": {"T": 1.0, "h": 0.05}},
    "scara": {"plant": {"kind": "scara"}, "reference": {"kind": "delchev"},
              "grid": {"T": 1.0, "h": 0.01}},
    "linear": {"plant": {"kind": "linear", "time": "discrete", "A": [[0.6, 0.1], [-0.1, 0.6]],
                         "B": [[0.2], [0.1]], "C": [[1.0, 0.0]]},
               "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
               "grid": {"T": 1.0, "h": 0.05}},
    "transfer_function": {"plant": {"kind": "transfer_function", "num": [25.0],
                                    "den": [1.0, 7.0, 25.0], "h": 0.05,
                                    "controller": {"num": [2.0, 1.0], "den": [0.1, 1.0]}},
                          "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
                          "grid": {"T": 1.0, "h": 0.05}},
    "state_space": {"plant": {"kind": "state_space", "A": [[0.0, 1.0], [-4.0, -1.0]],
                              "B": [[0.0], [1.0]], "C": [[1.0, 0.0]], "h": 0.05},
                    "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
                    "grid": {"T": 1.0, "h": 0.05}},
}
LAW_FIELDS = {
    "p_type": {"gains": {"L": 0.1}}, "d_type": {"gains": {"L": 0.001}},
    "numerical_d": {"gains": {"L": 0.001}}, "pd_type": {"gains": {"lp": 0.1, "ld": 0.001}},
    "anticipatory": {"gains": {"L": 0.1}, "delta": 0.1}, "sampled_data": {"gains": {"L": 0.1}},
    "one_step": {"gains": {"L": 0.1}}, "model_based_pdp": {"gains": {"lp": 1.0, "lv": 1.0}},
    "q_filtered": {"gains": {"L": 0.5}, "filter": {"cutoff": 3.0}},
    "norm_optimal": {"weights": {"change": 0.1}}, "gradient": {"beta": 1.0},
    "model_free_gradient": {"beta": 1.0},
    "inverse_model": {"alpha": 0.5, "filter": {"cutoff": 3.0}},
}


def test_every_registered_law_and_plant_is_covered():
    assert set(LAWS) == set(LAW_FIELDS) and set(PLANTS) == set(PLANT_SPECS)


@pytest.mark.parametrize("plant", sorted(PLANT_SPECS))
@pytest.mark.parametrize("law", sorted(LAW_FIELDS))
def test_law_on_plant_runs_or_is_refused_at_build_time(plant, law):
    """Gymnasium style: every combination either runs a short experiment (with a condition
    verdict) or is refused as a spec error; never an internal error."""
    spec = {"name": f"{law}-on-{plant}", "iterations": 2, **PLANT_SPECS[plant],
            "law": {"kind": law, **LAW_FIELDS[law]}}
    try:
        res = ilcbench.simulate(spec)
    except SpecError as exc:
        assert all(": " in p for p in exc.problems)
        return
    assert res.status in ("completed", "diverged"), res.message
    assert isinstance(res.condition, Condition) and res.condition.verdict in VERDICTS
    assert res.condition.verdict != "not applicable" or res.condition.reason
    assert res.summary["condition_verdict"] == res.condition.verdict


def test_model_based_pdp_on_a_one_joint_plant_has_a_condition():
    """Defect 3: Delchev's (11) on a plant that is not a two-joint arm."""
    spec = {"name": "pdp-link", "iterations": 2, **PLANT_SPECS["single_link"],
            "law": {"kind": "model_based_pdp", "gains": {"lp": 1.0, "lv": 1.0}}}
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
