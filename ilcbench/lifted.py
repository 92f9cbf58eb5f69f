"""The lifted model without its matrix: what the model-based laws and the analysis need from
P (u_0..u_{N-1} -> y_1..y_N, x_0 = 0) at any trial length, by recursion on the sampled model.

* :func:`apply` P u and :func:`adjoint` P' e: O(N n^2) each, the model run forwards or its
  adjoint backwards (the transpose of the lifted matrix, exactly);
* :class:`NormOptimal`: argmin_du |e - P du|_W^2 + r |du|^2 + s |u + du|^2 by a backward
  Riccati recursion (the causal feedback gains, once per experiment) and a costate sweep (the
  feed-forward, per update), O(N n^3) time once and O(N n^2) memory: the norm-optimal update
  of Amann, Owens & Rogers (1996) in its causal form, the same input as the lifted solve;
* :func:`invert`: the solution of P_d du = e(d..N) (the lifted matrix of relative degree d is
  lower triangular) by the model's inverse recursion, O(N n^2).

A model is (A, B, C) constant, or the same as lists (one per sample): the time-varying
linearisation of a nonlinear plant along a trajectory.
"""

from __future__ import annotations

import numpy as np

from .jit import njit


class Model:
    """A sampled model: (A_t, B_t) for t = 0..N-1 and C_t for the outputs y_t, t = 1..N,
    constant (one of each) or time-varying (N of each); stored as (K, ...) arrays with K = 1
    or N, which the compiled recursions index by ``t if varying else 0``."""

    def __init__(self, A, B, C, N: int):
        A, B, C = (np.asarray(M, float) for M in (A, B, C))
        self.N = N
        self.varying = A.ndim == 3
        self.A, self.B, self.C = (np.ascontiguousarray(M if self.varying else M[None])
                                  for M in (A, B, C))
        self.nx, self.nu, self.ny = self.A.shape[-1], self.B.shape[-1], self.C.shape[-2]

    @property
    def arrays(self):
        return self.A, self.B, self.C, self.varying


def apply(model: Model, u: np.ndarray) -> np.ndarray:
    """y(1..N) = P u(0..N-1), (N, ny), from x_0 = 0."""
    return _apply(*model.arrays, np.ascontiguousarray(u, dtype=float))


def adjoint(model: Model, e: np.ndarray) -> np.ndarray:
    """P' e for e(1..N) (N, ny): lambda_t = C_t' e_t + A_t' lambda_{t+1} backwards from
    lambda_{N+1} = 0, (P'e)_t = B_t' lambda_{t+1}."""
    return _adjoint(*model.arrays, np.ascontiguousarray(e, dtype=float))


@njit(inline="always", error_model="numpy")
def _mv(M, x, out, add):
    """out = M x (+ out if add): small matrices, no allocation (numba's @ allocates)."""
    for i in range(M.shape[0]):
        acc = out[i] if add else 0.0
        for j in range(M.shape[1]):
            acc += M[i, j] * x[j]
        out[i] = acc


@njit(inline="always", error_model="numpy")
def _mtv(M, x, out, add):
    """out = M' x (+ out if add): M x on the transposed view, the same operations."""
    _mv(M.T, x, out, add)


@njit(cache=True, error_model="numpy")
def _apply(A, B, C, varying, u):
    N = u.shape[0]
    x, nxt = np.zeros(A.shape[1]), np.empty(A.shape[1])
    y = np.empty((N, C.shape[1]))
    for t in range(N):
        k = t if varying else 0
        _mv(A[k], x, nxt, False)
        _mv(B[k], u[t], nxt, True)
        x, nxt = nxt, x
        _mv(C[k], x, y[t], False)
    return y


@njit(cache=True, error_model="numpy")
def _adjoint(A, B, C, varying, e):
    N = e.shape[0]
    out = np.empty((N, B.shape[2]))
    lam, prev = np.zeros(A.shape[1]), np.zeros(A.shape[1])
    for t in range(N - 1, -1, -1):
        k = t if varying else 0
        _mtv(C[k], e[t], lam, True)           # lam = C' e_t + A' lam_{t+1}
        _mtv(B[k], lam, out[t], False)
        _mtv(A[k], lam, prev, False)
        lam, prev = prev, lam
    return out


@njit(inline="always", error_model="numpy")
def _finish(u, du, scale, repeat_step, out):
    """out = u + scale du on the samples du has; past them out(j) = out(n-1) (the input
    repeats: sample N reaches no measured output) or, with ``repeat_step``, u(j) +
    scale du(n-1) (the step repeats)."""
    n = du.shape[0]
    for t in range(u.shape[0]):
        for j in range(u.shape[1]):
            if t < n:
                out[t, j] = u[t, j] + scale * du[t, j]
            elif repeat_step:
                out[t, j] = u[t, j] + scale * du[n - 1, j]
            else:
                out[t, j] = out[n - 1, j]


@njit(cache=True, error_model="numpy")
def gradient_step(u, measured, A, B, C, varying, beta, out):
    """out = u + beta P' e on samples 0..N-1 and out(N) = out(N-1) (gradient ILC; sample N
    reaches no measured output), e(1..N) = measured[0][1:]: the update of
    :class:`~ilcbench.laws.modern.Gradient`, in the compiled-update form."""
    _finish(u, _adjoint(A, B, C, varying, measured[0][1:]), beta, False, out)


@njit(cache=True, error_model="numpy")
def norm_optimal_step(u, measured, A, B, C, varying, K, SB, G, w, s, out):
    """out = u + du on samples 0..N-1, du the norm-optimal step by the costate sweep of
    :class:`NormOptimal` (its gains K, SB, G), and out(N) = out(N-1): the recursive update of
    the law :class:`ilcbench.laws.modern.NormOptimal`, in the compiled-update form."""
    _finish(u, _sweep(A, B, C, varying, K, SB, G, w, s, measured[0][1:], u[:-1]), 1.0, False,
            out)


@njit(cache=True, error_model="numpy")
def affine_step(u, measured, M, K, shift, repeat_step, out):
    """A lifted law's update as matrix-vector products: du = M u(0..n-1) + K e(shift..)
    (row-major vectors; M with no rows: no u term; n = rows of K / nu), out = u + du on
    samples 0..n-1 and past them as :func:`_finish` says. The dense lifted norm-optimal and
    inverse-model updates, in the compiled-update form."""
    e = measured[0]
    nu, ny = u.shape[1], e.shape[1]
    n, m = K.shape[0] // nu, K.shape[1] // ny
    uv, ev = u[:n].reshape(-1), e[shift:shift + m].reshape(-1)     # C-contiguous: views
    du = np.empty((n, nu))
    flat = du.reshape(-1)
    for r in range(n * nu):
        acc = 0.0
        for c in range(m * ny):
            acc += K[r, c] * ev[c]
        if M.shape[0]:
            for c in range(n * nu):
                acc += M[r, c] * uv[c]
        flat[r] = acc
    _finish(u, du, 1.0, repeat_step, out)


@njit(cache=True, error_model="numpy")
def inverse_step(u, measured, A, B, CAd, Minv, d, alpha, out):
    """out = u + alpha du, du(0..N-d) = the exact inverse recursion of :func:`invert` on
    e(1..N), its last step repeated: the recursive inverse-model update."""
    _finish(u, _invert(A, B, CAd, Minv, measured[0][1:], d), alpha, True, out)


@njit(cache=True, error_model="numpy")
def tikhonov_step(u, measured, A, B, C, varying, K, SB, G, d, alpha, out):
    """out = u + alpha du, du(0..N-d) the Tikhonov inverse argmin |e - P du|^2 + eps |du|^2
    by the sweep of :class:`NormOptimal` (w = 1, r = eps, s = 0), its last step repeated:
    the recursive regularised inverse-model update."""
    N = u.shape[0] - 1
    du = _sweep(A, B, C, varying, K, SB, G, 1.0, 0.0, measured[0][1:],
                np.zeros((N, u.shape[1])))
    _finish(u, du[:N - d + 1], alpha, True, out)


class NormOptimal:
    """The minimiser du of |e - P du|_W^2 + r |du|^2 + s |u + du|^2 (W = w I), by dynamic
    programming on the model: the value function V_t(z) = z' S_t z - 2 z' v_t of the model's
    state z_t = (P du) so far. Backwards (once): S_N = C'WC, G_t = (R + B'S_{t+1}B)^{-1},
    K_t = -G_t B'S_{t+1}A, S_t = C'WC + A'S_{t+1}(A + B K_t), R = (r + s) I. Per update,
    backwards: v_N = C'W e_N, f_t = G_t (B'v_{t+1} - s u_t),
    v_t = C'W e_t + A'(v_{t+1} - S_{t+1} B f_t); forwards from z_0 = 0: du_t = K_t z_t + f_t."""

    def __init__(self, model: Model, w: float, r: float, s: float):
        self.model, self.w, self.s = model, w, s
        self.K, self.SB, self.G = _riccati(*model.arrays, model.N, w, r + s)

    def solve(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        """du(0..N-1) (N, nu) for the error e(1..N) (N, ny) and the input u(0..N-1)."""
        return self._sweep(e, u, self.s)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """(P'WP + (r + s) I)^{-1} y: the same sweep with the linear term y (no error)."""
        return self._sweep(np.zeros((self.model.N, self.model.ny)), y, -1.0)

    def _sweep(self, e, u, s):
        return _sweep(*self.model.arrays, self.K, self.SB, self.G, self.w, s,
                      np.ascontiguousarray(e, dtype=float), np.ascontiguousarray(u, dtype=float))


@njit(cache=True, error_model="numpy")
def _riccati(A, B, C, varying, N, w, rs):
    nx, nu = A.shape[1], B.shape[2]
    K = np.empty((N, nu, nx))
    SB = np.empty((N, nx, nu))
    G = np.empty((N, nu, nu))
    c = C[N - 1 if varying else 0]
    S = w * (c.T @ c)
    for t in range(N - 1, -1, -1):
        k = t if varying else 0
        SBt = S @ B[k]
        G[t] = np.linalg.inv(rs * np.eye(nu) + B[k].T @ SBt)
        K[t] = -(G[t] @ (SBt.T @ A[k]))
        SB[t] = SBt
        if t > 0:
            c = C[t - 1 if varying else 0]
            S = w * (c.T @ c) + A[k].T @ (S @ (A[k] + B[k] @ K[t]))
            S = 0.5 * (S + S.T)            # symmetric to round-off
    return K, SB, G


@njit(cache=True, error_model="numpy")
def _sweep(A, B, C, varying, K, SB, G, w, s, e, u):
    N, nx, nu = e.shape[0], A.shape[1], B.shape[2]
    f = np.empty((N, nu))
    v, tmp, r = np.zeros(nx), np.empty(nx), np.empty(nu)
    _mtv(C[N - 1 if varying else 0], e[N - 1], v, False)
    for i in range(nx):
        v[i] *= w
    for t in range(N - 1, -1, -1):
        k = t if varying else 0
        _mtv(B[k], v, r, False)               # f_t = G_t (B'v - s u_t)
        for j in range(nu):
            r[j] -= s * u[t, j]
        _mv(G[t], r, f[t], False)
        if t > 0:                             # v = w C'e + A'(v - S B f)
            for i in range(nx):
                acc = v[i]
                for j in range(nu):
                    acc -= SB[t, i, j] * f[t, j]
                tmp[i] = acc
            _mtv(A[k], tmp, v, False)
            c = C[t - 1 if varying else 0]
            for i in range(nx):
                acc = 0.0
                for j in range(c.shape[0]):
                    acc += c[j, i] * e[t - 1, j]
                v[i] += w * acc
    du = np.empty((N, nu))
    z, nxt = np.zeros(nx), np.empty(nx)
    for t in range(N):
        k = t if varying else 0
        _mv(K[t], z, du[t], False)
        for j in range(nu):
            du[t, j] += f[t, j]
        _mv(A[k], z, nxt, False)
        _mv(B[k], du[t], nxt, True)
        z, nxt = nxt, z
    return du


def relative_degree(model: Model, tol: float = 1e-12) -> int:
    """The first d with C A^{d-1} B of full column rank (an LTI model)."""
    A, B, C = model.A[0], model.B[0], model.C[0]
    x, scale = B, None
    for d in range(1, model.N + 1):
        M = C @ x
        scale = scale or (np.abs(M).max() or None)
        if scale and np.linalg.matrix_rank(M, tol * scale) == model.nu:
            return d
        x = A @ x
    raise ValueError("the model's Markov parameters are all singular")


def invert(model: Model, e: np.ndarray, d: int) -> np.ndarray:
    """du(0..N-d) with (P du)(d..N) = e(d..N) exactly, by the inverse recursion
    du_t = M^+ (e_{t+d} - C A^d z_t), z_{t+1} = A z_t + B du_t, M = C A^{d-1} B (an LTI
    model; M^+ its inverse, or its pseudo-inverse with more outputs than inputs)."""
    return _invert(*inverse_arrays(model, d), np.ascontiguousarray(e, dtype=float), d)


def inverse_arrays(model: Model, d: int) -> tuple:
    """(A, B, C A^d, M^+) of the inverse recursion (:func:`invert`)."""
    A, B, C = model.A[0], model.B[0], model.C[0]
    Ad1 = np.linalg.matrix_power(A, d - 1)
    return A, B, np.ascontiguousarray(C @ Ad1 @ A), np.linalg.pinv(C @ Ad1 @ B)


@njit(cache=True, error_model="numpy")
def _invert(A, B, CAd, Minv, e, d):
    n = e.shape[0] - d + 1
    du = np.empty((n, B.shape[1]))
    z = np.zeros(A.shape[0])
    for t in range(n):
        du[t] = Minv @ (e[t + d - 1] - CAd @ z)
        z = A @ z + B @ du[t]
    return du


__all__ = ["Model", "NormOptimal", "adjoint", "affine_step", "apply", "gradient_step",
           "inverse_arrays", "inverse_step", "invert", "norm_optimal_step", "relative_degree",
           "tikhonov_step"]
