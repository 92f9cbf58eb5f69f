"""Every law's update against a hand computation on a small example (registry-wide)."""

from __future__ import annotations

import numpy as np
import pytest

from ilcbench.laws import LAWS
from ilcbench.laws.shifted import ShiftedLaw
from ilcbench.plants import PLANTS
from ilcbench.simulation.measurement import Measured
from ilcbench.spec.model import Grid

GRID = Grid(T=0.5, h=0.1)   # samples k = 0..5
N = GRID.n


def link():
    cls = PLANTS.get("single_link")
    return cls(cls.Spec(kind="single_link"))


def scara():
    cls = PLANTS.get("scara")
    return cls(cls.Spec(kind="scara"))


def measured(plant, rng):
    n1 = N + 1
    m = Measured(t=np.arange(n1) * GRID.dt, h=GRID.dt, e=rng.normal(size=(n1, plant.ny)),
                 edot=rng.normal(size=(n1, plant.ny)), x=rng.normal(size=(n1, plant.nx)))
    m.ep, m.ep_dot, m.ep_ddot = (rng.normal(size=(n1, plant.npos)) for _ in range(3))
    return m


def make(kind, plant, **fields):
    cls = LAWS.get(kind)
    return cls(cls.Spec(kind=kind, **fields), plant, GRID)


def test_sampled_data_law_42_by_hand_with_saturation():
    """v(k) = u(k) + l2 (th_d - th)(k+1) + l1 (om_d - om)(k+1);  u = sat(v), sigma = 1."""
    law = make("sampled_data", link(), gains={"L": [[2.0, 0.5]]}, saturation=1.0)
    u = np.array([[0.1], [0.2], [0.3], [0.9], [-0.8], [0.0]])
    e = np.array([[0.0, 0.0], [0.1, 0.2], [0.0, -0.4], [0.05, 0.1], [0.3, 0.0], [-0.2, -1.0]])
    m = Measured(t=np.arange(6) * 0.1, h=0.1, e=e, edot=np.zeros_like(e), x=np.zeros((6, 2)))
    u_next = law.update(u, m)
    by_hand = [0.1 + 2 * 0.1 + 0.5 * 0.2,        # 0.4
               0.2 + 2 * 0.0 + 0.5 * -0.4,       # 0.0
               0.3 + 2 * 0.05 + 0.5 * 0.1,       # 0.45
               min(0.9 + 2 * 0.3 + 0.0, 1.0),    # 1.5 -> saturated at sigma = 1
               max(-0.8 + 2 * -0.2 + 0.5 * -1.0, -1.0),  # -1.7 -> -1
               0.0 + 2 * -0.2 + 0.5 * -1.0]      # last sample: end-of-trial value e(N)
    np.testing.assert_allclose(u_next[:, 0], np.clip(by_hand, -1, 1), atol=1e-15)


def test_anticipatory_end_of_trial_rule_34():
    """Shift Delta = 2 steps; for t > T - Delta the final error e(T) is used (eq. (34))."""
    law = make("anticipatory", link(), gains={"L": [[1.0, 0.0]]}, delta=0.2)
    e = np.zeros((6, 2))
    e[:, 0] = [0, 1, 2, 3, 4, 5]
    m = Measured(t=np.arange(6) * 0.1, h=0.1, e=e, edot=np.zeros_like(e), x=np.zeros((6, 2)))
    u_next = law.update(np.zeros((6, 1)), m)
    np.testing.assert_array_equal(u_next[:, 0], [2, 3, 4, 5, 5, 5])


@pytest.mark.parametrize("kind", [k for k in LAWS if issubclass(LAWS.get(k), ShiftedLaw)])
def test_error_shift_laws_by_hand(kind):
    rng = np.random.default_rng(1)
    plant = link()
    m = measured(plant, rng)
    u = rng.normal(size=(N + 1, 1))
    L = np.array([[0.7, -0.3]])
    fields = {"gains": {"lp": L.tolist(), "ld": (2 * L).tolist()} if kind == "pd_type"
              else {"L": L.tolist()}}
    if kind == "anticipatory":
        fields["delta"] = 0.2
    if kind == "p_type":
        fields["forgetting"] = 0.25
        fields["u0"] = 0.5
    law = make(kind, plant, **fields)
    k = np.arange(N + 1)
    nxt = np.minimum(k + 1, N)
    expect = {
        "p_type": 0.75 * u[:, 0] + 0.25 * 0.5 + m.e @ L[0],                      # (7)
        "d_type": u[:, 0] + m.edot @ L[0],                                        # (5)
        "numerical_d": u[:, 0] + ((m.e[nxt] - m.e) / GRID.dt) @ L[0],            # (35)
        "pd_type": u[:, 0] + m.e @ L[0] + m.edot @ (2 * L[0]),
        "anticipatory": u[:, 0] + m.e[np.minimum(k + 2, N)] @ L[0],               # (10), (34)
        "sampled_data": u[:, 0] + m.e[nxt] @ L[0],                                # (42)
        "one_step": u[:, 0] + m.e[nxt] @ L[0],                                    # W98 (3)
    }[kind]
    u_next = law.update(u, m)
    np.testing.assert_allclose(u_next[:, 0], expect, atol=1e-13)


def test_time_varying_gain():
    plant = link()
    Lk = [[[float(k), 1.0]] for k in range(N + 1)]       # L(k) = [k, 1]
    law = make("one_step", plant, gains={"L": Lk})
    e = np.ones((N + 1, 2))
    m = Measured(t=np.arange(N + 1) * 0.1, h=0.1, e=e, edot=e, x=np.zeros((N + 1, 2)))
    u_next = law.update(np.zeros((N + 1, 1)), m)
    np.testing.assert_array_equal(u_next[:, 0], np.arange(N + 1) + 1.0)


@pytest.mark.parametrize("inertia_at", ["previous", "current"])
def test_model_based_pdp_by_hand(inertia_at):
    """u+ = u + A^(q)(e'' + Lv e' + Lp e)  (Delchev (2), L = A^ of the estimated set)."""
    rng = np.random.default_rng(2)
    plant = scara()
    m = measured(plant, rng)
    u = rng.normal(size=(N + 1, 2))
    law = make("model_based_pdp", plant, gains={"lp": 2.0, "lv": [8.0, 4.0]},
               inertia_at=inertia_at)
    w = m.ep_ddot + np.array([8.0, 4.0]) * m.ep_dot + 2.0 * m.ep
    drive = law.update(u, m)
    if inertia_at == "current":         # the drive carries u and w; A^(q(t)) w is on line
        assert drive.shape == (N + 1, 4)
        np.testing.assert_array_equal(drive[:, :2], u)
        np.testing.assert_allclose(drive[:, 2:], w)
        return
    u_next = drive
    v = ModelA = plant.model_values
    expect = []
    for k in range(N + 1):
        c = np.cos(m.x[k, 1])
        A = np.array([[v["alpha"] + 2 * v["beta"] * c, v["chi"] + v["beta"] * c],
                      [v["chi"] + v["beta"] * c, v["chi"]]])
        expect.append(u[k] + A @ w[k])
    assert ModelA["chi"] == pytest.approx(0.18478)   # the *estimated* set of Table 1
    np.testing.assert_allclose(u_next, np.array(expect), atol=1e-13)


@pytest.mark.parametrize("value, shape", [(2.0, (1, 2)), ([1.0, 2.0], (1, 2)),
                                          ([[1.0, 2.0]], (1, 2))])
def test_gain_forms(value, shape):
    from ilcbench.laws.base import as_gain

    assert as_gain(value, 1, 2, 4, "L").shape == (4,) + shape


def test_gain_shape_mismatch_is_a_clear_error():
    from ilcbench.errors import Invalid
    from ilcbench.laws.base import as_gain

    with pytest.raises(Invalid, match="gain matrix must be 2x4") as info:
        as_gain([[1, 2]], 2, 4, 3, "L")
    assert info.value.problems[0].loc == ("gains", "L")     # located, not parsed back
