"""`ilcbench session analyse` from data that is right: the plant's response measured from a
rehearsal's trials against the machine's true transfer function, the law's frequency test
on it against the same test on the true plant (computed here, independently of ilcbench:
the sampled delayed plant by matrix exponentials, Q and L from scipy's Butterworth), advice
only where it fails, and the response exported and checked."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import cli, config
from scipy import signal
from scipy.linalg import expm

from ilcbench.machine.measured import (
    check_frf,
    from_session,
    judged,
    measured_response,
    measured_test,
    read_frf,
    write_frf,
)
from ilcbench.machine.rehearse import rehearse

SPEC = config("machine_rehearsal")

# three rehearsals, none the shipped config: the machine's gain (+30 % instead of +10 %) and
# the filter's cutoff changed on the inverse-model law; a Q-filtered P-type law with a
# 20-sample lookahead (passes, 0.82); the same law with lookahead 1 (fails at ~1 Hz)
DESIGNS = {
    "inverse_gain_1.3_cutoff_8": ["plant.rehearsal.plant.num=[32.5]", "law.filter.cutoff=8"],
    "q_filtered_lookahead_20": ["law={kind: q_filtered, gains: {L: 0.5}, lookahead: 20, "
                                "filter: {cutoff: 3}}"],
    "q_filtered_lookahead_1": ["law={kind: q_filtered, gains: {L: 0.5}, lookahead: 1, "
                               "filter: {cutoff: 5}}"],
}
PASSING = ["inverse_gain_1.3_cutoff_8", "q_filtered_lookahead_20"]


def sampled(num, den, h: float, delay: float, hz: np.ndarray) -> np.ndarray:
    """G(e^{j 2 pi f h}) of num/den(s) behind a zero-order hold with an output transport
    delay 0 <= delay < h: y_k = C x(kh - delay) = C (e^{A(h - d)} x_{k-1} + Gamma(h - d)
    u_{k-1})."""
    A, B, C, _ = signal.tf2ss(num, den)
    n = len(A)

    def step(t):
        M = np.zeros((n + 1, n + 1))
        M[:n, :n], M[:n, n:] = A, B
        E = expm(M * t)
        return E[:n, :n], E[:n, n:]

    Ad, Bd = step(h)
    P1, G1 = step(h - delay)
    z = np.exp(2j * np.pi * np.asarray(hz) * h)
    return np.array([(C @ (P1 @ np.linalg.solve(zk * np.eye(n) - Ad, Bd) + G1))[0, 0] / zk
                     for zk in z])


def law_terms(law: dict, model, h: float, hz: np.ndarray):
    """(Q, L) of the two laws used here, from their definitions: Q a zero-phase Butterworth
    (|B|^2, order 2), L = alpha / G_model (inverse model) or L z^l (Q-filtered)."""
    sos = signal.butter(law["filter"].get("order", 2), law["filter"]["cutoff"], fs=1 / h,
                        output="sos")
    _, B = signal.sosfreqz(sos, worN=2 * np.pi * np.asarray(hz) * h)
    if law["kind"] == "inverse_model":
        return np.abs(B) ** 2, law["alpha"] / model(hz)
    z = np.exp(2j * np.pi * np.asarray(hz) * h)
    return np.abs(B) ** 2, law["gains"]["L"] * z ** law["lookahead"]


def the_truth(session):
    """The machine's true response (its plant, its delay less any the record removed) and the
    law's test on it over a fine grid: (G(hz), sup, at_hz)."""
    exp, spec = session.experiment, session.experiment.spec.to_dict()
    h, rs = exp.engine.h, spec["plant"]["rehearsal"]
    alignment = session.ledger()["trials"][-1]["alignment"]
    removed = alignment.get("lag") or 0.0
    if "delay_estimate" not in alignment:          # an older record removed the delay
        removed += alignment.get("delay", 0.0)
    delay = max(rs["delay"] - removed, 0.0)
    model = spec["plant"]["model"]

    def G(hz):
        return sampled(rs["plant"]["num"], rs["plant"]["den"], h, delay, hz)

    hz = np.linspace(0, 0.5 / h, 4097)[1:]
    Q, L = law_terms(spec["law"], lambda f: sampled(model["num"], model["den"], h, 0.0, f),
                     h, hz)
    value = np.abs(Q * (1 - L * G(hz)))
    return G, float(value.max()), float(hz[value.argmax()])


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("analyse")
    return {name: rehearse(SPEC, overrides, out=root / name)
            for name, overrides in DESIGNS.items()}


@pytest.fixture(scope="module")
def found(sessions):
    return {name: from_session(s) for name, s in sessions.items()}


@pytest.mark.parametrize("design", DESIGNS)
def test_the_measured_response_is_the_true_transfer_function_where_it_is_judged(
        sessions, found, design):
    r = found[design]["response"]
    G, _, _ = the_truth(sessions[design])
    ok = judged(r)
    true = G(r["hz"][ok])
    error = np.abs(r["G"][ok, 0, 0] - true) / np.abs(true)
    assert ok.sum() >= 4 and error.max() < 0.05, (r["hz"][ok], error)
    # the stated standard error is the size of the error (within a few of them)
    assert np.all(error <= 5 * r["std"][ok, 0, 0] / np.abs(true) + 0.005)
    # and where coherence is high the estimate is right whatever the judging says
    high = (r["coherence"][:, 0] >= 0.99) & (r["hz"] > 0)
    assert high.any()
    far = np.abs(r["G"][high, 0, 0] - G(r["hz"][high])) / np.abs(G(r["hz"][high]))
    assert far.max() < 0.05
    # frequencies not judged are reported as such, with the rule
    f = found[design]["frequency"]
    assert f["excluded"]["count"] == int(((r["hz"] > 0) & ~ok).sum()) > 0
    assert "not judged (coherence < 0.5" in f["summary"]


@pytest.mark.parametrize("design", DESIGNS)
def test_the_measured_verdict_is_the_true_plant_test(sessions, found, design):
    f = found[design]["frequency"]
    _, sup, at_hz = the_truth(sessions[design])
    assert abs(f["sup"] - sup) <= 0.2 * sup, (f["summary"], sup, at_hz)
    assert f["holds"] == (sup < 1)
    assert at_hz <= f["judged_hz"][1]                # the worst frequency is judged
    assert f["unresolved_hz"] is None                # and nowhere is the verdict left open


@pytest.mark.parametrize("design", PASSING)
def test_no_advice_when_the_measured_test_passes(found, design):
    f = found[design]["frequency"]
    assert f["holds"] and f["advice"] is None
    assert "lower" not in f["summary"] and "cutoff" not in f["summary"]


def test_advice_where_the_measured_test_fails_makes_it_pass(sessions, found):
    design = "q_filtered_lookahead_1"
    f, session = found[design]["frequency"], sessions[design]
    assert not f["holds"] and f["band_hz"][0] <= 1.1 <= f["band_hz"][1]
    assert "lower the learning filter's cutoff from 5 Hz to" in f["advice"]
    cutoff = float(f["advice"].split(" to ")[1].split(" Hz")[0])
    assert cutoff < 5
    # on the same measured response, the law with that cutoff passes ...
    from ilcbench.runner import prepare

    lowered = prepare(SPEC, DESIGNS[design] + [f"law.filter.cutoff={cutoff}"])
    r = found[design]["response"]
    again = measured_test(lowered, r["hz"], r["G"][:, 0, 0], judged(r))
    assert again["holds"] and again["advice"] is None
    # ... and on the true plant it is no worse than 1 at the frequencies judged
    spec = lowered.spec.to_dict()
    G, _, _ = the_truth(session)
    model = spec["plant"]["model"]
    hz = r["hz"][judged(r)]
    Q, L = law_terms(spec["law"], lambda x: sampled(model["num"], model["den"], 0.01, 0, x),
                     0.01, hz)
    assert np.max(np.abs(Q * (1 - L * G(hz)))) < 1.01


def test_the_response_is_exported_and_checked(sessions, found, tmp_path):
    design = "q_filtered_lookahead_20"
    session = sessions[design]
    out = tmp_path / "frf.csv"
    r = cli("session", "analyse", session.path, "--frf", out)
    assert r.returncode == 0, r.stderr
    assert "measured sup|Q(1 - LG)|" in r.stdout and "advice" not in r.stdout
    header = out.read_text().splitlines()[0]
    assert header == "frequency [Hz],real,imag,std,coherence"
    back = read_frf(out)
    np.testing.assert_allclose(back["G"], found[design]["response"]["G"], rtol=1e-12)
    r = cli("check", SPEC, *DESIGNS[design], "--frf", out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{found[design]['frequency']['sup']:.4g}" in r.stdout and "satisfied" in r.stdout
    # a failing one: exit 1, with the advice; and MATLAB's .mat the same
    design = "q_filtered_lookahead_1"
    mat = tmp_path / "frf.mat"
    write_frf(mat, found[design]["response"], sessions[design].experiment)
    r = cli("check", SPEC, *DESIGNS[design], "--frf", mat)
    assert r.returncode == 1 and "advice:    lower the learning filter's cutoff" in r.stdout
    got = check_frf(sessions[design].experiment, mat)
    assert got["sup"] == pytest.approx(found[design]["frequency"]["sup"], rel=1e-12)


def test_a_mimo_response_is_estimated_and_named_per_channel_pair(tmp_path):
    """Two inputs, two outputs, known FIR channels, random trial changes: every channel's
    estimate against its truth, and the CSV's columns by channel pair."""
    rng = np.random.default_rng(1)
    K, N, h = 8, 200, 0.01
    taps = {(i, j): 0.5 ** (1 + i + j) * 0.8 ** np.arange(30) for i in range(2)
            for j in range(2)}
    u = np.cumsum(rng.normal(0, 1, (K, N + 1, 2)), axis=0)
    y = np.zeros((K, N + 1, 2))
    for (i, j), g in taps.items():
        y[:, :, i] += np.array([np.convolve(u[k, :, j], g)[:N + 1] for k in range(K)])
    y += rng.normal(0, 1e-4, y.shape)
    r = measured_response(u, y, h)
    z = np.exp(-2j * np.pi * r["hz"] * h)
    for (i, j), g in taps.items():
        true = np.polyval(g[::-1], z)
        assert np.max(np.abs(r["G"][:, i, j] - true) / np.abs(true)) < 1e-2
    exp = SimpleNamespace(plant=SimpleNamespace(input_names=["u1", "u2"],
                                                output_names=["y1", "y2"]))
    header = write_frf(tmp_path / "mimo.csv", r, exp).read_text().splitlines()[0].split(",")
    assert header[:4] == ["frequency [Hz]", "real y1/u1", "imag y1/u1", "std y1/u1"]
    assert "coherence y2" in header and "imag y2/u2" in header
    with pytest.raises(ValueError, match="MIMO"):
        read_frf(tmp_path / "mimo.csv")


def test_ordinary_learning_data_give_a_well_conditioned_response_and_the_true_verdict():
    """A Q-filtered law learning on 2.4/((0.12s+1)(0.01s+1)) behind one sample of delay
    (h = 5 ms, noise 1e-3) from a model 2/(0.1s+1): the input changes are smooth and
    shrink, which full-length least squares could not use (DC 2.07 +- 1.43, nothing
    judged); the TC-kernel fit gets DC within its standard error and the law's verdict of
    the true plant (sup 0.955 at 3.4 Hz, computed here)."""
    from scipy.signal import cont2discrete, dlsim

    h, n, k = 0.005, 301, 8
    t = np.arange(n) * h
    num, den, *_ = cont2discrete(([2.4], np.polymul([0.12, 1], [0.01, 1])), h, "zoh")
    true = (np.r_[0.0, np.ravel(num)], np.r_[den, 0.0])              # z^-1 G(z)
    ref = 0.8 * np.sin(np.pi * t / 1.5) ** 2
    sos = signal.butter(2, 8.0, fs=1 / h, output="sos")
    rng = np.random.default_rng(3)
    u, us, ys = np.zeros(n), [], []
    for _ in range(k):
        y = dlsim((*true, h), u)[1][:, 0] + rng.normal(0, 1e-3, n)
        us.append(u.copy())
        ys.append(y)
        e = ref - y
        u = u + signal.sosfiltfilt(sos, 0.4 * np.r_[e[2:], e[-1], e[-1]])
    r = measured_response(np.array(us), np.array(ys), h)
    z = np.exp(2j * np.pi * r["hz"] * h)
    G = np.polyval(true[0], z) / np.polyval(true[1], z)
    assert abs(r["G"][0, 0, 0].real - 2.4) < max(3 * r["std"][0, 0, 0], 0.01)
    ok = judged(r)
    assert ok.sum() >= 3
    error = np.abs(r["G"][ok, 0, 0] - G[ok])
    assert np.all(error <= 4 * r["std"][ok, 0, 0] + 0.005 * np.abs(G[ok]))
    fine = np.linspace(0, 100, 4001)[1:]
    zf = np.exp(2j * np.pi * fine * h)
    Q, L = law_terms({"kind": "q_filtered", "filter": {"cutoff": 8.0},
                      "gains": {"L": 0.4}, "lookahead": 2}, None, h, fine)
    value = np.abs(Q * (1 - L * np.polyval(true[0], zf) / np.polyval(true[1], zf)))
    assert value.max() == pytest.approx(0.955, abs=0.002)
    Qm, Lm = law_terms({"kind": "q_filtered", "filter": {"cutoff": 8.0},
                        "gains": {"L": 0.4}, "lookahead": 2}, None, h, r["hz"][ok])
    measured = np.abs(Qm * (1 - Lm * r["G"][ok, 0, 0]))
    assert measured.max() == pytest.approx(value.max(), abs=0.03)


def test_a_response_with_nothing_to_judge_is_not_established_and_a_bad_file_unusable(
        sessions, found, tmp_path):
    design = "q_filtered_lookahead_20"
    bad = dict(found[design]["response"])
    bad["std"] = np.abs(bad["G"])                 # 100 % standard error everywhere
    out = write_frf(tmp_path / "vague.csv", bad, sessions[design].experiment)
    r = cli("check", SPEC, *DESIGNS[design], "--frf", out)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "not established: no frequency" in r.stdout and "internal error" not in r.stderr
    assert "verdict:   not established" in r.stdout
    (tmp_path / "junk.csv").write_text("frequency [Hz],real\n1,abc\n")
    r = cli("check", SPEC, "--frf", tmp_path / "junk.csv")
    assert r.returncode == 2 and "not a measured response" in r.stderr, r.stderr
    r = cli("check", SPEC, "--frf", tmp_path / "none.csv")
    assert r.returncode == 2 and "no such file" in r.stderr


def test_the_potential_names_its_trials_counts_a_rejected_one_and_leaves_out_an_outlier():
    from ilcbench.machine.measured import _session_potential

    rng = np.random.default_rng(0)
    exp = SimpleNamespace(tracked=[0], engine=SimpleNamespace(h=0.01))
    e = 0.1 * np.sin(np.linspace(0, 6, 101))[None, :, None] + rng.normal(0, 1e-3, (6, 101, 1))
    trials = [{"trial": i, "accepted": True, "input_sha256": f"in{i}", "rejected_why": ""}
              for i in range(6)]
    trials[4] |= {"accepted": False, "rejected_why": "repeat-test", "input_sha256": "in5"}
    rows = {i: i for i in range(6)}
    got = _session_potential(exp, trials, rows, e)
    assert got["trials_used"] == [4, 5]
    assert got["summary"].startswith("trials 4 (rejected: repeat-test), 5, of the same input")
    assert "a rejected trial counts" in got["summary"] and "(0-3) had other inputs" in got[
        "summary"]
    # three of the same input, one far off: left out, and said
    for t in trials[2:4]:
        t["input_sha256"] = "in5"
    e[3] += 0.05
    got = _session_potential(exp, trials, rows, e)
    assert got["trials_used"] == [2, 4, 5] and got["left_out"][0]["trial"] == 3
    assert "left out: trial 3 (an outlier" in got["summary"]
    trials = [t | {"input_sha256": f"x{t['trial']}"} for t in trials]
    assert "record two or more trials" in _session_potential(exp, trials, rows, e)["summary"]
