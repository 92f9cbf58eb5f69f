"""The compiled kernel against scipy's solve_ivp on the same plant and input."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import config
from scipy.integrate import solve_ivp

from ilcbench.feedback import FEEDBACK
from ilcbench.laws.base import feedforward
from ilcbench.plants import PLANTS
from ilcbench.references import REFERENCES
from ilcbench.simulation.engine import Engine
from ilcbench.spec.model import Grid


def _engine(plant_kind, plant_opts, feedback_kind, fb_opts, ref_kind, T, h, substeps,
            interpolation):
    plant_cls = PLANTS.get(plant_kind)
    plant = plant_cls(plant_cls.Spec(kind=plant_kind, **plant_opts))
    fb_cls = FEEDBACK.get(feedback_kind)
    fb = fb_cls(fb_cls.Spec(kind=feedback_kind, **fb_opts), plant)
    ref_cls = REFERENCES.get(ref_kind)
    grid = Grid(T=T, h=h)
    ref = ref_cls(ref_cls.Spec(kind=ref_kind), None, grid.dt)
    eng = Engine(plant, fb, ref, grid, "rk4", substeps, interpolation, np.full(plant.nu, np.inf),
                 feedforward)
    return plant, ref, eng, grid


def _rhs_python(plant, fb_gains=None, ref=None, u_of_t=None):
    """A plain-Python right-hand side of the same closed loop, for solve_ivp."""
    n = plant.npos

    def f(t, x):
        u = np.array(u_of_t(t), float)
        if fb_gains is not None:  # computed torque, Delchev (3)
            pd, vd, ad = (a[0] for a in ref.evaluate(np.array([t])))
            A = np.array(plant.inertia(x, plant.p_model)).reshape(n, n)
            hv = np.array(plant.bias(x, plant.p_model))
            kp, kv = fb_gains[:n], fb_gains[n:]
            u = u + A @ (ad + kv * (vd - x[n:]) + kp * (pd - x[:n])) + hv
        A = np.array(plant.inertia(x, plant.p_true)).reshape(n, n)
        hv = np.array(plant.bias(x, plant.p_true))
        return np.concatenate([x[n:], np.linalg.solve(A, u - hv)])

    return f


def test_rk4_matches_solve_ivp_single_link():
    plant, ref, eng, grid = _engine("single_link", {}, "none", {}, "wang_single_link", 3.0, 0.05,
                                    20, "linear")
    t = np.arange(grid.n + 1) * grid.dt
    u = (1.5 * np.sin(2 * t) + 0.8)[:, None]      # a smooth input, linearly interpolated
    data = eng.run(u, np.zeros(2), np.zeros((grid.n, 2)))

    def u_of_t(s):
        return [np.interp(s, t, u[:, 0])]

    sol = solve_ivp(_rhs_python(plant, u_of_t=u_of_t), (0, 3.0), [0.0, 0.0], t_eval=t,
                    rtol=1e-11, atol=1e-12, max_step=grid.dt / 4)
    assert data.ok
    np.testing.assert_allclose(data.x, sol.y.T, rtol=0, atol=2e-7)
    # the recorded state derivative is the plant's own right-hand side at the samples
    f = _rhs_python(plant, u_of_t=u_of_t)
    expect = np.array([f(s, x) for s, x in zip(t[:-1], data.x[:-1], strict=True)])
    np.testing.assert_allclose(data.xdot[:-1], expect, atol=1e-9)


def test_rk4_matches_solve_ivp_scara_computed_torque():
    plant, ref, eng, grid = _engine("scara", {"friction": "tanh"}, "computed_torque",
                                    {"kp": 1.0, "kv": 8.0}, "delchev", 2 * np.pi, 1e-2, 4,
                                    "linear")
    t = np.arange(grid.n + 1) * grid.dt
    u = np.stack([0.05 * np.sin(t), 0.02 * np.cos(3 * t)], 1)
    data = eng.run(u, np.zeros(4), np.zeros((grid.n, 4)))

    def u_of_t(s):
        return [np.interp(s, t, u[:, 0]), np.interp(s, t, u[:, 1])]

    sol = solve_ivp(_rhs_python(plant, eng.gains, ref, u_of_t), (0, t[-1]), np.zeros(4),
                    t_eval=t, rtol=1e-11, atol=1e-12, max_step=grid.dt / 4)
    np.testing.assert_allclose(data.x, sol.y.T, rtol=0, atol=1e-7)


@pytest.mark.parametrize("plant_kind, fb_kind, fb_opts, ref_kind", [
    ("scara", "computed_torque", {"kp": 1.0, "kv": 8.0}, "delchev"),
    ("single_link", "pd", {"kp": 3.0, "kv": 1.0}, "wang_single_link")])
def test_the_kernel_with_its_sizes_fixed_is_the_general_one_bit_for_bit(plant_kind, fb_kind,
                                                                        fb_opts, ref_kind):
    """A plant whose state has a tuple view gets a kernel with its sizes bound as constants
    (``NX``, ``NU``: its loops unrolled); the general kernel, sizes read from the arrays,
    gives the same bits."""
    from ilcbench.jit import call, specialise
    from ilcbench.simulation import engine as eng_mod

    plant, ref, eng, grid = _engine(plant_kind, {}, fb_kind, fb_opts, ref_kind, 1.0, 1e-2, 2,
                                    "linear")
    t = np.arange(grid.n + 1) * grid.dt
    u = np.stack([0.05 * np.sin(t * (j + 1)) for j in range(plant.nu)], 1)
    fixed = eng.run(u, np.full(plant.nx, 0.01), np.zeros((grid.n, plant.nx)))
    assert "NX" in eng.kernel.py_func.__globals__ and \
        eng.kernel.py_func.__globals__["NX"] == plant.nx
    general = specialise(eng_mod.simulate, rhs=plant.rhs, fb=eng.feedback.kernel,
                         ff=feedforward, inertia=plant.inertia, bias=plant.bias,
                         state=eng_mod.STATE_VIEWS[plant.nx])
    assert general.py_func.__globals__["NX"] == 0
    n1 = grid.n + 1
    out = [np.empty((n1, w)) for w in (plant.nx, plant.nx, plant.nu, plant.nu)]
    call(general, eng.method, True, np.full(plant.nx, 0.01), eng.h, eng.substeps, u, eng.sat,
         eng.ref, np.zeros((grid.n, plant.nx)), plant.p_true, plant.p_model, eng.gains,
         eng.gear, *out)
    for mine, theirs in zip((fixed.x, fixed.xdot, fixed.u, fixed.u_fb), out, strict=True):
        assert np.array_equal(mine, theirs)


def test_rk4_is_fourth_order():
    """Halving the step divides the error by ~16."""
    errs = []
    for substeps in (2, 4, 8):
        plant, ref, eng, grid = _engine("single_link", {}, "none", {}, "wang_single_link", 3.0,
                                        0.05, substeps, "linear")
        t = np.arange(grid.n + 1) * grid.dt
        u = (1.5 * np.sin(2 * t) + 0.8)[:, None]
        errs.append(eng.run(u, np.zeros(2), np.zeros((grid.n, 2))).x[-1])
    ratio = np.abs(errs[0] - errs[2]) / np.abs(errs[1] - errs[2])
    assert np.all((ratio > 12) & (ratio < 22)), ratio


def _integrator(interpolation):
    """An engine for the plant x' = u (T = 1 s, h = 0.1 s, 3 RK4 steps per sample)."""
    from ilcbench.plants.linear import LinearSpec

    plant = PLANTS.get("linear")(LinearSpec(kind="linear", A=[[0.0]], B=[[1.0]], C=[[1.0]]))
    fb = FEEDBACK.get("none")(FEEDBACK.get("none").Spec(kind="none"), plant)
    ref = REFERENCES.get("expression")(REFERENCES.get("expression").Spec(
        kind="expression", position=["0*t"]), None, 0.1)
    return Engine(plant, fb, ref, Grid(T=1.0, h=0.1), "rk4", 3, interpolation,
                  np.full(1, np.inf), feedforward)


def test_zero_order_hold_is_held_to_the_sample():
    """With ``hold`` the input over [t_k, t_k+1) is u(k): a linear plant integrates it exactly."""
    eng = _integrator("hold")
    u = np.arange(11.0)[:, None]
    data = eng.run(u, np.zeros(1), np.zeros((10, 1)))
    np.testing.assert_allclose(data.x[:, 0], np.concatenate([[0], np.cumsum(u[:-1, 0]) * 0.1]),
                               atol=1e-12)


def test_linear_interpolation_between_samples():
    """With ``linear`` the input is the straight line between samples: an integrator x' = u
    then reaches the trapezoid rule's value exactly (RK4 is exact for a linear-in-t rhs)."""
    eng = _integrator("linear")
    u = (np.arange(11.0) ** 2)[:, None]
    data = eng.run(u, np.zeros(1), np.zeros((10, 1)))
    trapezoid = np.concatenate([[0], np.cumsum(0.5 * (u[1:, 0] + u[:-1, 0]) * 0.1)])
    np.testing.assert_allclose(data.x[:, 0], trapezoid, atol=1e-12)
    np.testing.assert_allclose(data.u[:, 0], u[:, 0])     # recorded at the samples


def test_blow_up_is_reported_not_stored():
    plant, ref, eng, grid = _engine("single_link", {}, "none", {}, "wang_single_link", 3.0, 0.05,
                                    1, "hold")
    u = np.full((grid.n + 1, 1), 1e120)
    data = eng.run(u, np.zeros(2), np.zeros((grid.n, 2)))
    assert not data.ok and data.completed < grid.n + 1


@pytest.mark.parametrize("kind", ["single_link", "single_link_discrete", "scara", "linear"])
def test_every_plant_runs_a_trial(kind):
    cls = PLANTS.get(kind)
    opts = {"A": [[0, 1], [-1, -1]], "B": [[0], [1]], "C": [[1, 0]]} if kind == "linear" else {}
    plant = cls(cls.Spec(kind=kind, **opts))
    fb = FEEDBACK.get("none")(FEEDBACK.get("none").Spec(kind="none"), plant)
    ref_kind = {"scara": "delchev"}.get(kind, "wang_single_link")
    ref_cls = REFERENCES.get(ref_kind)
    grid = Grid(T=1.0, h=0.01)
    ref = ref_cls(ref_cls.Spec(kind=ref_kind), None, grid.dt)
    method = "euler" if kind == "single_link_discrete" else "rk4"
    eng = Engine(plant, fb, ref, grid, method, 1, "linear", np.full(plant.nu, np.inf),
                 feedforward)
    data = eng.run(np.full((grid.n + 1, plant.nu), 0.01), np.zeros(plant.nx),
                   np.zeros((grid.n, plant.nx)))
    assert data.ok and np.all(np.isfinite(data.x))


@pytest.mark.parametrize("name", ["delchev_pdp_matched", "wang_anticipatory", "wang_discrete",
                                  "wang_scara"])
def test_the_compiled_measurement_is_the_numpy_one_bit_for_bit(name):
    import numpy as np

    from ilcbench import api

    exp = api.validate(config(name))
    data, m, y = exp.trial(0, exp.law.initial_drive())
    assert exp.measure.compiled
    exp.measure.compiled = False
    m2, y2 = exp.measure(0, data)
    assert np.array_equal(y, y2)
    for k in ("e", "edot", "ep", "ep_dot", "ep_ddot"):
        assert np.array_equal(getattr(m, k), getattr(m2, k)), k


def test_a_memo_forgets_its_oldest_entry_beyond_its_size():
    from ilcbench.memo import Memo

    memo = Memo(2)
    memo["a"], memo["b"] = 1, 2
    memo["a"] = 3                    # replacing an entry forgets nothing
    memo["c"] = 4
    assert dict(memo) == {"b": 2, "c": 4}
    sized = Memo(8, max_bytes=100)   # and it keeps at most max_bytes of arrays
    sized["a"], sized["b"] = np.zeros(5), (np.zeros(3), np.zeros(2))      # 40 + 40 bytes
    sized["c"] = np.zeros(4)         # 32 more: "a", the oldest, goes
    assert list(sized) == ["b", "c"]
    sized["big"] = np.zeros(13)      # 104 bytes: never kept, nothing forgotten for it
    assert list(sized) == ["b", "c"]
    del sized["b"]
    sized["d"] = np.zeros(8)
    assert list(sized) == ["c", "d"]
    sized["c"] = np.zeros(13)        # too big for its key: the old value is gone too
    assert list(sized) == ["d"]
    sized["e"] = np.zeros(4)         # 64 + 32 bytes fit: nothing of "c" is still counted
    assert list(sized) == ["d", "e"]


def test_the_reference_table_is_tabulated_in_chunks_exactly():
    """Engine.ref fills its table REF_CHUNK stage times at a time (and an expression is
    evaluated in chunks): the table is the reference evaluated at every stage time at once,
    bit for bit, across chunk boundaries."""
    from ilcbench.api import prepare
    from ilcbench.simulation import engine as eng
    from ilcbench.simulation.engine import stage_times

    n = 2 * eng.REF_CHUNK // 3 + 7        # 3 stage times a step: a few chunks and a tail
    exp = prepare(config("linear_discrete"), ["grid.h=null", f"grid.N={n}", "grid.T=3.7",
                                              "reference.position=['sin(2*pi*t)**2 + t/3']"])
    ts = stage_times(exp.engine.N, exp.engine.h, exp.engine.substeps)
    t = ts.ravel()
    p = np.sin(2 * np.pi * t) ** 2 + t / 3
    d = 1e-5
    up, down = (np.sin(2 * np.pi * s) ** 2 + s / 3 for s in (t + d, t - d))
    whole = np.stack([p, (up - down) / (2 * d), (up - 2 * p + down) / d**2], 1)
    assert np.array_equal(exp.engine._tabulate(), whole.reshape(ts.shape[0], 3, 3))
