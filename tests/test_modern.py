"""Plants as control engineers write them and the modern laws: each against an independent
computation (scipy's cont2discrete and freqz, numpy's lifted matrices, hand-written updates)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import config, write_spec
from scipy import signal

from ilcbench import api

TF = """
name: tf
plant:
  kind: transfer_function
  num: [12047.2]
  den: [1.0, 45.8, 1694.6, 12047.2]
  h: 0.01
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 0.5, h: 0.01}
law: {kind: one_step, gains: {L: 1.0}}
iterations: 4
stop: {divergence: null}
"""


def _lifted_prediction(exp, iterations):
    """e on samples 1..N from the lifted matrices, iterated: u_{k+1} = M u_k + K e_k with the
    input the loop applies at sample N (held: u_{N-1})."""
    from ilcbench.analysis import lifted_iteration

    N, nu = exp.engine.N, exp.plant.nu
    P = exp.plant.lifted(N, exp.engine.h)
    M, K = lifted_iteration(exp.law, exp.plant, N, exp.engine.h, exp.t)
    u = np.zeros((N + 1) * nu)
    yd = exp.yd[1:].ravel()
    out = []
    for _ in range(iterations + 1):
        e = yd - P @ u[:N * nu]
        out.append(np.max(np.abs(e)))
        u = M @ u + K @ e
        u[N * nu:] = u[(N - 1) * nu:N * nu]          # the held input at t = T
    return np.array(out)


def test_transfer_function_is_sampled_like_scipy(tmp_path):
    exp = api.validate(write_spec(tmp_path, TF))
    num, den = [12047.2], [1.0, 45.8, 1694.6, 12047.2]
    A, B, C, D, _ = signal.cont2discrete(signal.tf2ss(num, den), 0.01, method="zoh")
    p = exp.plant
    # realisations differ; the Markov parameters (the lifted map) do not
    mk = [float((C @ np.linalg.matrix_power(A, k) @ B)[0, 0]) for k in range(20)]
    ours = p.lifted(20, 0.01)[:, 0]
    np.testing.assert_allclose(ours, mk, rtol=1e-9, atol=1e-14)
    # frequency response against scipy.signal.freqz of the sampled transfer function
    bd, ad = signal.ss2tf(A, B, C, D)
    w = np.linspace(1, 300, 50)
    _, H = signal.freqz(bd[0], ad, worN=w * 0.01)
    np.testing.assert_allclose(p.frequency_response(w, 0.01)[:, 0, 0], H, rtol=1e-8)


@pytest.mark.filterwarnings("ignore:Badly conditioned")
@pytest.mark.parametrize("method", ["zoh", "tustin", "foh"])
def test_transfer_functions_are_realised_as_python_control_realises_them(method):
    """plants.lti samples and realises as python-control 0.10 does (control.tf, control.ss,
    control.sample_system; it is not imported at run time): the same matrices bit for bit,
    for transfer functions with leading zeros, a zero numerator, a gain, a pure integrator,
    a MIMO matrix and closed loops, and a run of the shipped transfer-function configs never
    imports python-control."""
    import subprocess
    import sys

    import control

    from ilcbench.plants import lti

    def theirs(num, den, h):
        tf = control.tf(num, den)
        ss = control.ss(tf if h is None else control.sample_system(tf, h, method))
        return ss.A, ss.B, ss.C, ss.D

    cases = [([12047.2], [1.0, 45.8, 1694.6, 12047.2]), ([0.0, 0.0, 2.0, 1.0], [1.0, 3.0, 2.0]),
             ([0.0], [1.0, 2.0]), ([3.0], [2.0]), ([1.0], [1.0, 0.0]), ([2.0, 1.0], [0.1, 1.0]),
             ([1.0, 0.5, 0.25], [0.0, 1.0, 1.5, 0.5]), ([5.0, 1.0, 4.0], [1.0, 2.0, 6.0])]
    for num, den in cases:
        for h in (None, 0.01, 0.2):
            mine = lti._state_space(num, den, h, method)
            for a, b in zip(mine, theirs(num, den, h), strict=True):
                assert a.shape == b.shape and np.array_equal(a, b), (num, den, h)
    A, B = [[0.0, 1.0], [-4.0, -1.0]], [[0.0], [1.0]]
    d = control.sample_system(control.ss(A, B, [[1.0, 0.0]], [[0.0]]), 0.05, method)
    for a, b in zip(lti._sampled_ss(A, B, [[1.0, 0.0]], [[0.0]], 0.05, method),
                    (d.A, d.B, d.C, d.D), strict=True):
        assert np.array_equal(a, b)
    mimo = lti.realise([[[1.0], [2.0, 1.0]], [[0.0], [1.0]]],
                       [[[1.0, 1.0], [1.0, 3.0]], [[1.0], [1.0, 0.5, 2.0]]], 0.01, method)
    assert [m.shape for m in mimo] == [(4, 4), (4, 2), (2, 4), (2, 2)]
    code = ("import sys\nfrom ilcbench import runner\n"
            "for name in ('learning_transient', 'learning_transient_q', 'servo_two_mass'):\n"
            "    runner.prepare(f'configs/{name}.yaml')\n"
            "print([m for m in ('control', 'matplotlib') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=config("linear_discrete").parent.parent)
    assert out.stdout.strip() == "[]", out.stderr


def test_a_sampled_plant_is_read_back_from_the_cache_without_scipy_signal(tmp_path):
    """A transfer-function or state-space plant's matrices are memoised on disk
    (ilcbench.memo.on_disk): a later process reads them back, the same bits, without
    importing scipy.signal; a damaged cache file is computed again and rewritten, and
    another plant gets an entry of its own."""
    import os
    import subprocess
    import sys

    code = ("import hashlib, sys\nfrom ilcbench import runner\n"
            "p = runner.prepare(sys.argv[1], sys.argv[2:]).plant\n"
            "h = hashlib.sha256()\n"
            "for m in (p.A, p.B, p.C, p.D, p.Am, p.Bm, p.Cm, p.Dm, p.Br):\n"
            "    h.update(b'-' if m is None else m.tobytes() + str(m.shape).encode())\n"
            "print('scipy.signal' in sys.modules, h.hexdigest())")
    env = os.environ | {"ILCBENCH_CACHE": str(tmp_path)}

    def build(name, *overrides):
        out = subprocess.run([sys.executable, "-c", code, str(config(name)), *overrides],
                             capture_output=True, text=True, env=env,
                             cwd=config(name).parent.parent)
        assert out.returncode == 0, out.stderr
        imported, digest = out.stdout.split()
        return imported == "True", digest

    loop = "plant.controller={num: [2.0, 1.0], den: [0.1, 1.0]}"      # with B_r
    state_space = ("plant={kind: state_space, A: [[0, 1], [-4, -1]], B: [[0], [1]], "
                   "C: [[1, 0]], h: 0.01}")
    for overrides in ([loop], [state_space], []):
        computed, digest = build("learning_transient", *overrides)
        assert computed and build("learning_transient", *overrides) == (False, digest)
    entries = sorted((tmp_path / "sampled").glob("*.npz"))
    assert len(entries) == 3
    for entry in entries:
        entry.write_bytes(b"not an npz")
    assert build("learning_transient") == (True, digest)
    assert build("learning_transient") == (False, digest)
    other = build("learning_transient", "plant.den=[1.0, 45.8, 1694.6, 12000.0]")
    assert other[0] and other[1] != digest
    assert len(list((tmp_path / "sampled").glob("*.npz"))) == 4
    assert not list((tmp_path / "sampled").glob(".*"))      # no temporary file left


def test_a_state_space_plant_is_held_like_scipy_and_imports_no_scipy_signal():
    """plants.linear.zero_order_hold is cont2discrete(method="zoh") bit for bit (any size,
    stable or not), and a run of a linear plant given by its matrices, discrete or
    continuous, never imports scipy.signal (half a second of every run and sweep plan)."""
    import subprocess
    import sys

    from ilcbench.plants.linear import zero_order_hold

    rng = np.random.default_rng(3)
    for n, m, h in ((1, 1, 0.01), (2, 1, 0.001), (4, 3, 0.05), (7, 2, 1.0)):
        A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
        ad, bd, _, _, _ = signal.cont2discrete((A, B, np.eye(n), np.zeros((n, m))), h,
                                               method="zoh")
        mine = zero_order_hold(A, B, h)
        assert np.array_equal(mine[0], ad) and np.array_equal(mine[1], bd)
    continuous = {"name": "c", "plant": {"kind": "linear", "time": "continuous",
                                         "A": [[0, 1], [-4, -0.4]], "B": [[0], [1]],
                                         "C": [[1, 0]]},
                  "reference": {"kind": "expression", "position": ["sin(pi*t)**2"]},
                  "grid": {"T": 1.0, "h": 0.01}, "law": {"kind": "p_type",
                                                          "gains": {"L": 0.5}}}
    code = ("import sys\nfrom ilcbench import simulate\n"
            f"for spec in ('configs/linear_discrete.yaml', {continuous!r}):\n"
            "    r = simulate(spec, ['iterations=2'])\n"
            "    print(r.status, 'scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=config("linear_discrete").parent.parent)
    assert out.stdout.split("\n")[:2] == ["completed False"] * 2, out.stderr


def test_a_mimo_transfer_matrix_and_state_space(tmp_path):
    spec = write_spec(tmp_path, """
name: mimo
plant:
  kind: transfer_function
  num: [[[1.0], [0.5]], [[0.0], [2.0]]]
  den: [[[1.0, 1.0], [1.0, 2.0]], [[1.0, 1.0], [1.0, 3.0]]]
  h: 0.05
reference: {kind: expression, position: ["t", "0.5*t"]}
grid: {T: 1.0, h: 0.05}
law: {kind: one_step, gains: {L: [[10.0, 0.0], [0.0, 10.0]]}}
iterations: 2
""")
    p = api.validate(spec).plant
    assert (p.ny, p.nu) == (2, 2)
    first = p.lifted(1, 0.05)                    # C B: each element's first Markov parameter
    for (i, j), (n, d) in {(0, 0): ([1.0], [1, 1]), (0, 1): ([0.5], [1, 2]),
                           (1, 1): ([2.0], [1, 3])}.items():
        a, b, c, _, _ = signal.cont2discrete(signal.tf2ss(n, d), 0.05)
        assert first[i, j] == pytest.approx(float((c @ b)[0, 0]), rel=1e-9)
    assert first[1, 0] == 0.0
    ss = write_spec(tmp_path, """
name: ss
plant: {kind: state_space, A: [[0, 1], [-4, -1]], B: [[0], [1]], C: [[1, 0]], h: 0.01}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 1.0, h: 0.01}
law: {kind: one_step, gains: {L: 50.0}}
iterations: 2
""", "ss.yaml")
    q = api.validate(ss).plant
    a, b, c, _, _ = signal.cont2discrete(tuple(np.array(m, float) for m in (
        [[0, 1], [-4, -1]], [[0], [1]], [[1, 0]], [[0]])), 0.01)
    np.testing.assert_allclose(q.A, a, rtol=1e-10)
    np.testing.assert_allclose(q.B, b, rtol=1e-10, atol=1e-16)


def test_a_lifted_model_too_large_is_refused_before_it_is_built(tmp_path):
    from ilcbench.errors import SpecError

    long = TF.replace("grid: {T: 0.5, h: 0.01}", "grid: {T: 100.0, h: 0.01}")
    with pytest.raises(SpecError, match="10000 x 10000 matrix.*method: recursive"):
        api.validate(write_spec(tmp_path, long.replace(
            "law: {kind: one_step, gains: {L: 1.0}}", "law: {kind: norm_optimal, method: "
                                                      "lifted}")))
    # the recursive forms have no such limit (auto picks them past it)
    for law in ("{kind: norm_optimal}", "{kind: inverse_model, regularisation: 1e-4}"):
        api.validate(write_spec(tmp_path, long.replace(
            "law: {kind: one_step, gains: {L: 1.0}}", f"law: {law}"), "r.yaml"))
    # the gradient law needs no lifted matrix on a linear plant (its adjoint is O(N))
    api.validate(write_spec(tmp_path, long.replace(
        "law: {kind: one_step, gains: {L: 1.0}}", "law: {kind: gradient, beta: 1.0}"), "g.yaml"))


def test_the_plant_must_be_sampled_at_the_grid_step(tmp_path):
    from ilcbench.errors import SpecError

    with pytest.raises(SpecError, match="plant.h"):
        api.validate(write_spec(tmp_path, TF.replace("grid: {T: 0.5, h: 0.01}",
                                                     "grid: {T: 0.5, h: 0.02}")))


def test_a_closed_loop_with_pid_matches_python_control(tmp_path):
    import control

    pid = {"num": [0.5, 20.0, 40.0], "den": [0.01, 1.0, 0.0]}     # kd s + kp + ki/s, filtered
    for inject in ("input", "reference"):
        text = TF
        text = text.replace("  h: 0.01\n", f"  h: 0.01\n  controller: {{num: {pid['num']}, "
                            f"den: {pid['den']}}}\n  inject: {inject}\n", 1)
        exp = api.validate(write_spec(tmp_path, text, f"{inject}.yaml"))
        G = control.sample_system(control.tf([12047.2], [1.0, 45.8, 1694.6, 12047.2]), 0.01)
        K = control.sample_system(control.tf(pid["num"], pid["den"]), 0.01)
        loop = control.feedback(G, K) if inject == "input" else control.feedback(G * K, 1)
        r = api.simulate(exp.spec.to_dict(), ["iterations=0"])
        y = r.trials["y"][0][:, 0]
        t = exp.t
        _, y_r = control.forced_response(control.feedback(G * K, 1), t, exp.yd[:, 0])
        np.testing.assert_allclose(y, y_r, rtol=1e-7, atol=1e-10)   # u_ilc = 0: the loop
        # the lifted map seen by the law is the loop from u_ilc: its Markov parameters
        _, imp = control.impulse_response(loop, np.arange(6) * 0.01)
        np.testing.assert_allclose(exp.plant.lifted(5, 0.01)[:, 0], 0.01 * imp[1:6], rtol=1e-7,
                                   atol=1e-12)


@pytest.mark.parametrize("law", [
    "{kind: q_filtered, gains: {L: 0.8}, lookahead: 1}",
    "{kind: q_filtered, gains: {L: 0.8}, lookahead: 2, filter: {cutoff: 8, order: 2}}",
    "{kind: q_filtered, gains: {L: 0.8}, lookahead: 1, filter: {cutoff: 8, phase: causal}}",
    "{kind: norm_optimal, weights: {error: 1.0, change: 0.01}}",
    "{kind: norm_optimal, weights: {error: 1.0, change: 0.01, input: 0.001}}",
    "{kind: gradient, beta: 0.5}",
    "{kind: inverse_model, alpha: 0.5, filter: {cutoff: 10}}",
])
def test_simulated_errors_equal_the_lifted_prediction(tmp_path, law):
    text = TF.replace("law: {kind: one_step, gains: {L: 1.0}}", f"law: {law}")
    if "inverse" in law:        # a plant without sampling zeros: its inverse is stable
        text = text.replace("[12047.2]", "[5.0]").replace("[1.0, 45.8, 1694.6, 12047.2]",
                                                          "[1.0, 5.0]")
    exp = api.validate(write_spec(tmp_path, text))
    r = api.simulate(exp.spec.to_dict(), keep=False)
    np.testing.assert_allclose(r.max_errors, _lifted_prediction(exp, 4), rtol=1e-9,
                               atol=1e-12)


def test_each_update_by_hand(tmp_path):
    """One update of each law against a direct computation from its equation."""
    from ilcbench.simulation.measurement import Measured

    def law(text):
        spec = TF.replace("law: {kind: one_step, gains: {L: 1.0}}", f"law: {text}")
        return api.validate(write_spec(tmp_path, spec)).law

    rng = np.random.default_rng(0)
    base = law("{kind: gradient, beta: 0.3}")
    N = base.N
    u, e = rng.normal(size=(N + 1, 1)), rng.normal(size=(N + 1, 1))
    m = Measured(t=np.arange(N + 1) * 0.01, h=0.01, e=e, edot=0 * e, x=np.zeros((N + 1, 3)))
    P = base.P
    # gradient: u + beta P' e(1..N), by time reversal == by the lifted transpose
    np.testing.assert_allclose(base._update_impl(u, m)[:N, 0], u[:N, 0] + 0.3 * P.T @ e[1:, 0],
                               rtol=1e-10)
    # norm-optimal: the minimiser of J, by numpy's least squares on the stacked problem
    no = law("{kind: norm_optimal, weights: {error: 2.0, change: 0.05, input: 0.01}}")
    A = np.vstack([np.sqrt(2.0) * P, np.sqrt(0.05) * np.eye(N), np.sqrt(0.01) * np.eye(N)])
    b = np.concatenate([np.sqrt(2.0) * (e[1:, 0] + P @ u[:N, 0]), np.sqrt(0.05) * u[:N, 0],
                        np.zeros(N)])
    want = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(no._update_impl(u, m)[:N, 0], want, rtol=1e-8)
    ql = law("{kind: norm_optimal, form: ql, weights: {error: 2.0, change: 0.05, input: 0.01}}")
    np.testing.assert_allclose(ql._update_impl(u, m)[:N, 0], want, rtol=1e-8)
    # q-filtered: filtfilt(u + L e(t + l)), even ends
    qf = law("{kind: q_filtered, gains: {L: 0.7}, lookahead: 2, filter: {cutoff: 5, order: 3, "
             "ends: even}}")
    b_, a_ = signal.butter(3, 5, fs=100)
    shifted = e[np.minimum(np.arange(N + 1) + 2, N)]
    np.testing.assert_allclose(qf.learn(u, m), signal.filtfilt(
        b_, a_, u + 0.7 * shifted, axis=0, padtype="even"), rtol=1e-12)
    # inverse model, alpha = 1, no filter: the next input removes the error on y_d..y_N
    # (a first-order plant: the sampled third-order one has a zero outside the unit circle,
    # so its exact inverse is unstable)
    spec = TF.replace("law: {kind: one_step, gains: {L: 1.0}}", "law: {kind: inverse_model}")
    spec = spec.replace("[12047.2]", "[5.0]").replace("[1.0, 45.8, 1694.6, 12047.2]", "[1, 5]")
    inv = api.validate(write_spec(tmp_path, spec)).law
    m1 = Measured(t=m.t, h=0.01, e=e, edot=0 * e, x=np.zeros((N + 1, 1)))
    du = inv._update_impl(np.zeros_like(u), m1)[:N, 0]
    assert inv.d == 1
    np.testing.assert_allclose(inv.P @ du, e[1:, 0], rtol=1e-9, atol=1e-12)


def test_frequency_test_against_freqz_and_the_gradient_bound(tmp_path):
    exp = api.validate(config("learning_transient"))
    c = api.check(config("learning_transient"), plot_dir=tmp_path)
    f = c.details["frequency"]
    A, B, C, D = exp.plant.discrete(0.01)
    bd, ad = signal.ss2tf(A, B, C, D)
    w = np.linspace(0, np.pi / 0.01, 1025)[1:]
    _, G = signal.freqz(bd[0], ad, worN=w * 0.01)
    value = np.abs(1 - np.exp(1j * w * 0.01) * G)               # L(z) = z, Q = 1
    assert f["sup"] == pytest.approx(value.max(), rel=1e-9)
    fails = w[value >= 1] / (2 * np.pi)
    assert f["band_hz"] == pytest.approx([fails.min(), fails.max()])
    assert 1.9 < f["band_hz"][0] < 2.1 and f["band_hz"][1] == pytest.approx(50.0)
    assert (tmp_path / "learning_transient_frequency.png").stat().st_size > 10_000
    # the lifted numbers against numpy's SVD and eigenvalues of I - P Q
    P = exp.plant.lifted(exp.engine.N, 0.01)
    E = np.eye(exp.engine.N) - P @ np.diag(np.ones(exp.engine.N))
    assert c.details["norm"] == pytest.approx(np.linalg.svd(E, compute_uv=False)[0], rel=1e-9)
    assert c.details["spectral_radius"] == pytest.approx(np.abs(np.linalg.eigvals(E)).max())
    g = api.check(write_spec(tmp_path, TF.replace("law: {kind: one_step, gains: {L: 1.0}}",
                                                  "law: {kind: gradient, beta: 100.0}")))
    bound = g.details["bound"]
    sigma = np.linalg.svd(api.validate(write_spec(tmp_path, TF)).plant.lifted(50, 0.01),
                          compute_uv=False)[0]
    assert bound == pytest.approx(2 / sigma**2) and g.verdict == ("satisfied" if 100 < bound
                                                                    else "violated")


def test_the_learning_transient_and_its_cure():
    """Shortened horizon: the unfiltered law's error falls, then grows by orders of magnitude;
    the Q-filtered law settles at a floor and stays there."""
    raw = api.simulate(config("learning_transient"), ["iterations=600",
                                                       "storage.trajectories=none"], keep=False)
    e = raw.max_errors
    low = int(np.argmin(e))
    assert low < 20 and e[low] < 0.1 * e[0]
    assert e[-1] > 1e6 * e[low]                      # tens of orders by 3000 (README)
    cure = api.simulate(config("learning_transient_q"), ["iterations=600",
                                                          "storage.trajectories=none"],
                        keep=False)
    c = cure.max_errors
    assert c.max() <= c[0] and c[-1] < 0.05 and abs(c[-1] - c[100]) < 1e-3 * c[0]
    assert api.check(config("learning_transient_q")).details["frequency"]["holds"]


def test_model_free_gradient_measures_the_adjoint_step(tmp_path):
    """Its probe experiments give exactly the model-based gradient step when the model is
    the plant; the probes are trials: counted, and stored like any other."""
    g = write_spec(tmp_path, TF.replace("law: {kind: one_step, gains: {L: 1.0}}",
                                        "law: {kind: gradient, beta: 0.5}"), "g.yaml")
    mf = write_spec(tmp_path, TF.replace("law: {kind: one_step, gains: {L: 1.0}}",
                                         "law: {kind: model_free_gradient, beta: 0.5, "
                                         "probe_scale: 0.1}"), "m.yaml")
    a = api.simulate(g, keep=False)
    b = api.run(mf, [], out=tmp_path / "run", plots=False)
    np.testing.assert_allclose(b.max_errors, a.max_errors, rtol=1e-9)
    assert b.summary["probe_trials"] == 4 and b.summary["trials"] == 5 + 4
    import h5py
    import pandas as pd

    probes = pd.read_csv(tmp_path / "run" / "probes.csv")
    assert list(probes["iteration"]) == [0, 1, 2, 3] and list(probes["probe"]) == [1] * 4
    with h5py.File(tmp_path / "run" / "probes.h5") as f:
        assert f["iterations/u"].shape[0] == 4
        u0 = f["iterations/u"][0][:, 0]
    with h5py.File(tmp_path / "run" / "trials.h5") as f:
        e0 = f["iterations/e"][0][:, 0]
    np.testing.assert_allclose(u0[:-1], 0.1 * e0[1:][::-1])      # u_0 + gamma J e_0


def test_the_servo_comparison_table():
    """The README's servo table: every law monotone under 30 % load-inertia mismatch, and
    ordered after 10 iterations: norm-optimal < inverse-model < Q-filtered < P-type."""
    import yaml

    cfg = config("servo_two_mass")
    laws = yaml.safe_load(cfg.read_text())["sweep"]["grid"]["law"]
    e10 = {}
    for law in laws:
        r = api.simulate(cfg, [f"law={yaml.safe_dump(law, default_flow_style=True).strip()}"],
                         keep=False)
        assert r.status == "completed" and r.summary["monotone"], law["kind"]
        e10[law["kind"]] = r.max_errors[10]
    assert e10["norm_optimal"] < e10["inverse_model"] < e10["q_filtered"] < e10["one_step"]
    assert e10["gradient"] == pytest.approx(e10["model_free_gradient"], rel=0.1)


def test_a_nonlinear_plant_linearised_along_the_reference(tmp_path):
    """The one-step law on Wang 1998's Euler-discretised link: the linearised lifted
    iteration I - Q P is lower triangular with diagonal 1 - L h g_x B, so its spectral
    radius is Wang's condition (4) along the reference, 1/6 here."""
    c = api.check(config("wang_discrete"))
    lin = c.details["linearised"]
    assert lin["spectral_radius"] == pytest.approx(c.value, rel=1e-6)
    assert lin["space"] == "input"                    # two outputs, one input
    r = api.simulate(config("wang_discrete"), keep=False)
    e = r.max_errors
    rate = np.exp(np.mean(np.log(e[3:10] / e[2:9])))   # before the round-off floor
    assert rate < 0.5 and lin["spectral_radius"] < 0.5


def test_the_report_shows_both_views(tmp_path):
    from conftest import cli

    r = cli("run", config("learning_transient"), "iterations=20", "--out", tmp_path / "r", "-q")
    assert r.returncode == 0, r.stderr
    r = cli("report", tmp_path / "r", "--out", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    page = (tmp_path / "rep" / "report.html").read_text()
    assert "frequency test sup|Q(1 - LG)|" in page and "spectral radius" in page


def test_model_based_laws_on_the_papers_link_use_its_linearisation():
    """norm-optimal and gradient ILC on Wang 2000's nonlinear link: the model is the plant
    linearised along the reference; both converge monotonically to the paper law's floor."""
    cfg = config("wang_anticipatory")
    exp = api.validate(cfg, ["law={kind: gradient, beta: 1.0}"])
    beta = 1.0 / np.linalg.norm(exp.law.P, 2) ** 2               # half the monotone bound
    for law in ("{kind: norm_optimal, weights: {error: 1.0, change: 1.0e-3}}",
                f"{{kind: gradient, beta: {beta}}}"):
        r = api.simulate(cfg, [f"law={law}", "iterations=30"], keep=False)
        assert r.status == "completed" and r.summary["monotone"], law
        assert r.max_errors[-1] < 2e-3
    from ilcbench.errors import SpecError

    with pytest.raises(SpecError, match="as many inputs as outputs"):
        api.validate(cfg, ["law={kind: inverse_model}"])


def test_the_new_laws_sweep_and_tune_like_the_papers(tmp_path):
    from ilcbench.campaign import executors
    from ilcbench.campaign import sweep as sw
    from ilcbench.campaign import tune as tn

    p = sw.plan(config("learning_transient_q"), ["law.filter.cutoff=1.5,2.0"],
                ["iterations=30", "storage.trajectories=none"])
    out = sw.run_sweep(p, tmp_path / "s", executor=executors.Inline())
    assert [r["status"] for r in out.rows] == ["completed", "completed"]
    setup = tn.Setup(base_text=config("learning_transient_q").read_text(),
                     base_name="lt", base_dir=str(config("learning_transient_q").parent),
                     overrides=["iterations=30", "storage.trajectories=none"],
                     space=["law.filter.cutoff=1:3"], trials=4, seed=0)
    result = tn.tune(setup, tmp_path / "t", executors.Inline())
    assert result.best_evaluations and result.reference.params == {"law.filter.cutoff": 2.0}
