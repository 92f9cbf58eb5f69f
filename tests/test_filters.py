"""The learning filter Q: every design against scipy, every convention against a hand-written
pass, Q on any law, and bad filters as located spec errors (exit 2)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cli, write_spec
from scipy import signal

from ilcbench import api
from ilcbench.errors import SpecError
from ilcbench.laws.filters import LearningFilter
from ilcbench.spec.model import FilterSpec

H = 0.01
X = np.random.default_rng(0).normal(size=(200, 2)).cumsum(axis=0)


def q(**kw):
    return LearningFilter(FilterSpec(**kw), H, len(X))


def lfilter_pass(b, a, x, zero=False):
    zi = None if zero else signal.lfilter_zi(b, a)[:, None] * x[:1]
    return signal.lfilter(b, a, x, axis=0) if zero else signal.lfilter(b, a, x, axis=0, zi=zi)[0]


@pytest.mark.parametrize("ends", ["odd", "even", "constant"])
def test_butterworth_zero_phase_is_filtfilt(ends):
    b, a = signal.butter(3, 5.0, fs=1 / H)
    got = q(cutoff=5.0, order=3, ends=ends)(X)
    np.testing.assert_allclose(got, signal.filtfilt(b, a, X, axis=0, padtype=ends),
                               rtol=1e-10, atol=1e-10)


def test_gustafsson_and_causal():
    b, a = signal.butter(2, 8.0, fs=1 / H)
    np.testing.assert_allclose(q(cutoff=8.0, ends="gust")(X),
                               signal.filtfilt(b, a, X, axis=0, method="gust"), atol=1e-10)
    np.testing.assert_allclose(q(cutoff=8.0, phase="causal")(X), lfilter_pass(b, a, X),
                               atol=1e-10)
    np.testing.assert_allclose(q(cutoff=8.0, phase="causal", ends="none")(X),
                               lfilter_pass(b, a, X, zero=True), atol=1e-10)


def test_s_domain_designs_keep_the_zoh_delay():
    """c2d(1/(tau s + 1)) has b = [0, 1 - p]: the delay survives the conversion to sections
    (scipy's tf2sos alone drops it), and Tustin is the bilinear transform."""
    for sampling, method in (("zoh", "zoh"), ("tustin", "bilinear")):
        bd, a, _ = signal.cont2discrete(([1.0], [0.05, 1.0]), H, method=method)
        b = np.squeeze(bd)
        f = q(s={"num": [1.0], "den": [0.05, 1.0]}, sampling=sampling, phase="causal",
              ends="none")
        np.testing.assert_allclose(f(X), lfilter_pass(b, a, X, zero=True), atol=1e-12)


def test_backward_forward_with_zero_state_is_il2s_lsim_zerophase():
    b, a = [0.0, 0.3], [1.0, -0.7]
    f = q(b=b, a=a, convention="backward_forward", ends="none")
    first = lfilter_pass(b, a, X[::-1], zero=True)
    np.testing.assert_allclose(f(X), lfilter_pass(b, a, first[::-1], zero=True), atol=1e-12)
    g = q(b=b, a=a, convention="forward_backward", ends="none")
    first = lfilter_pass(b, a, X, zero=True)
    np.testing.assert_allclose(g(X), lfilter_pass(b, a, first[::-1], zero=True)[::-1],
                               atol=1e-12)


def test_sos_fir_and_discrete_agree():
    sos = signal.butter(4, 6.0, fs=1 / H, output="sos")
    b, a = signal.sos2tf(sos)
    np.testing.assert_allclose(q(sos=sos.tolist())(X), q(b=b.tolist(), a=a.tolist())(X),
                               atol=1e-9)
    taps = signal.firwin(11, 10.0, fs=1 / H)
    np.testing.assert_allclose(q(fir=taps.tolist(), phase="causal", ends="none")(X),
                               signal.lfilter(taps, [1.0], X, axis=0), atol=1e-12)
    w = np.linspace(1, 300, 50)
    _, Hb = signal.freqz(b, a, worN=w * H)
    np.testing.assert_allclose(q(sos=sos.tolist()).response(w), np.abs(Hb) ** 2, atol=1e-9)


def test_sections_are_better_conditioned_than_b_a():
    """Order 8 at 0.04 of Nyquist: a 1e-15 relative change of the input moves the (b, a)
    result visibly and the sections' result at round-off."""
    b, a = signal.butter(8, 2.0, fs=100.0)
    x = np.sin(np.linspace(0, 3, 101))[:, None]
    dx = x * (1 + 1e-15)
    f = LearningFilter(FilterSpec(cutoff=2.0, order=8, ends="even"), 0.01, 101)
    sos_change = np.max(np.abs(f(dx) - f(x)))
    ba_change = np.max(np.abs(signal.filtfilt(b, a, dx, axis=0, padtype="even")
                              - signal.filtfilt(b, a, x, axis=0, padtype="even")))
    assert sos_change < 1e-12 and sos_change < ba_change / 100


TF = """
name: tf
plant: {kind: transfer_function, num: [12047.2], den: [1.0, 45.8, 1694.6, 12047.2], h: 0.01}
reference: {kind: expression, position: ["sin(pi*t)**2"]}
grid: {T: 0.5, h: 0.01}
law: {kind: one_step, gains: {L: 1.0}, filter: {cutoff: 8.0, ends: even}}
iterations: 3
stop: {divergence: null}
"""


def test_q_on_any_law_is_q_filtered(tmp_path):
    """A filter on the P-type law (one_step, lookahead 1) is Q-filtered ILC with lookahead 1;
    and on a paper's law (Wang's anticipatory) it runs and is linear for the lifted check."""
    one = api.simulate(write_spec(tmp_path, TF))
    qf = api.simulate(write_spec(tmp_path, TF.replace("kind: one_step", "kind: q_filtered"),
                                 "q.yaml"))
    np.testing.assert_array_equal(one.columns["max_error"], qf.columns["max_error"])
    plain = api.simulate(write_spec(tmp_path, TF.replace(", filter: {cutoff: 8.0, ends: even}",
                                                         ""), "p.yaml"))
    assert one.columns["max_error"][-1] != plain.columns["max_error"][-1]
    assert "frequency" in one.condition.details


@pytest.mark.parametrize("bad, field, words", [
    ("{s: {num: [1.0], den: [0.05, -1.0]}}", "law.filter.s", "Re(s) >= 0"),
    ("{s: {num: [1.0, 0.0, 0.0], den: [0.05, 1.0]}}", "law.filter.s", "improper"),
    ("{b: [0.5], a: [1.0, -1.5]}", "law.filter.a", "unstable"),
    ("{b: [0.5], a: [1.0, -0.5], h: 0.02}", "law.filter.h", "designed for h = 0.02"),
    ("{cutoff: 80.0}", "law.filter.cutoff", "Nyquist"),
    ("{cutoff: 5.0, b: [1.0]}", "law.filter", "exactly one design"),
    ("{sos: [[1.0, 0.0, 0.0]]}", "law.filter.sos", "rows of 6"),
    ("{cutoff: 5.0, order: 8}", "law.filter.ends", "needs more than"),
])
def test_bad_filters_are_located_spec_errors(tmp_path, bad, field, words):
    spec = TF.replace("{cutoff: 8.0, ends: even}", bad)
    if "order: 8" in bad:
        spec = spec.replace("T: 0.5", "T: 0.2")
    path = write_spec(tmp_path, spec)
    with pytest.raises(SpecError) as info:
        api.validate(path)
    text = "\n".join(info.value.problems)
    assert f"{field}:" in text and words in text, text
    assert cli("validate", str(path)).returncode == 2


def _scipy_filter(f, x):
    """Q as scipy and numpy compute it: sosfilt passes (from the first sample's steady
    state, or from rest with ends: none) on numpy.pad's extension."""
    spec = f.spec

    def one(x):
        if spec.ends == "none":
            return signal.sosfilt(f.sos, x, axis=0)
        return signal.sosfilt(f.sos, x, axis=0, zi=f.zi[:, :, None] * x[:1][None])[0]

    if spec.phase == "causal":
        return one(x)
    n = f.padlen if spec.ends != "none" else 0
    if n:
        x = np.pad(x, [(n, n), (0, 0)], mode="edge") if spec.ends == "constant" else \
            np.pad(x, [(n, n), (0, 0)], mode="reflect", reflect_type=spec.ends)
    y = one(one(x[::-1])[::-1]) if spec.convention == "backward_forward" else \
        one(one(x)[::-1])[::-1]
    return y[n:len(y) - n] if n else y


@pytest.mark.parametrize("design", [{"cutoff": 3.0, "order": 4}, {"cutoff": 10.0, "order": 8},
                                    {"s": {"num": [1.0], "den": [0.05, 1.0]}},
                                    {"fir": [0.25, 0.5, 0.25]},
                                    {"b": [0.2, 0.3], "a": [1.0, -0.5]}])
def test_the_compiled_filter_is_scipys_bit_for_bit(design):
    """Q runs compiled (the same kernel in the per-iteration path and in compiled blocks):
    every phase, end handling and convention equals scipy's sosfilt on numpy's pad."""
    rng = np.random.default_rng(0)
    for phase in ("zero", "causal"):
        for ends in ("odd", "even", "constant", "none"):
            for convention in ("forward_backward", "backward_forward"):
                f = LearningFilter(FilterSpec(**design, phase=phase, ends=ends,
                                              convention=convention), 0.01, 201)
                x = rng.normal(size=(201, 2)).cumsum(axis=0)
                np.testing.assert_array_equal(f(x), _scipy_filter(f, x))
