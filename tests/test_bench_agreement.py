"""The benchmark compares like with like: the solve_ivp baseline, the hand-written numba
floor and ilcbench's engine compute the same Delchev trials (on a short horizon here)."""

from __future__ import annotations

import sys

import pytest
from conftest import ROOT, config

from ilcbench import api

sys.path.insert(0, str(ROOT / "benchmarks"))
import baseline_scipy  # noqa: E402
import floor_numba  # noqa: E402

N, T = 1000, 1.0     # the experiment's 1 ms step, on a shorter trial


def test_baseline_floor_and_engine_agree(tmp_path):
    r = api.run(config("delchev_pdp"), ["grid.h=null", f"grid.N={N}", f"grid.T={T}",
                                        "iterations=2"], out=tmp_path / "r", plots=False)
    ilc = list(r.max_errors)
    floor, _ = floor_numba.run(iterations=2, N=N, T=T)
    base, _ = baseline_scipy.run(iterations=2, N=N, T=T)
    assert floor == pytest.approx(ilc, rel=1e-10)      # the same RK4, to round-off
    # RK45 (rtol 1e-8) vs fixed-step RK4 near the sign(qd) switch at rest: ~5e-5 relative here;
    # on the full trial `make bench` checks the 4 significant digits of e_0 (0.08617 both)
    assert base[0] == pytest.approx(ilc[0], rel=2e-4)
    assert base == pytest.approx(ilc, rel=5e-2)          # learning amplifies it: same curve
