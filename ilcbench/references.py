"""Desired trajectories: position signals p_d(t) and their first two time derivatives.

A reference prescribes the plant's *position signals* (link angle, joint angles, linear
outputs); the plant assembles the desired outputs y_d from them (e.g. Wang's y_d =
(theta_d, theta_d') for the single link).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from .errors import Invalid
from .registry import Registry
from .spec.model import ReferenceSpec

REFERENCES: Registry = Registry("reference")


class Reference:
    kind: ClassVar[str]
    Spec: ClassVar[type[ReferenceSpec]] = ReferenceSpec
    title: ClassVar[str] = ""
    npos: int = 1
    memoised: ClassVar[bool] = True     # its values on a grid depend on its spec alone
    t_range: tuple[float, float] | None = None   # the span a file-based reference covers

    def __init__(self, spec, base_dir: Path | None = None, h: float | None = None):
        self.spec = spec
        self.h = h  # the trial grid's sample interval

    def resolved_spec(self):
        return self.spec

    def memo_key(self, *grid) -> str | None:
        """The key under which its values on ``grid`` are memoised in a process (a sweep's
        runs share them): None for a plugin, whose code may change between calls, or a
        reference whose values are not its spec's alone (a file, which may be rewritten)."""
        if ":" in self.kind or not self.memoised:
            return None
        return json.dumps([self.kind, self.spec.model_dump(mode="json"), *grid], sort_keys=True)

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p_d, p_d', p_d'') at times t, each of shape (len(t), npos)."""
        t = np.asarray(t, dtype=float)
        p, v, a = self._evaluate_impl(t)
        return (np.asarray(p, float).reshape(len(t), -1), np.asarray(v, float).reshape(len(t), -1),
                np.asarray(a, float).reshape(len(t), -1))

    def _evaluate_impl(self, t):
        raise NotImplementedError


REFERENCES.base = Reference


class WangSingleLinkSpec(ReferenceSpec):
    rate: Literal["analytic", "euler"] = Field(
        "analytic", description="desired link rate: d/dt of (55), or the forward difference "
        "(theta_d(t+h) - theta_d(t))/h that an Euler-discretised plant can follow exactly")


@REFERENCES.register("wang_single_link")
class WangSingleLink(Reference):
    """Wang 2000 eq. (55) (= Wang 1998 eq. (28) at t = k Delta): theta_d = pi t^2/6 - pi t^3/27.

    From 0 to pi/2 rad (90 degrees) in T = 3 s, at rest at both ends. The papers give no
    desired rate: ``rate: analytic`` differentiates (55); ``rate: euler`` takes the forward
    difference over the sample interval h, the only rate an Euler-discretised link
    (Wang 1998 (23): x1(k+1) = x1(k) + h x2(k)) can follow, so that the target set of
    assumption A1 is reachable and the error can converge to zero.
    """

    Spec = WangSingleLinkSpec
    title = "Wang 2000 eq. (55): pi t^2/6 - pi t^3/27 rad"

    @staticmethod
    def _theta(t):
        return np.pi * t**2 / 6 - np.pi * t**3 / 27

    def _evaluate_impl(self, t):
        pi = np.pi
        if self.spec.rate == "euler":
            h = self.h
            v = (self._theta(t + h) - self._theta(t)) / h
            a = (self._theta(t + 2 * h) - 2 * self._theta(t + h) + self._theta(t)) / h**2
            return self._theta(t), v, a
        return self._theta(t), pi * t / 3 - pi * t**2 / 9, pi / 3 - 2 * pi * t / 9


class WangScaraSpec(ReferenceSpec):
    f: float = Field(244.0, gt=0, description="sensing/control frequency [Hz]")
    theta0: list[float] = Field([0.5, 1.786], min_length=2, max_length=2,
                                description="initial joint angles [rad]")


@REFERENCES.register("wang_scara")
class WangScara(Reference):
    """Wang 2000 section 5.2: joint-2 velocity profile, joint 3 = -joint 2.

    As printed, the profile jumps from +0.05 t1^2 to -0.05 t1^2 at t1 = 300/f. ilcbench reads
    the middle segment as the mirror image of the first, ``0.1 t1^2 - 0.05 (t - 2 t1)^2``,
    which is continuous with zero acceleration at 2 t1 = 600/f and reaches 0.1512 rad/s there,
    where the printed third segment 0.15 (0.3 cos(t - 600/f) + 0.7) starts at 0.15 rad/s
    (a residual 0.8 % step, kept as printed). Positions integrate the rates from
    theta_2d(0) = 0.5 rad, theta_3d(0) = 1.786 rad.
    """

    Spec = WangScaraSpec
    title = "Wang 2000 section 5.2 joint-2/3 velocity profile (reconstructed)"
    npos = 2

    def _evaluate_impl(self, t):
        t1 = 300.0 / self.spec.f
        t2 = 2 * t1
        vmax = 0.1 * t1**2
        s1, s2 = t < t1, (t >= t1) & (t < t2)
        v = np.where(s1, 0.05 * t**2, np.where(s2, vmax - 0.05 * (t - t2) ** 2,
                                               0.15 * (0.3 * np.cos(t - t2) + 0.7)))
        a = np.where(s1, 0.1 * t, np.where(s2, -0.1 * (t - t2), -0.045 * np.sin(t - t2)))
        p1 = 0.05 * t1**3 / 3
        p2 = p1 + vmax * t1 - 0.05 / 3 * (0.0 - (-t1) ** 3)
        p = np.where(s1, 0.05 * t**3 / 3,
                     np.where(s2, p1 + vmax * (t - t1) - 0.05 / 3 * ((t - t2) ** 3 + t1**3),
                              p2 + 0.15 * (0.3 * np.sin(t - t2) + 0.7 * (t - t2))))
        th0 = self.spec.theta0
        return (np.stack([th0[0] + p, th0[1] - p], 1), np.stack([v, -v], 1),
                np.stack([a, -a], 1))


@REFERENCES.register("delchev")
class Delchev(Reference):
    """Delchev 2012 eq. (9): q1 = 0.25 (1 - cos 2t), q2 = 0.5 (1 - cos t), t in [0, 2 pi]."""

    title = "Delchev 2012 eq. (9)"
    npos = 2

    def _evaluate_impl(self, t):
        return (np.stack([0.25 - 0.25 * np.cos(2 * t), 0.5 - 0.5 * np.cos(t)], 1),
                np.stack([0.5 * np.sin(2 * t), 0.5 * np.sin(t)], 1),
                np.stack([np.cos(2 * t), 0.5 * np.cos(t)], 1))


class ExpressionSpec(ReferenceSpec):
    position: list[str] = Field(description="one expression in t per position signal")
    velocity: list[str] | None = Field(None, description="their derivatives (default: numeric)")
    acceleration: list[str] | None = None

    @field_validator("position", "velocity", "acceleration", mode="before")
    @classmethod
    def _listify(cls, v):
        return [str(x) for x in v] if isinstance(v, list) else (None if v is None else [str(v)])

    @field_validator("position", "velocity", "acceleration")
    @classmethod
    def _compiles(cls, v):
        from .spec.expressions import compile_expression

        for text in v or []:
            compile_expression(text)
        return v


@REFERENCES.register("expression")
class Expression(Reference):
    """User expressions in t (restricted evaluator, see ilcbench.spec.expressions).

    Derivatives not given are taken by central differences of the expression (step 1e-5 s).
    """

    Spec = ExpressionSpec
    title = "expressions in t"

    def __init__(self, spec, base_dir=None, h=None):
        from .spec.expressions import compile_expression

        super().__init__(spec, base_dir, h)
        self.npos = len(spec.position)
        self.f = [compile_expression(s) for s in spec.position]
        self.fd = [compile_expression(s) for s in spec.velocity] if spec.velocity else None
        self.fdd = [compile_expression(s) for s in spec.acceleration] if spec.acceleration else None

    def _evaluate_impl(self, t):
        d = 1e-5
        p = [f(t) for f in self.f]          # each expression once at t, t + d and t - d
        if self.fd:
            v = [f(t) for f in self.fd]
        else:
            ahead, behind = [f(t + d) for f in self.f], [f(t - d) for f in self.f]
            v = [(up - down) / (2 * d) for up, down in zip(ahead, behind, strict=True)]
        if self.fdd:
            a = [f(t) for f in self.fdd]
        elif self.fd:
            a = [(f(t + d) - f(t - d)) / (2 * d) for f in self.fd]
        else:
            a = [(up - 2 * here + down) / d**2
                 for here, up, down in zip(p, ahead, behind, strict=True)]
        return np.stack(p, 1), np.stack(v, 1), np.stack(a, 1)


class CsvSpec(ReferenceSpec):
    file: str = Field(description="CSV file: a time column then one column per position signal")
    time_column: str = "t"


@REFERENCES.register("csv")
class Csv(Reference):
    """Samples from a CSV file (header row; a time column, then one column per signal),
    interpolated by a cubic spline whose derivatives give the rates and accelerations."""

    Spec = CsvSpec
    title = "samples from a CSV file (cubic spline)"
    memoised = False

    def resolved_spec(self):
        """The file named absolutely, so that a rerun from the run directory finds it."""
        return self.spec.model_copy(update={"file": str(self.path.resolve())})

    def __init__(self, spec, base_dir=None, h=None):
        import pandas as pd
        from scipy.interpolate import CubicSpline

        super().__init__(spec, base_dir, h)
        path = Path(spec.file)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        self.path = path
        try:
            frame = pd.read_csv(path)
        except FileNotFoundError:
            raise Invalid.at("file", f"reference file '{path}' does not exist") from None
        except Exception as exc:
            raise Invalid.at("file", f"cannot read reference file '{path}': {exc}") from None
        if spec.time_column not in frame.columns or frame.shape[1] < 2:
            raise Invalid.at("file", f"'{path}' needs a '{spec.time_column}' column and at "
                                     f"least one signal column (has: "
                                     f"{', '.join(map(str, frame.columns))})")
        t = frame[spec.time_column].to_numpy(float)
        values = frame.drop(columns=[spec.time_column]).to_numpy(float)
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(values))):
            raise Invalid.at("file", f"'{path}' has empty or non-numeric cells")
        if len(t) < 4 or np.any(np.diff(t) <= 0):
            raise Invalid.at("file", f"'{path}': need >= 4 rows with strictly increasing time")
        self.npos = values.shape[1]
        self.t_range = (t[0], t[-1])
        self.spline = CubicSpline(t, values, axis=0)

    def _evaluate_impl(self, t):
        return self.spline(t), self.spline(t, 1), self.spline(t, 2)
