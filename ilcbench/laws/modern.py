"""The standard modern ILC laws beyond the papers, for linear plants (and models).

Signals are the trial's N+1 samples; the model's lifted map P (``plant.lifted``, from
u_0..u_{N-1} to y_1..y_N, exact for a discrete plant) relates them, and e_k(1..N) is the
error the next input answers. Each law is linear in (u, e), so ``ilcbench check`` evaluates
its lifted iteration exactly and, on a SISO plant, its frequency-domain test
sup_w |Q(e^{jwh}) (1 - L(e^{jwh}) G(e^{jwh}))| < 1 (see :mod:`ilcbench.analysis`).

* ``q_filtered``   u_{k+1} = Q(u_k + L e_k(. + l))                Bristow et al. 2006, eq. (9)
* ``norm_optimal`` u_{k+1} = argmin |e_{k+1}|_W^2 + |u_{k+1} - u_k|_R^2 + |u_{k+1}|_S^2
                   = u_k + (P'WP + R + S)^{-1} (P'W e_k - S u_k)  Amann, Owens & Rogers 1996
* ``gradient``     u_{k+1} = u_k + beta P' e_k, P'e by time reversal of the model
                   (the adjoint);  monotone for 0 < beta < 2 / sigma_max(P)^2   Owens 2016
* ``model_free_gradient`` the same step measured by an extra experiment on the plant with
                   the time-reversed error as input (Huo, Freeman & Liu)
* ``inverse_model`` u_{k+1} = Q(u_k + alpha P_d^{-1} e_k(. + d)), P_d the model's lifted map
                   from u_0..u_{N-d} to y_d..y_N (d its relative degree)
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from ..errors import Invalid
from ..spec.model import LawSpec, Matrix, StrictModel
from .base import LAWS, Law, as_gain
from .shifted import shifted_args, shifted_update


class ModelLaw(Law):
    """A law that uses the model of a linear plant (its lifted map, its sampled matrices)."""

    lifted = True
    needs_model = True
    default_interpolation = "hold"

    MAX_LIFTED = 3000          # rows/columns of a lifted model a law may build (N^2 memory)
    # samples x channels up to which the lifted check runs on the iteration as an operator
    # (analysis.structured_condition): Lanczos and Arnoldi take up to ~10^4 applications, each
    # a sweep over the trial, so 10^4 N in all: a minute at 10^4 samples where the top
    # singular values cluster, hours at 10^6. Past it the check is the frequency test's.
    MAX_OPERATOR = 50_000
    uses_lifted = True         # the update needs the lifted matrix P (not only the model)

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        self.linear = plant.linear
        if self.needs_model and not self.linear and not plant.mechanical:
            raise Invalid.at("kind", f"'{self.kind}' needs a model: a linear plant (linear, "
                             f"transfer_function, state_space) or a mechanical one to "
                             f"linearise; '{plant.kind}' is neither")
        size = self.N * max(plant.ny, plant.nu)
        method = getattr(spec, "method", "lifted")
        # the recursive forms serve any trial length: on a linear plant its sampled model, on
        # a robot its time-varying linearisation (analysis.linearised_model)
        self.recursive = method == "recursive" or (method == "auto" and
                                                   size > self.MAX_LIFTED)
        if self.needs_model and self.uses_lifted and not self.recursive and \
                size > self.MAX_LIFTED:
            what = "its lifted model" if self.linear else \
                "the plant linearised along the reference"
            hint = " (method: recursive has no such limit)" if self.linear and \
                hasattr(spec, "method") else ""
            raise Invalid.at("method" if hasattr(spec, "method") else "kind",
                             f"'{self.kind}' uses {what}, a {size} x {size} matrix here (at "
                             f"most {self.MAX_LIFTED}){hint}: use a coarser grid or a shorter "
                             f"trial")
        self._P = None
        self._exp = None
        self._model = None

    @property
    def model(self):
        """The sampled model as a :class:`ilcbench.lifted.Model` (recursions, no matrix): a
        linear plant's, or a robot's linearised sample by sample along the reference."""
        if self._model is None:
            from ..lifted import Model

            if self.linear:
                A, B, C, _ = self.plant.discrete(self.h, "model")
                self._model = Model(A, B, C, self.N)
            else:
                from ..analysis import linearised_model

                self._model = linearised_model(self._exp, "model")
        return self._model

    def bind(self, exp) -> None:
        self._exp = exp

    def operator_check(self) -> bool:
        """Whether the lifted check may run on the iteration as an operator (``lifted_operators``):
        up to :attr:`MAX_OPERATOR` samples x channels; past it the experiment is warned that
        its condition is the frequency test alone (the run itself is O(N))."""
        size = self.N * max(self.plant.ny, self.plant.nu)
        if size <= self.MAX_OPERATOR:
            return True
        note = (f"the convergence condition is the frequency test only: the lifted check on "
                f"the iteration as an operator (Lanczos, up to ~10^4 sweeps over the trial) is "
                f"run up to {self.MAX_OPERATOR} samples x channels, here {size}")
        if self._exp is not None and note not in self._exp.warnings:
            self._exp.warnings.append(note)
        return False

    @property
    def P(self) -> np.ndarray:
        """The model's lifted map, made on the first update (never while validating): a
        linear plant's own, or the nonlinear plant's linearised along the reference
        (:func:`ilcbench.analysis.linearised_lifted`, on the model parameter set)."""
        if self._P is None:
            if self.linear:
                self._P = self.plant.lifted(self.N, self.h, which="model")
            else:
                from ..analysis import linearised_lifted

                self._P = linearised_lifted(self._exp, which="model")
        return self._P

    def finish(self, u, du):
        """u + du on samples 0..N-1; sample N, which reaches no measured output, repeats
        sample N-1."""
        out = np.empty_like(u, dtype=float)
        out[:-1] = u[:-1] + du.reshape(self.N, -1)
        out[-1] = out[-2]
        return out

    def frequency(self, G: np.ndarray, w: np.ndarray):
        """(Q, L) at e^{jwh} for the frequency test, given the SISO model response G."""
        return None


# --- Q-filtered ------------------------------------------------------------------------------


class QFilteredSpec(LawSpec):
    gains: dict[str, float | list[float] | Matrix] = Field(
        default_factory=lambda: {"L": 1.0}, description="L: the learning gain")
    lookahead: int = Field(1, ge=0, description="l: samples of lookahead on the error")


@LAWS.register("q_filtered", example={"gains": {"L": 0.5}, "filter": {"cutoff": 3.0}})
class QFiltered(ModelLaw):
    """Q-filtered ILC (Bristow, Tharayil & Alleyne 2006, eq. (9); Longman 2000):

        u_{k+1}(t) = Q[ u_k(t) + L e_k(t + l) ]

    with a gain L, a lookahead of l samples (past the end the last sample is used) and Q the
    law's ``filter``, any design, zero-phase or causal (:mod:`ilcbench.laws.filters`). Without
    a filter it is the P-type law with lookahead. Frequency test: sup |Q (1 - L z^l G)| < 1.
    """

    Spec = QFilteredSpec
    title = "Q-filtered ILC with lookahead (Bristow et al. 2006 (9))"
    equation = "u+ = Q(u + L e(t + l))"
    needs_model = False

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        extra = set(spec.gains) - {"L"}
        if extra:
            raise Invalid.at(("gains", sorted(extra)[0]), "q_filtered has one gain, L")
        self.L = as_gain(spec.gains.get("L", 1.0), plant.nu, plant.ny, self.N + 1, "L")
        self.l = spec.lookahead
        # the P-type step with lookahead is the error-shift kernel's: u + L e(t + l)
        self._args = shifted_args(self.u0, 0.0, [(self.L, "e", self.l)], 1, self.h)

    def _update_impl(self, u, m):
        return self.compiled_step(u, m)

    def compiled_update(self):
        return shifted_update, self._args

    def frequency(self, G, w):
        z = np.exp(1j * w * self.h)
        return np.ones_like(G), float(self.L[0, 0, 0]) * z ** self.l


# --- norm-optimal ------------------------------------------------------------------------------


class Weights(StrictModel):
    error: float = Field(1.0, gt=0, description="W = w I on the error")
    change: float = Field(0.1, ge=0, description="R = r I on the change of the input")
    input: float = Field(0.0, ge=0, description="S = s I on the input itself")


class NormOptimalSpec(LawSpec):
    weights: Weights = Field(default_factory=Weights)
    form: Literal["direct", "ql"] = Field(
        "direct", description="solve the optimum each update (direct), or apply its (Q, L) "
                              "form (Norrlof & Gunnarsson 2002): the same input")
    method: Literal["auto", "lifted", "recursive"] = Field(
        "auto", description="lifted: the N x N lifted model (at most 3000 samples x "
        "channels); recursive: the Riccati recursion on the sampled model, any trial length "
        "(a robot: its time-varying linearisation); auto: lifted up to that size")
    linearise: Literal["reference", "trial"] = Field(
        "reference", description="a robot's model: linearised once along the reference, or "
        "again along every measured trial (recursive method)")


@LAWS.register("norm_optimal", example={"weights": {"change": 0.1}})
class NormOptimal(ModelLaw):
    """Norm-optimal ILC (Amann, Owens & Rogers 1996): u_{k+1} minimises

        J = |e_{k+1}|_W^2 + |u_{k+1} - u_k|_R^2 + |u_{k+1}|_S^2,  e_{k+1} = e_k - P (u_{k+1} - u_k)

    on the lifted model, so u_{k+1} = u_k + (P'WP + R + S)^{-1} (P'W e_k - S u_k), with
    W = w I, R = r I, S = s I. The matrix is Cholesky-factorised once per experiment. With
    s = 0 and r > 0 the error decreases monotonically on the model for any plant with P = P.

    ``form: ql`` applies the same optimum as u_{k+1} = Q (u_k + L e_k) with
    Q = (P'WP + R + S)^{-1} (P'WP + R) and L = (P'WP + R)^{-1} P'W (Norrlof & Gunnarsson
    2002, their rho = s and lambda = r with w = 1).

    ``method: recursive`` (and ``auto`` past 3000 samples x channels) computes the same
    optimum without P: the backward Riccati recursion of the model (causal feedback gains,
    once) and a costate sweep per update (:class:`ilcbench.lifted.NormOptimal`): O(N n^3)
    time and O(N n^2) memory, so a 20,000-sample trial is a few milliseconds per update.
    """

    Spec = NormOptimalSpec
    title = "norm-optimal ILC (Amann, Owens & Rogers 1996)"
    equation = "u+ = u + (P'WP + R + S)^-1 (P'W e - S u)"

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        w = spec.weights
        if w.change == 0 and w.input == 0:
            raise Invalid.at(("weights", "change"), "give change > 0 or input > 0: with both 0 "
                             "the step is the model's inverse, P'P may be singular")
        self._factor = None

    def _recursive_step(self):
        """(kernel, args) of the recursive step; the Riccati gains made once per model."""
        from ..lifted import NormOptimal as Riccati
        from ..lifted import norm_optimal_step

        if self._factor is None:
            w = self.spec.weights
            self._factor = Riccati(self.model, w.error, w.change, w.input)
        f = self._factor
        return norm_optimal_step, (*self.model.arrays, f.K, f.SB, f.G, float(f.w), float(f.s))

    def _lifted_step(self):
        """(kernel, args) of the lifted update du = M u + K e (:func:`ilcbench.lifted.affine_step`),
        its matrices made once per experiment (an N^3 factorisation): direct,
        K = H^-1 P'W and M = -s H^-1 with H = P'WP + (r + s) I; ql, M = Q - I and K = Q L."""
        from ..lifted import affine_step

        if self._factor is None:
            from scipy.linalg import cho_factor, cho_solve

            w, P = self.spec.weights, self.P
            eye = np.eye(P.shape[1])
            H = w.error * P.T @ P
            full = cho_factor(H + (w.change + w.input) * eye)
            if self.spec.form == "ql":
                Q = cho_solve(full, H + w.change * eye)
                L = cho_solve(cho_factor(H + w.change * eye), w.error * P.T)
                M, K = Q - eye, Q @ L
            else:
                K = cho_solve(full, w.error * P.T)
                M = -w.input * cho_solve(full, eye) if w.input > 0 else np.empty((0, 0))
            self._factor = (np.ascontiguousarray(M), np.ascontiguousarray(K))
        return affine_step, (*self._factor, 1, False)

    def compiled_update(self):
        """The lifted step (matrix-vector products) or the recursive one; a robot
        relinearised along every trial has a step of each trial's own: none for blocks."""
        if not self.recursive:
            return self._lifted_step()
        if not self.linear and self.spec.linearise == "trial":
            return None
        return self._recursive_step()

    def _update_impl(self, u, m):
        if self.recursive and not self.linear and self.spec.linearise == "trial":
            from ..analysis import linearised_model  # along the trial just measured

            self._model = linearised_model(self._exp, "model", states=m.x, drive=u)
            self._factor = None
            return self.compiled_step(u, m, self._recursive_step())
        return self.compiled_step(u, m)

    def frequency(self, G, w):
        W = self.spec.weights
        g2 = np.abs(G) ** 2
        denom = W.error * g2 + W.change + W.input
        return (W.error * g2 + W.change) / denom, W.error * np.conj(G) / \
            (W.error * g2 + W.change)

    def lifted_operators(self):
        """u+ = M u + K e with H = P'WP + (r + s) I: K = H^{-1} P'W, M = I - s H^{-1}, both
        by the Riccati sweep (H^{-1} symmetric, so M' = M and K' = W P H^{-1})."""
        if not self.recursive or self.Q.active or not self.operator_check():
            return None
        from ..lifted import NormOptimal as Riccati
        from ..lifted import adjoint, apply

        if self._factor is None:
            w = self.spec.weights
            self._factor = Riccati(self.model, w.error, w.change, w.input)
        R, N, nu, ny = self._factor, self.N, self.plant.nu, self.plant.ny
        w, s = self.spec.weights.error, self.spec.weights.input
        ops = {"K": lambda e: R.inverse(w * adjoint(self.model, e.reshape(N, ny))).ravel(),
               "Kt": lambda v: w * apply(self.model, R.inverse(v.reshape(N, nu))).ravel()}
        if s > 0:
            ops["M"] = ops["Mt"] = lambda u: u - s * R.inverse(u.reshape(N, nu)).ravel()
        return ops


# --- gradient ----------------------------------------------------------------------------------


class GradientSpec(LawSpec):
    beta: float = Field(gt=0, description="step size")


@LAWS.register("gradient", example={"beta": 1.0})
class Gradient(ModelLaw):
    """Gradient (adjoint) ILC: u_{k+1} = u_k + beta P' e_k (Owens 2016, ch. 7).

    P' e is the model's adjoint run backwards in time: mu_N = 0, mu_j = C' e_{j+1} + A' mu_{j+1},
    (P'e)_j = B' mu_j for j = N-1..0 (exactly the transpose of the lifted map, O(N)). The error
    decreases monotonically in the 2-norm if 0 < beta < 2 / sigma_max(P)^2 (``check``).
    """

    Spec = GradientSpec
    title = "gradient (adjoint) ILC"
    equation = "u+ = u + beta P' e"
    uses_lifted = False        # on a linear plant P'e is the adjoint recursion, O(N)

    def adjoint(self, e: np.ndarray) -> np.ndarray:
        """P' e for e(1..N) (N, ny), by time reversal of the sampled model."""
        from ..lifted import adjoint

        return adjoint(self.model, e)

    def _update_impl(self, u, m):       # on a robot: the adjoint of its linearisation
        return self.compiled_step(u, m)

    def compiled_update(self):
        from ..lifted import gradient_step

        return gradient_step, (*self.model.arrays, float(self.spec.beta))

    def frequency(self, G, w):
        return np.ones_like(G), self.spec.beta * np.conj(G)

    def lifted_operators(self):
        if not self.linear or self.Q.active or not self.operator_check():
            return None
        from ..lifted import apply

        N, nu, ny, b = self.N, self.plant.nu, self.plant.ny, self.spec.beta
        return {"K": lambda e: b * self.adjoint(e.reshape(N, ny)).ravel(),
                "Kt": lambda v: b * apply(self.model, v.reshape(N, nu)).ravel()}

    def lifted_note(self) -> tuple[dict, str]:
        """The monotone bound on beta, added to the lifted check's result."""
        s = float(np.linalg.norm(self.P, 2))
        bound = 2.0 / s**2
        beta = self.spec.beta
        return ({"bound": bound, "sigma": s, "beta_ok": beta < bound},
                f"gradient step beta = {beta:g} {'<' if beta < bound else '>='} "
                f"2/sigma_max(P)^2 = {bound:.6g} (sigma_max = {s:.6g})")


# --- model-free gradient --------------------------------------------------------------------


class ModelFreeSpec(LawSpec):
    beta: float = Field(gt=0, description="step size")
    probe_scale: float = Field(1.0, gt=0, description="gamma: the size of the probe input")


@LAWS.register("model_free_gradient", example={"beta": 1.0})
class ModelFreeGradient(ModelLaw):
    """Model-free gradient ILC (Huo, Freeman & Liu): the adjoint step P' e_k measured on the
    plant itself, with one extra experiment per iteration.

    For a causal LTI SISO plant the lifted map is lower-triangular Toeplitz, so P' = J P J
    with J the time reversal. The probe experiment applies u_k + gamma J e_k; its measured
    error e_p differs from e_k by gamma P J e_k, so

        u_{k+1} = u_k + beta J (e_k - e_p) / gamma = u_k + beta P' e_k

    (exact without noise; with noise the measured gradient carries it). The probes run
    like any trial: their metrics in probes.csv, their trajectories in probes.h5, counted in
    summary.json's ``trials`` and ``probe_trials``. Monotone for 0 < beta < 2/sigma_max(P)^2
    of the real plant (``check``).
    """

    Spec = ModelFreeSpec
    title = "model-free gradient ILC (Huo, Freeman & Liu)"
    equation = "u+ = u + beta J (e - e_probe) / gamma"
    probes = 1
    lifted = False          # its step is measured, not computed: see condition()
    uses_lifted = False

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        if plant.nu != 1 or plant.ny != 1:
            raise Invalid.at("kind", "model_free_gradient needs a SISO plant (P' = J P J holds "
                             "for SISO Toeplitz maps only)")
        self._probe = None

    def probe_drive(self, u, m):
        drive = u.astype(float).copy()
        drive[:-1] += self.spec.probe_scale * m.e[1:][::-1]        # u_j + gamma e(N - j)
        return drive

    def take_probe(self, m):
        self._probe = m.e

    def _update_impl(self, u, m):
        if self._probe is None:
            raise RuntimeError("model_free_gradient: update without its probe experiment")
        grad = (m.e[1:] - self._probe[1:])[::-1] / self.spec.probe_scale
        self._probe = None
        return self.finish(u, self.spec.beta * grad)

    def condition(self, exp, **options):
        from ..analysis import Condition

        if self.N > self.MAX_LIFTED:
            return Condition.not_applicable(f"lifted system too large ({self.N} > "
                                            f"{self.MAX_LIFTED})", "||I - beta P P'||")
        P = exp.plant.lifted(self.N, self.h)           # the plant the probes measure
        s = float(np.linalg.norm(P, 2))
        bound = 2.0 / s**2
        beta = self.spec.beta
        E = np.eye(self.N) - beta * P @ P.T
        norm = float(np.linalg.norm(E, 2))
        return Condition(
            name="||I - beta P P'||", equation="e_{k+1} = (I - beta P P') e_k",
            verdict="satisfied" if norm < 1 else "violated", value=norm,
            reason=f"monotone for 0 < beta < 2/sigma_max(P)^2 = {bound:.6g} (beta = {beta:g}, "
                   f"sigma_max = {s:.6g})", details={"bound": bound, "sigma": s})


# --- inverse model -----------------------------------------------------------------------------


class InverseSpec(LawSpec):
    alpha: float = Field(1.0, gt=0, le=2, description="the share of the model inverse applied")
    regularisation: float = Field(
        0.0, ge=0, description="eps: a Tikhonov inverse (P'P + eps I)^-1 P' for models whose "
                               "exact inverse is unstable (sampling zeros outside |z| = 1)")
    method: Literal["auto", "lifted", "recursive"] = Field(
        "auto", description="lifted: the N x N lifted model; recursive: the model's inverse "
        "(or Riccati) recursion, any trial length (linear plants); auto: lifted up to 3000")


@LAWS.register("inverse_model", example={"alpha": 0.5, "filter": {"cutoff": 3.0}})
class InverseModel(ModelLaw):
    """Inverse-model ILC with a Q-filter: u_{k+1} = Q(u_k + alpha P_d^{-1} e_k(. + d)).

    P_d is the model's lifted map from u_0..u_{N-d} to y_d..y_N, d the relative degree (the
    first non-zero Markov parameter C A^{d-1} B), square and lower triangular; inputs past
    N-d repeat the last one. With a perfect model and alpha = 1 the error is gone after one
    update (on y_d..y_N); Q keeps a wrong model from learning at frequencies it gets wrong.
    A sampled plant of relative degree >= 2 has sampling zeros outside the unit circle, and
    its exact inverse grows without bound along the trial: ``regularisation: eps > 0`` uses
    (P_d'P_d + eps I)^-1 P_d' instead (factorised once).
    """

    Spec = InverseSpec
    title = "inverse-model ILC with a Q-filter"
    equation = "u+ = Q(u + alpha P^-1 e)"

    def __init__(self, spec, plant, grid):
        super().__init__(spec, plant, grid)
        if plant.nu != plant.ny:
            raise Invalid.at("kind", "inverse_model needs as many inputs as outputs")
        if self.recursive and not self.linear and spec.regularisation == 0:
            raise Invalid.at("regularisation", "the exact inverse recursion needs a linear "
                             "plant; on a robot give regularisation > 0 (the Riccati form)")
        self._d = None
        self._factor = None

    @property
    def d(self) -> int:
        if self._d is None and self.recursive:
            from ..lifted import relative_degree

            try:
                self._d = relative_degree(self.model)
            except ValueError:
                raise Invalid.at("kind", "the model's Markov parameters are all singular") \
                    from None
        if self._d is None:
            from ..analysis import lifted_relative_degree

            self._d = lifted_relative_degree(self.P, self.plant.ny, self.plant.nu)
            if self._d is None:
                raise Invalid.at("kind", "the model's Markov parameters are all singular")
        return self._d

    def compiled_update(self):
        """The step in compiled form: the lifted one, du = alpha P_d^-1 e(d..N) (or
        Tikhonov's) as one matrix-vector product (:func:`ilcbench.lifted.affine_step`), its
        matrix made once (an N^3 solve); the recursive one, the inverse recursion
        (:func:`~ilcbench.lifted.inverse_step`) or Tikhonov's sweep."""
        from .. import lifted

        d, eps, alpha = self.d, self.spec.regularisation, float(self.spec.alpha)
        if self.recursive and eps > 0:
            if self._factor is None:       # Tikhonov: norm-optimal with W = 1, R = eps
                self._factor = lifted.NormOptimal(self.model, 1.0, eps, 0.0)
            f = self._factor
            return lifted.tikhonov_step, (*self.model.arrays, f.K, f.SB, f.G, d, alpha)
        if self.recursive:
            return lifted.inverse_step, (*lifted.inverse_arrays(self.model, d), d, alpha)
        if self._factor is None:
            from scipy.linalg import cho_factor, cho_solve, solve_triangular

            N, ny, nu = self.N, self.plant.ny, self.plant.nu
            rows = self.P[(d - 1) * ny:, :(N - d + 1) * nu]      # y_d..y_N from u_0..u_{N-d}
            eye = np.eye(rows.shape[1])
            K = cho_solve(cho_factor(rows.T @ rows + eps * eye), rows.T) if eps > 0 else \
                solve_triangular(rows, eye, lower=True)
            self._factor = np.ascontiguousarray(alpha * K)
        return lifted.affine_step, (np.empty((0, 0)), self._factor, d, True)

    def _update_impl(self, u, m):
        return self.compiled_step(u, m)

    def frequency(self, G, w):
        eps = self.spec.regularisation          # G^-1 (with its lookahead), or Tikhonov's
        return np.ones_like(G), self.spec.alpha * np.conj(G) / (np.abs(G) ** 2 + eps)


__all__ = ["Gradient", "InverseModel", "ModelFreeGradient", "NormOptimal", "QFiltered"]
