"""Constrained ILC: the next input solves a quadratic programme on the lifted model, with
bounds on the input, its rate and the predicted output (OSQP).

The lifted model P maps u_0..u_{N-1} to y_1..y_N; the next trial's output is predicted from the
measured one, y_{k+1} = y_k + P (v - u_k) (the free response taken from the trial, so the
model's error in it does not count twice), and v = u_{k+1}(0..N-1) solves

* ``formulation: norm_optimal`` (default): min |e_{k+1}|_W^2 + |v - u_k|_R^2 + |v|_S^2, the
  norm-optimal cost of Amann, Owens & Rogers (1996) under the constraints (Chu & Owens 2010:
  a projection onto a convex set keeps the error non-increasing on the model). Without
  active constraints it is exactly the ``norm_optimal`` law.
* ``formulation: il2``: IterativeLearningControl2.jl's ``ConstrainedILC`` (after
  Liao-McPherson et al.): min (v - u_k)' W (v - u_k) + alpha v' (P' Q (-e_k) + R u_k) with
  W = P' Q P + R, Q = ``weights.error``, R = ``weights.input``: a step of alpha / 2 of the
  Newton step of |e|_Q^2 + |u|_R^2 (alpha = ``step``).

The QP's quadratic term is constant: OSQP is set up once (the Hessian factorised once) and
warm-started, and between iterations only the linear term and the output bounds change.
The input and rate rows are sparse; the output rows are P's. ``soft: weight`` turns the output
bounds into soft constraints with slack s >= 0 costing weight * sum(s) (an exact penalty: the
hard solution whenever one exists). Infeasible hard constraints stop the run as ``failed``
with the iteration and the constraint named; they never crash it.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..errors import Invalid
from ..spec.model import LawSpec, StrictModel
from .base import LAWS
from .modern import ModelLaw, NormOptimal, Weights

Bound = float | list[float]


class Bounds(StrictModel):
    input: Bound | None = Field(None, description="|u| <= b, or [lo, hi]")
    rate: Bound | None = Field(None, description="|du/dt| <= b, or [lo, hi] [input unit / s]")
    output: Bound | None = Field(None, description="predicted |y| <= b, or [lo, hi]")


class Solver(StrictModel):
    eps_abs: float = Field(1e-9, gt=0, description="OSQP's absolute tolerance")
    eps_rel: float = Field(1e-9, gt=0, description="OSQP's relative tolerance")
    max_iter: int = Field(200_000, ge=1, description="OSQP's iteration limit")
    polish: bool = Field(False, description="OSQP's solution polishing (it prints to the "
                                            "terminal when it finds nothing to polish)")


class ConstrainedSpec(LawSpec):
    weights: Weights = Field(default_factory=Weights)
    formulation: Literal["norm_optimal", "il2"] = Field(
        "norm_optimal", description="the QP's cost: constrained norm-optimal, or "
                                    "IterativeLearningControl2.jl's ConstrainedILC")
    step: float = Field(1.0, gt=0, lt=2, description="alpha of the il2 formulation")
    bounds: Bounds = Field(default_factory=Bounds)
    soft: float | None = Field(None, gt=0, description="the output bounds are soft, slack "
                                                       "costing this per unit")
    solver: Solver = Field(default_factory=Solver)

    @model_validator(mode="after")
    def _costs(self):
        w = self.weights
        if self.formulation == "norm_optimal" and w.change == 0 and w.input == 0:
            raise ValueError("give weights.change > 0 or weights.input > 0")
        return self


class Infeasible(Exception):
    """The constraints admit no next input (OSQP's certificate)."""


def _interval(value, n: int, where) -> tuple[np.ndarray, np.ndarray]:
    """A bound as (lo, hi) per channel: b means [-b, b]; [lo, hi] for every channel."""
    arr = np.asarray(value, float)
    if arr.ndim == 0:
        if arr <= 0:
            raise Invalid.at(where, f"a symmetric bound must be > 0, got {float(arr):g}")
        lo, hi = -arr, arr
    elif arr.shape == (2,):
        lo, hi = arr
        if not lo < hi:
            raise Invalid.at(where, f"the bound [lo, hi] needs lo < hi, got [{lo:g}, {hi:g}]")
    else:
        raise Invalid.at(where, "a bound is a number b (|x| <= b) or [lo, hi]")
    return np.full(n, float(lo)), np.full(n, float(hi))


@LAWS.register("constrained", example={"weights": {"change": 0.01}, "bounds": {"input": 5.0}})
class Constrained(ModelLaw):
    __doc__ = __doc__
    Spec = ConstrainedSpec
    title = "constrained ILC: a QP per iteration on the lifted model (OSQP)"
    equation = "u+ = argmin J(v) s.t. input, rate and predicted-output bounds"

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        N, nu, ny = self.N, plant.nu, plant.ny
        b = spec.bounds
        self.input_bounds = None if b.input is None else \
            _interval(b.input, N * nu, ("bounds", "input"))
        self.rate_bounds = None if b.rate is None else \
            _interval(b.rate, (N - 1) * nu, ("bounds", "rate"))
        self.output_bounds = None if b.output is None else \
            _interval(b.output, N * ny, ("bounds", "output"))
        if self.input_bounds is not None and (
                np.any(self.u0[:N].ravel() < self.input_bounds[0]) or
                np.any(self.u0[:N].ravel() > self.input_bounds[1])):
            raise Invalid.at(("bounds", "input"), "u0 lies outside the input bounds")
        if spec.soft is not None and self.output_bounds is None:
            raise Invalid.at("soft", "soft makes the output bounds soft: give bounds.output")
        self._qp = None
        self._relaxed = False
        self._free = None               # the unconstrained update's factor, for the analysis
        self._cost = None
        self.bounded = any(x is not None for x in (self.input_bounds, self.rate_bounds,
                                                   self.output_bounds))

    # --- the QP ---------------------------------------------------------------------------
    def _terms(self):
        """(H, G_u, G_e) with cost v' H v / 2 + v' q, q = G_u u + G_e e (per formulation);
        made once (P'P is an N^3 product) for the QP and the unconstrained update alike."""
        if self._cost is None:
            self._cost = self._make_terms()
        return self._cost

    def _make_terms(self):
        w, P = self.spec.weights, self.P
        n = P.shape[1]
        eye = np.eye(n)
        PtWP = w.error * P.T @ P
        if self.spec.formulation == "il2":        # W = P'QP + R; q = -2 W u + alpha (R u - P'Q e)
            W = PtWP + w.input * eye
            a = self.spec.step
            return 2 * W, -2 * W + a * w.input * eye, -a * w.error * P.T
        # |e - P(v - u)|_W^2 + |v - u|_R^2 + |v|_S^2
        H = 2 * (PtWP + (w.change + w.input) * eye)
        return H, -2 * (PtWP + w.change * eye), -2 * w.error * P.T

    def _setup(self):
        """OSQP set up once: constraint rows l <= A [v; s] <= u, the output rows' bounds
        filled per iteration (``_out``: their slices, lower and upper)."""
        import osqp
        from scipy import sparse

        N, nu, ny = self.N, self.plant.nu, self.plant.ny
        H, self._Gu, self._Ge = self._terms()
        n = H.shape[0]
        soft = N * ny if self.spec.soft is not None else 0
        blocks = []                     # (rows over v, rows over s or None, lo, hi)
        if self.input_bounds is not None:
            blocks.append((sparse.identity(n), None, *self.input_bounds))
        if self.rate_bounds is not None:          # (v_{j+1} - v_j) / h, per input
            D = sparse.diags([-np.ones(n - nu), np.ones(n - nu)], [0, nu], shape=(n - nu, n))
            blocks.append((D / self.h, None, *self.rate_bounds))
        self._out = []
        if self.output_bounds is not None:
            P = sparse.csc_matrix(self.P)
            inf = np.full(N * ny, np.inf)
            if soft:            # P v + s >= y_lo - c,  P v - s <= y_hi - c,  s >= 0
                eye = sparse.identity(soft)
                blocks += [(P, eye, -inf, inf), (P, -eye, -inf, inf),
                           (sparse.csc_matrix((soft, n)), eye, np.zeros(soft), inf)]
                self._out = [("lo", len(blocks) - 3), ("hi", len(blocks) - 2)]
            else:
                blocks.append((P, None, -inf, inf))
                self._out = [("both", len(blocks) - 1)]
        rows, lo, hi, at, self._slices = [], [], [], 0, []
        for Av, As, lb, ub in blocks:
            m = Av.shape[0]
            rows.append(sparse.hstack([Av, As if As is not None else
                                       sparse.csc_matrix((m, soft))]) if soft else Av)
            lo.append(lb)
            hi.append(ub)
            self._slices.append(slice(at, at + m))
            at += m
        A = sparse.vstack(rows).tocsc() if rows else sparse.csc_matrix((0, n + soft))
        Hq = sparse.block_diag([sparse.csc_matrix(H), 1e-9 * sparse.identity(soft)]) \
            if soft else sparse.csc_matrix(H)
        self._n, self._slack = n, soft
        self._lo = np.concatenate(lo) if lo else np.zeros(0)
        self._hi = np.concatenate(hi) if hi else np.zeros(0)
        s = self.spec.solver
        self._qp = osqp.OSQP()
        self._qp.setup(sparse.triu(Hq, format="csc"), np.zeros(n + soft), A, self._lo,
                       self._hi, verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel,
                       max_iter=s.max_iter, polishing=s.polish, warm_starting=True)

    def _solve(self, u_now, e, y):
        import osqp

        if self._qp is None:
            self._setup()
        N, nu = self.N, self.plant.nu
        q = self._Gu @ u_now + self._Ge @ e
        if self._slack:
            q = np.concatenate([q, np.full(self._slack, self.spec.soft)])
        lo, hi = self._lo.copy(), self._hi.copy()
        if self._out:
            c = y - self.P @ u_now                # the free response, from the trial
            ylo, yhi = self.output_bounds
            for which, i in self._out:
                rows = self._slices[i]
                if which in ("lo", "both"):
                    lo[rows] = ylo - c
                if which in ("hi", "both"):
                    hi[rows] = yhi - c
        self._qp.update(q=q, l=lo, u=hi)
        res = self._qp.solve(raise_error=False)
        status = osqp.SolverStatus(res.info.status_val)
        if status == osqp.SolverStatus.OSQP_SIGINT:    # OSQP caught Ctrl-C: the run's own
            raise KeyboardInterrupt                     # interrupt, not a failed QP
        if status in (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
                      osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE):
            raise Infeasible("the constraints admit no next input (OSQP: primal infeasible); "
                             "widen bounds, or give law.soft to make the output bounds soft")
        if status not in (osqp.SolverStatus.OSQP_SOLVED,
                          osqp.SolverStatus.OSQP_SOLVED_INACCURATE):
            raise Infeasible(f"the QP was not solved (OSQP: {res.info.status}); raise "
                             f"law.solver.max_iter or loosen its tolerances")
        return res.x[:self._n].reshape(N, nu)

    # --- the law ------------------------------------------------------------------------------
    def _update_impl(self, u, m):
        N = self.N
        u_now = u[:N].ravel()
        e = m.e[1:].ravel()
        if self._relaxed or not self.bounded:      # no constraint: the closed form
            from scipy.linalg import cho_factor, cho_solve

            if self._free is None:
                H, Gu, Ge = self._terms()
                self._free = (cho_factor(H), Gu, Ge)
            factor, Gu, Ge = self._free
            v = cho_solve(factor, -(Gu @ u_now + Ge @ e))
        else:
            y = (self._exp.yd[1:] - m.e[1:]).ravel()       # the measured output
            v = self._solve(u_now, e, y)
        return self.finish(u, v.ravel() - u_now)

    @contextmanager
    def relaxed(self):
        """The update without constraints (the linear map the lifted check evaluates)."""
        self._relaxed = True
        try:
            yield self
        finally:
            self._relaxed = False

    def linear_update(self, u, m):
        with self.relaxed():
            return self.learn(u, m)

    def frequency(self, G, w):
        W = self.spec.weights
        if self.spec.formulation == "il2":     # u+ = M u + K e, M = 1 - (a/2) R / Wg
            a, Wg = self.spec.step, W.error * np.abs(G) ** 2 + W.input
            M = 1 - 0.5 * a * W.input / Wg
            return M, 0.5 * a * W.error * np.conj(G) / Wg / M
        return NormOptimal.frequency(self, G, w)      # the same optimum, unconstrained

    def lifted_note(self):
        if not self.bounded:
            return None
        return ({"constrained": True}, "the lifted check evaluates the update without its "
                "constraints; where they are active the update is a projection onto a "
                "convex set, which keeps the norm-optimal error non-increasing on the model "
                "(Chu & Owens 2010) but is not linear")


__all__ = ["Constrained", "ConstrainedSpec", "Infeasible"]
