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
