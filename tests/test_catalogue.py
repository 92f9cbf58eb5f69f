"""Issue 3's science: lifted closed forms, Delchev's experiment and Fig. 4, every config,
every law's condition, references and plugins."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import CONFIGS, ROOT, cli, config

import ilcbench
from ilcbench import api
from ilcbench.errors import SpecError
from ilcbench.rundir.reader import read_trials

ALL_CONFIGS = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
# a machine's configs run as sessions (tests/test_machine.py), not as simulations
MACHINE_CONFIGS = [n for n in ALL_CONFIGS if "kind: external" in (CONFIGS / f"{n}.yaml")
                   .read_text()]
SIMULATED = [n for n in ALL_CONFIGS if n not in MACHINE_CONFIGS]


def test_machine_configs_validate_and_are_not_simulated():
    assert MACHINE_CONFIGS == ["machine_rehearsal"]
    for name in MACHINE_CONFIGS:
        assert api.validate(config(name)).machine is not None
        with pytest.raises(SpecError, match="ilcbench session start"):
            ilcbench.simulate(config(name))


@pytest.mark.parametrize("name", SIMULATED)
def test_every_config_runs_and_writes_a_run_directory(run, name):
    r = run(name, "iterations=2")
    assert r.status == "completed", r.message
    assert {f.name for f in r.path.iterdir()} >= {"spec.yaml", "meta.json", "trials.h5",
                                                  "metrics.csv", "summary.json"}
    # every law but P-type on a nonlinear plant has a condition of the papers to evaluate
    assert (r.summary["condition"] is None) == name.endswith("p_type")


@pytest.mark.parametrize("law, gains", [("one_step", "law.gains.L=3"),
                                        ("p_type", "law.gains.L=0.5"),
                                        ("sampled_data", "law.gains.L=3")])
def test_linear_plant_matches_lifted_closed_form(run, law, gains):
    """e_{i+1} = (I - P Q) e_i to round-off for a linear discrete plant and linear law."""
    r = run("linear_discrete", f"law.kind={law}", gains, "iterations=6")
    exp = api.prepare(r.path / "spec.yaml")
    from ilcbench.analysis import lifted_law

    N, h = exp.engine.N, exp.engine.h
    P = exp.plant.lifted(N, h)
    Q = lifted_law(exp.law, exp.plant, N, h, exp.t)
    E = np.eye(N) - P @ Q
    e = read_trials(r.path / "trials.h5")["e"][:, 1:, 0]     # e(1..N); e(0) is fixed by x0
    for i in range(len(e) - 1):
        np.testing.assert_allclose(e[i + 1], E @ e[i], rtol=0, atol=1e-12 * np.abs(e[0]).max())


def test_continuous_linear_sampled_data_matches_zoh_lifted_form(run, tmp_path):
    """A continuous plant under a held input: the exact ZOH lifted map, to RK4 accuracy."""
    r = run("linear_discrete", "plant.time=continuous", "plant.A=[[-2, 1], [-1, -2]]",
            "plant.B=[[0], [4]]", "law.kind=sampled_data", "law.gains.L=10",
            "integrator.substeps=20", "iterations=4")
    exp = api.prepare(r.path / "spec.yaml")
    from ilcbench.analysis import lifted_law

    N, h = exp.engine.N, exp.engine.h
    E = np.eye(N) - exp.plant.lifted(N, h) @ lifted_law(exp.law, exp.plant, N, h, exp.t)
    e = read_trials(r.path / "trials.h5")["e"][:, 1:, 0]
    for i in range(len(e) - 1):
        np.testing.assert_allclose(e[i + 1], E @ e[i], atol=1e-9)


def test_lifted_check_verdicts():
    ok = api.check(config("linear_discrete"))
    assert ok.verdict == "satisfied" and ok.details["norm"] == pytest.approx(0.650045, abs=1e-5)
    assert ok.details["spectral_radius"] == pytest.approx(0.4)
    growth = api.check(config("linear_discrete"), ["plant.A=[[0.9,0.2],[-0.2,0.9]]",
                                                   "plant.B=[[0.01],[0.1]]", "law.gains.L=60"])
    assert growth.verdict == "asymptotic only" and growth.details["norm"] > 30
    none = api.check(config("linear_discrete"), ["law.gains.L=12"])
    assert none.verdict == "violated"


def test_delchev_fig4_condition_curve(tmp_path):
    r = api.check(config("delchev_pdp"), plot_dir=tmp_path)
    z, v = np.array(r.details["curve"]["z"]), np.array(r.details["curve"]["value"])
    assert z[0] == -1 and z[-1] == 1 and np.all(v < 1)           # (11) holds on all of [-1, 1]
    assert r.value == pytest.approx(0.9332, abs=1e-4) and r.verdict == "satisfied"
    assert (tmp_path / "delchev_pdp_condition.png").stat().st_size > 10_000


def test_delchev_literal_reading_initial_error(run):
    """Kp = 1, Kv = 8: the literal Table 1 gives e_0^max = 0.08617 rad (paper: 0.06028)."""
    r = run("delchev_pdp", "iterations=0")
    assert r.max_errors[0] == pytest.approx(0.08617, abs=5e-6)


def test_delchev_matched_reading_reproduces_fig7b(run):
    """No Coulomb mismatch: e_0^max ~ 11 % below the paper's, then fast monotone decrease."""
    r = run("delchev_pdp_matched", "iterations=12")
    e = r.max_errors
    assert e[0] == pytest.approx(0.05337, abs=5e-5)
    assert 0.85 < e[0] / 0.06028 < 0.92
    assert r.summary["monotone"] and e[10] < 1e-6


def test_delchev_fig7a_large_lp_exceeds_initial_error(run):
    """Fig. 7a: 'for Lp = 4 and Lp = 8 [e_l^max] exceeds the initial error e_0^max'."""
    peaks = {lp: run("delchev_pdp_matched", f"law.gains.lp={lp}", "law.gains.lv=0",
                     "iterations=6").summary["peak_ratio"] for lp in (2, 8)}
    assert peaks[2] == 1.0 and peaks[8] > 2.0


def test_online_inertia_reading_runs_and_converges(run):
    r = run("delchev_pdp_matched", "law.inertia_at=current", "iterations=8")
    e = list(r.max_errors)
    assert e[-1] < 1e-3 * e[0]
    u = read_trials(r.path / "trials.h5")["u"]
    assert not np.allclose(u[1], u[2])    # the stored u is what was applied on line


def test_hold_versus_linear_interpolation_option(run):
    a = run("delchev_pdp_matched", "law.interpolation=hold", "iterations=3")
    b = run("delchev_pdp_matched", "law.interpolation=linear", "iterations=3")
    assert a.max_errors[0] == b.max_errors[0]   # u_0 = 0 either way
    assert a.max_errors[3] != b.max_errors[3]


def test_wang_scara_learns(run):
    r = run("wang_scara", "iterations=5")
    e = list(r.max_errors)
    assert e[-1] < 0.2 * e[0]
    assert [c for c in r.columns if c.startswith("max_")] == ["max_error", "max_q1", "max_q2"]


def test_wang_scara_reference_is_continuous_and_consistent():
    from ilcbench.references import REFERENCES

    cls = REFERENCES.get("wang_scara")
    ref = cls(cls.Spec(kind="wang_scara"))
    t = np.linspace(0, 8.74, 87401)
    p, v, a = ref.evaluate(t)
    step = np.abs(t - 600 / 244) < 2e-4          # the printed 0.15 vs 0.1512 rad/s step
    np.testing.assert_allclose(np.gradient(p[:, 0], t), v[:, 0], atol=2e-3)
    np.testing.assert_allclose(np.gradient(v[:, 0], t)[~step], a[~step, 0], atol=2e-3)
    assert p[0].tolist() == [0.5, 1.786] and np.all(v[:, 1] == -v[:, 0])
    jumps = np.abs(np.diff(v[:, 0]))
    assert np.max(jumps[~step[1:]]) < 2e-5 and np.max(jumps) == pytest.approx(1.2e-3, abs=1e-4)


def test_reference_kinds(tmp_path):
    from ilcbench.references import REFERENCES

    t = np.linspace(0, 2 * np.pi, 2001)
    d = REFERENCES.get("delchev")(REFERENCES.get("delchev").Spec(kind="delchev"))
    p, v, a = d.evaluate(t)
    np.testing.assert_allclose(p[:, 1], 0.5 - 0.5 * np.cos(t))
    np.testing.assert_allclose(np.gradient(p[:, 0], t)[1:-1], v[1:-1, 0], atol=1e-4)
    ex_cls = REFERENCES.get("expression")
    ex = ex_cls(ex_cls.Spec(kind="expression", position=["0.25 - 0.25*cos(2*t)", "t**2"]))
    pe, ve, ae = ex.evaluate(t)
    np.testing.assert_allclose(pe[:, 0], p[:, 0], atol=1e-15)
    np.testing.assert_allclose(ve[:, 0], v[:, 0], atol=1e-8)
    np.testing.assert_allclose(ae[:, 1], 2.0, atol=1e-3)
    csv = tmp_path / "ref.csv"
    tt = np.linspace(0, 2 * np.pi, 400)
    rows = (f"{a},{0.25 - 0.25 * np.cos(2 * a)},{0.5 - 0.5 * np.cos(a)}" for a in tt)
    csv.write_text("t,q1,q2\n" + "\n".join(rows))
    c_cls = REFERENCES.get("csv")
    c = c_cls(c_cls.Spec(kind="csv", file="ref.csv"), tmp_path)
    pc, vc, _ = c.evaluate(t)
    np.testing.assert_allclose(pc, p, atol=1e-6)
    np.testing.assert_allclose(vc, v, atol=1e-4)


def test_csv_reference_problems_name_the_file(tmp_path):
    spec = config("delchev_pdp").read_text().replace("kind: delchev", "kind: csv\n  file: nope.csv")
    path = tmp_path / "s.yaml"
    path.write_text(spec)
    from ilcbench.errors import SpecError

    with pytest.raises(SpecError, match=r"reference\.file: reference file '.*nope.csv' does not "
                                        r"exist"):
        api.prepare(path)


@pytest.mark.parametrize("law, extra", [
    ("sampled_data", []), ("one_step", []), ("anticipatory", ["law.delta=0.1"]),
    ("d_type", ["law.gains.L=[[0.0, 0.1]]"]), ("numerical_d", ["law.gains.L=[[0.0, 0.005]]"]),
    ("pd_type", ["law.gains={lp: [[2, 2]], ld: [[0, 0.1]]}"]), ("p_type", [])])
def test_check_covers_every_law(law, extra):
    r = api.check(config("wang_anticipatory"), [f"law.kind={law}", *extra])
    if law == "p_type":
        assert r.verdict == "not applicable" and "P-type" in r.reason
    else:
        assert r.verdict in ("satisfied", "violated") and r.value >= 0


def test_d_type_condition_by_hand():
    """||1 - l_omega g_x B|| with g_x B = 1/(n J) = 1/0.12 for the standard link."""
    r = api.check(config("wang_anticipatory"), ["law.kind=d_type", "law.gains.L=[[0.0, 0.1]]"])
    assert r.value == pytest.approx(abs(1 - 0.1 / 0.12))


def test_plugin_plant_from_examples(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    r = api.run(ROOT / "examples" / "pendulum.yaml", ["iterations=5"], out=tmp_path / "p",
                plots=False)
    e = list(r.max_errors)
    assert r.status == "completed" and e[-1] < 0.3 * e[0] and r.summary["monotone"]
    sys.modules.pop("damped_pendulum", None)


def test_plugin_that_cannot_be_imported_is_a_spec_error(tmp_path):
    text = (ROOT / "examples" / "pendulum.yaml").read_text().replace(
        "damped_pendulum:DampedPendulum", "no_such_module:Plant")
    path = tmp_path / "p.yaml"
    path.write_text(text)
    proc = cli("validate", path)
    assert proc.returncode == 2
    assert "plant.kind: cannot import plugin module 'no_such_module'" in proc.stderr


def test_mechanical_only_feedback_on_linear_plant_is_refused(tmp_path):
    from ilcbench.errors import SpecError

    with pytest.raises(SpecError, match="feedback.kind: 'pd' feedback needs a mechanical plant"):
        api.prepare(config("linear_discrete"), ["feedback={kind: pd, kp: 1}"])


def test_check_json_and_plot(tmp_path):
    import json

    proc = cli("check", config("delchev_pdp"), "--json", "--plot-dir", tmp_path)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["verdict"] == "satisfied" and len(result["details"]["curve"]["z"]) == 401
    assert (tmp_path / "delchev_pdp_condition.png").exists()
    proc = cli("check", config("wang_scara"), "--box-position", "0", "--box-rate", "0")
    assert proc.returncode == 0 and "value:     0.987" in proc.stdout


def test_discrete_plant_reruns_from_its_resolved_spec(run):
    """The resolved spec records the integrator the discretisation fixes, and reruns."""
    a = run("wang_discrete", "iterations=2")
    assert "method: euler" in (a.path / "spec.yaml").read_text()
    b = run(a.path / "spec.yaml")
    assert list(a.max_errors) == list(b.max_errors)


@pytest.mark.parametrize("N, stalls", [(6260, True), (6265, False)])
def test_literal_delchev_stalls_when_the_reversal_falls_on_a_sample(run, N, stalls):
    """Literal Table 1, linear interpolation: a 2-cycle near 2.5e-3 when t = pi is a sample
    (even N), convergence to ~2e-5 otherwise; ``cycling`` in summary.json tells them apart."""
    r = run("delchev_pdp", "grid.h=null", f"grid.N={N}")
    assert r.summary["cycling"] is stalls
    assert (r.summary["e_final"] > 1e-3) is stalls
    if not stalls:
        assert r.summary["e_final"] < 3e-5


def test_plugin_with_plain_python_functions_is_a_spec_error(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "tests"))
    text = (ROOT / "examples" / "pendulum.yaml").read_text().replace(
        "damped_pendulum:DampedPendulum", "_plain_python_plant:Bad").replace(
        "model: estimated", "model: standard").replace("L: [[2.0, 1.0]]", "L: [[2.0]]")
    path = tmp_path / "p.yaml"
    path.write_text(text)
    from ilcbench.errors import SpecError

    with pytest.raises(SpecError, match=r"plant\.kind: '_plain_python_plant:Bad' inertia is a "
                                        r"plain Python function; decorate it"):
        api.prepare(path)


def test_a_reference_is_memoised_per_grid_read_only_but_a_file_is_read_again(tmp_path):
    """A sweep builds every combination: the reference on the samples is evaluated once per
    (reference, grid) and shared, read-only; a CSV file may be rewritten between runs, so it
    is read again."""
    a = api.prepare(config("delchev_pdp_matched"), ["law.gains.lp=1"])
    b = api.prepare(config("delchev_pdp_matched"), ["law.gains.lp=2"])
    assert a.pd[0] is b.pd[0] and not a.pd[0].flags.writeable
    c = api.prepare(config("delchev_pdp_matched"), ["grid.h=0.002"])
    assert c.pd[0] is not a.pd[0] and len(c.t) != len(a.t)
    spec = config("delchev_pdp").read_text().replace("kind: delchev",
                                                     "kind: csv\n  file: ref.csv")
    (tmp_path / "s.yaml").write_text(spec)
    tt = np.linspace(0, 2 * np.pi + 0.01, 400)
    built = []
    for scale in (1.0, 2.0):
        (tmp_path / "ref.csv").write_text("t,q1,q2\n" + "\n".join(
            f"{x},{scale * 0.1 * x},{scale * 0.2 * x}" for x in tt))
        built.append(api.prepare(tmp_path / "s.yaml").pd[0])
    np.testing.assert_allclose(built[1], 2 * built[0], atol=1e-12)
