"""The convergence Wang's theorems promise on the shipped configs, and Theorem 4's bounds."""

from __future__ import annotations

import numpy as np
import pytest

from ilcbench.rundir.reader import read_trials


def _u_change(path):
    u = read_trials(path / "trials.h5")["u"]
    return np.max(np.abs(np.diff(u[:, :-1, :], axis=0)), axis=(1, 2))  # u(N) is never applied


def test_sampled_data_anticipatory_converges(run):
    """Wang 2000 Theorem 3 at the sampling instants: the input reaches a fixed point of (42)
    and the position error falls by orders of magnitude within a few trials."""
    r = run("wang_anticipatory")
    e = r.max_errors
    assert r.status == "completed" and r.summary["condition"] == pytest.approx(1 / 6)
    assert e[0] == pytest.approx(np.pi / 2)            # u0 = 0: the link never moves
    assert e[5] < 1e-2 * e[0]                           # "converges nicely ... a few times"
    assert e[-1] < 2e-3 * e[0]
    du = _u_change(r.path)
    assert du[-1] < 1e-8 * du[0]                        # u_i approaches a fixed point
    assert np.all(np.diff(du[-10:]) < 0)
    # with one input held per sample and two outputs, the fixed point zeroes
    # l2 e_theta(k+1) + l1 e_omega(k+1), not each error: the floor is that of the hold
    trials = read_trials(r.path / "trials.h5")
    e_last = trials["e"][-1]
    combined = np.abs(e_last[1:] @ [2.0, 2.0])
    assert combined.max() < 1e-4 * np.abs(e_last[1:, 0]).max()


def test_one_step_discrete_converges_to_zero(run):
    """Wang 1998 Theorem, no noise: e -> 0 (to round-off) on the Euler-discretised link."""
    r = run("wang_discrete")
    e = r.max_errors
    assert r.status == "completed" and r.summary["monotone"]
    assert e[10] < 1e-5 * e[0]
    assert e[-1] < 1e-13
    assert _u_change(r.path)[-1] < 1e-12


def test_discrete_plant_is_the_euler_map_of_21(run):
    """x(k+1) = x(k) + Delta (f(x(k)) + B u(k)) exactly, with f, B of Wang 1998 (21)/(24)."""
    r = run("wang_discrete", "iterations=1")
    d = read_trials(r.path / "trials.h5")
    x, u = d["x"][1], d["u"][1, :, 0]
    p = {"Jm": 4.0e-3, "Bm": 0.23, "Jl": 0.80, "Bl": 2.0, "M": 2.0, "l": 0.20, "g": 9.81,
         "n": 10.0}
    J = p["Jm"] + p["Jl"] / p["n"] ** 2
    Bt = p["Bm"] + p["Bl"] / p["n"] ** 2
    D = 0.05
    x1 = x[:-1, 0] + D * x[:-1, 1]
    x2 = x[:-1, 1] + D / J * (-Bt * x[:-1, 1] - p["M"] * p["g"] * p["l"] / p["n"]
                             * np.sin(x[:-1, 0] / p["n"]) + u[:-1])
    np.testing.assert_allclose(x[1:, 0], x1, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(x[1:, 1], x2, rtol=1e-13, atol=1e-12)


def test_theorem_4_error_bound_grows_with_the_noise(run):
    """Disturbance, output noise and reset error scaled together: the error settles to a
    bound that grows (about linearly) with their level (Wang 2000 Theorem 4)."""
    floors = []
    for s in (0.25, 0.5, 1.0, 2.0):
        r = run("wang_anticipatory_noisy", f"noise.disturbance.bound=[0,{10 * s}]",
                f"noise.output.bound=[{1e-3 * s},{1e-2 * s}]",
                f"noise.reset.bound=[{1e-2 * s},0]", "iterations=40")
        e = r.max_errors
        assert e[-20:].max() < 0.2 * e[0]          # it still learns
        floors.append(e[-20:].mean())
    floors = np.array(floors)
    assert np.all(np.diff(floors) > 0), floors
    ratios = floors[1:] / floors[:-1]
    assert np.all((ratios > 1.5) & (ratios < 2.5)), ratios   # doubling the noise ~doubles it


def test_noise_is_seeded_and_fresh_or_fixed(run):
    a = run("wang_anticipatory_noisy", "iterations=2")
    b = run("wang_anticipatory_noisy", "iterations=2", "seed=2")
    c = run("wang_anticipatory_noisy", "iterations=2", "noise.output.mode=fixed",
            "noise.disturbance.mode=fixed", "noise.reset.mode=fixed")
    ya, yb = read_trials(a.path / "trials.h5")["x"], read_trials(b.path / "trials.h5")["x"]
    assert not np.array_equal(ya, yb)
    xc = read_trials(c.path / "trials.h5")["x"]
    assert xc[0, 0, 0] == xc[1, 0, 0] == xc[2, 0, 0]        # same reset error every trial
    assert ya[0, 0, 0] != ya[1, 0, 0]                        # fresh draws
    assert np.max(np.abs(xc[:, 0, 0])) <= 1e-2
