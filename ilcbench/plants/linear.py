"""Linear time-invariant state-space plant, continuous or discrete, for classic ILC studies.

    continuous:  x' = A x + B u,        y = C x + D u
    discrete:    x_{k+1} = A x_k + B u_k, y_k = C x_k + D u_k

A, B, C, D come from the spec. The real plant and the model are the same matrices unless
``model_A`` / ``model_B`` are given. Every output is a position-level channel ``y1, y2, ...``;
the output rate used by derivative laws is C x' (exact when D = 0).

For a discrete plant the lifted map from the input sequence to the output sequence is exact,
so the learning error of a linear law obeys e_{k+1} = (I - P L) e_k to round-off; the tests
check that.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..errors import Invalid
from ..jit import inlined
from ..schema import PlantSpec
from .base import PLANTS, Plant


@inlined
def linear_rhs(t, x, u, p, inertia, bias, A, h, out):
    """out = A x + B u with p = (A row-major, B row-major)."""
    nx = x.shape[0]
    nu = u.shape[0]
    for i in range(nx):
        s = 0.0
        for j in range(nx):
            s += p[i * nx + j] * x[j]
        base = nx * nx + i * nu
        for j in range(nu):
            s += p[base + j] * u[j]
        out[i] = s


class LinearSpec(PlantSpec):
    A: list[list[float]] | float
    B: list[list[float]] | list[float] | float
    C: list[list[float]] | list[float] | float
    D: list[list[float]] | list[float] | float = 0.0
    model_A: list[list[float]] | float | None = None
    model_B: list[list[float]] | list[float] | float | None = None
    time: Literal["continuous", "discrete"] = Field("continuous")

    @model_validator(mode="after")
    def _shapes(self):
        A = np.atleast_2d(np.asarray(self.A, float))
        nx = A.shape[0]
        if A.shape != (nx, nx):
            raise ValueError(f"A must be square (got shape {A.shape})")
        B = _as_matrix(self.B, rows=nx)
        if B.shape[0] != nx:
            raise ValueError(f"B must have {nx} rows like A (got shape {B.shape})")
        C = np.atleast_2d(np.asarray(self.C, float))
        if C.shape[1] != nx:
            raise ValueError(f"C must have {nx} columns like A (got shape {C.shape})")
        D = np.asarray(self.D, float)
        if D.ndim and D.size > 1 and np.atleast_2d(D).shape != (C.shape[0], B.shape[1]):
            raise ValueError(f"D must be {C.shape[0]}x{B.shape[1]} (got shape {D.shape})")
        for name in ("model_A", "model_B"):
            value = getattr(self, name)
            ref = A if name == "model_A" else B
            if value is not None and _as_matrix(value, rows=nx).shape != ref.shape:
                raise ValueError(f"{name} must have the shape of {name[-1]} {ref.shape}")
        return self


def _as_matrix(value, rows: int) -> np.ndarray:
    M = np.asarray(value, float)
    if M.ndim == 0:
        return M.reshape(1, 1)
    if M.ndim == 1:
        return M.reshape(rows, -1) if M.size == rows else M.reshape(1, -1)
    return M


@PLANTS.register("linear")
class Linear(Plant):
    title = "linear state-space plant (A, B, C, D)"
    source = "classic ILC; lifted-system analysis"
    Spec = LinearSpec
    DEFAULT_MODEL_SET = None
    rhs = staticmethod(linear_rhs)

    def __init__(self, spec: LinearSpec):
        A = np.atleast_2d(np.asarray(spec.A, float))
        nx = A.shape[0]
        B = _as_matrix(spec.B, nx)
        C = np.atleast_2d(np.asarray(spec.C, float))
        D = np.asarray(spec.D, float)
        D = np.zeros((C.shape[0], B.shape[1])) + (D if D.ndim == 0 else np.atleast_2d(D))
        self.A, self.B, self.C, self.D = A, B, C, D
        self.Am = A if spec.model_A is None else _as_matrix(spec.model_A, nx)
        self.Bm = B if spec.model_B is None else _as_matrix(spec.model_B, nx)
        self.time = spec.time
        self.state_names = tuple(f"x{i + 1}" for i in range(nx))
        self.input_names = tuple(f"u{i + 1}" for i in range(B.shape[1]))
        self.position_names = tuple(f"y{i + 1}" for i in range(C.shape[0]))
        self.layout = tuple((name, i, 0) for i, name in enumerate(self.position_names))
        self.units = {}
        self.PARAMETER_SETS = {"standard": {}}
        self.spec = spec
        self.model_set_name = "model_A/model_B" if spec.model_A is not None or \
            spec.model_B is not None else "standard"
        self.true_values = {}
        self.model_values = {}
        self.p_true = np.concatenate([A.ravel(), B.ravel()])
        self.p_model = np.concatenate([self.Am.ravel(), self.Bm.ravel()])
        if spec.actual != "standard":
            raise Invalid.at("actual", "a linear plant has one parameter set, 'standard' (its "
                             "A, B, C, D); use model_A/model_B for a model")

    def positions(self, x, xdot, u, p):
        pos = x @ self.C.T + u @ self.D.T
        vel = xdot @ self.C.T if self.time == "continuous" else None
        return pos, vel, None

    def desired_state(self, pd0, vd0, p):
        return np.zeros(self.nx)

    def resolved_spec(self):
        return self.spec

    def gxb_batch(self, X, p):
        """C B for every state (a linear plant's input-output gain is constant)."""
        B = self.B if p is self.p_true else self.Bm
        return np.broadcast_to(self.C @ B, (len(X),) + (self.ny, self.nu))

    def condition(self, exp, **options):
        """The exact lifted error map (for laws linear in the error samples)."""
        from ..analysis import lifted_condition

        return lifted_condition(exp)

    def lifted(self, N: int, h: float, which: str = "true", substeps: int = 1,
               method: str = "zoh") -> np.ndarray:
        """Lifted map P from (u_0..u_{N-1}) to (y_1..y_N): y = P u for x_0 = 0.

        For a continuous plant the input is held over each sample (the exact zero-order-hold
        discretisation), which is what a sampled-data law with ``interpolation: hold`` sees.
        """
        from scipy.linalg import expm

        A, B = (self.A, self.B) if which == "true" else (self.Am, self.Bm)
        if self.time == "continuous":
            nx, nu = B.shape
            M = np.zeros((nx + nu, nx + nu))
            M[:nx, :nx], M[:nx, nx:] = A * h, B * h
            E = expm(M)
            Ad, Bd = E[:nx, :nx], E[:nx, nx:]
        else:
            Ad, Bd = A, B
        ny, nu = self.C.shape[0], B.shape[1]
        P = np.zeros((N * ny, N * nu))
        blocks = []
        Ak = np.eye(A.shape[0])
        for _ in range(N):
            blocks.append(self.C @ Ak @ Bd)
            Ak = Ad @ Ak
        for i in range(N):          # y_{i+1} depends on u_j, j <= i
            for j in range(i + 1):
                P[i * ny:(i + 1) * ny, j * nu:(j + 1) * nu] = blocks[i - j]
        return P
