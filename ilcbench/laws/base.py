"""What every learning law shares: gains as arrays, saturation, the measured signals.

A law maps the stored trial i to the feed-forward of trial i+1. Public ``update`` checks and
saturates; subclasses compute in ``_update_impl`` (SciPy's ``step`` / ``_step_impl``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..spec import LawSpec


@dataclass
class Measured:
    """Trial i as the learning law sees it, on the N+1 samples."""

    t: np.ndarray          # (N+1,)
    h: float               # sample interval
    e: np.ndarray          # (N+1, ny)   y_d - y (measured, with output noise)
    edot: np.ndarray       # (N+1, ny)   y_d' - y'  (measured rate, see Law.derivative)
    x: np.ndarray          # (N+1, nx)   state (for laws evaluating a model on the trial)
    ep: np.ndarray | None = None     # (N+1, npos) position-signal error and its derivatives
    ep_dot: np.ndarray | None = None
    ep_ddot: np.ndarray | None = None


class Law:
    kind: ClassVar[str]
    Spec: ClassVar[type[LawSpec]] = LawSpec
    title: ClassVar[str] = ""
    equation: ClassVar[str] = ""
    default_interpolation: ClassVar[str] = "linear"
    needs_mechanical: ClassVar[bool] = False
    uses_rate: ClassVar[bool] = False      # needs measured output rates (D-type terms)
    online: bool = False                   # part of the update is applied during the trial

    def __init__(self, spec: LawSpec, plant, grid):
        self.spec = spec
        self.plant = plant
        self.N = grid.n
        self.h = grid.dt
        self.interpolation = spec.interpolation or self.default_interpolation
        self.saturation = _per_input(spec.saturation, plant.nu, np.inf, "saturation")
        self.u0 = np.broadcast_to(_per_input(spec.u0, plant.nu, 0.0, "u0"),
                                  (self.N + 1, plant.nu)).copy()

    def initial_input(self) -> np.ndarray:
        return np.clip(self.u0, -self.saturation, self.saturation)

    def update(self, u: np.ndarray, m: Measured) -> tuple[np.ndarray, np.ndarray | None]:
        """(u_{i+1} samples, on-line term w or None). Saturation sat() of Wang (10)/(42)."""
        v, w = self._update_impl(u, m)
        return np.clip(v, -self.saturation, self.saturation), w

    def _update_impl(self, u, m):
        raise NotImplementedError


def _per_input(value, nu: int, default: float, name: str) -> np.ndarray:
    if value is None:
        return np.full(nu, default)
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(nu, float(arr))
    if arr.shape != (nu,):
        raise ValueError(f"{name}: expected a scalar or {nu} values (one per input), "
                         f"got {arr.size}")
    return arr


def as_gain(value, nu: int, ny: int, n_samples: int, name: str) -> np.ndarray:
    """A gain as an array (n_samples, nu, ny): scalar, vector, matrix or time-varying.

    * scalar s: s I when nu == ny; s on every channel when nu == 1 (Wang's l1 = l2 = 2);
    * vector: one row (nu == 1), or the diagonal (nu == ny);
    * matrix (nu, ny); time-varying (N+1, nu, ny) or (N, nu, ny) (last sample repeated).
    """
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        if nu == ny:
            g = float(arr) * np.eye(nu)
        elif nu == 1:
            g = np.full((1, ny), float(arr))
        else:
            raise ValueError(f"{name}: a scalar gain needs as many inputs as channels "
                             f"({nu} inputs, {ny} channels); give a {nu}x{ny} matrix")
    elif arr.ndim == 1:
        if nu == 1 and arr.size == ny:
            g = arr.reshape(1, ny)
        elif nu == ny and arr.size == nu:
            g = np.diag(arr)
        else:
            raise ValueError(f"{name}: a gain vector needs {ny} values "
                             f"(got {arr.size}); or give a {nu}x{ny} matrix")
    elif arr.ndim == 2:
        if arr.shape != (nu, ny):
            raise ValueError(f"{name}: gain matrix must be {nu}x{ny} (inputs x channels), "
                             f"got {arr.shape[0]}x{arr.shape[1]}")
        g = arr
    elif arr.ndim == 3:
        if arr.shape[1:] != (nu, ny) or arr.shape[0] not in (n_samples, n_samples - 1):
            raise ValueError(f"{name}: a time-varying gain must be ({n_samples}, {nu}, {ny}), "
                             f"got {arr.shape}")
        if arr.shape[0] == n_samples - 1:
            arr = np.concatenate([arr, arr[-1:]])
        return arr
    else:
        raise ValueError(f"{name}: a gain has at most 3 dimensions")
    return np.broadcast_to(g, (n_samples, nu, ny))


def apply_gain(G: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N+1, nu, ny) x (N+1, ny) -> (N+1, nu)."""
    return np.einsum("kij,kj->ki", G, s)
