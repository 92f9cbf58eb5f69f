"""The measurement model: what the learning law sees of a trial.

From the recorded state, a trial's outputs are measured with output noise (Wang 2000 (37)),
their rates exactly or by differences, and, for mechanical plants, the errors of the position
signals and their two derivatives (Delchev's e, e', e''). Where the plant outputs a position
(or its rate) as a channel, the noisy channel is used, so the law sees one consistent
measurement; other derivatives are exact (from the state and the dynamics) plus noise of the
nearest channel's bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Measured:
    """Trial i as the learning law sees it, on the N+1 samples."""

    t: np.ndarray          # (N+1,)
    h: float               # sample interval
    e: np.ndarray          # (N+1, ny)   y_d - y (measured, with output noise)
    edot: np.ndarray       # (N+1, ny)   y_d' - y'  (measured rate)
    x: np.ndarray          # (N+1, nx)   state (for laws evaluating a model on the trial)
    ep: np.ndarray | None = None     # (N+1, npos) position-signal error and its derivatives
    ep_dot: np.ndarray | None = None
    ep_ddot: np.ndarray | None = None


class MeasurementModel:
    """Measures trials of one experiment; everything that does not change per trial is
    derived once here."""

    STREAMS = ("position", "position_rate", "position_acc")

    def __init__(self, plant, noise, t, h, yd, yd_dot, pd, difference: bool):
        self.plant, self.noise, self.t, self.h = plant, noise, t, h
        self.yd, self.yd_dot, self.pd = yd, yd_dot, pd
        self.difference = difference     # rates by differences of the measured outputs
        bound = np.broadcast_to(np.asarray(noise.spec.output.bound, float), (plant.ny,))
        col = {(idx, order): c for c, (_, idx, order) in enumerate(plant.layout)}
        # per derivative order: (position index, output column) pairs the plant measures
        # directly, and the noise bound of each position's nearest output channel
        self.channel_map = []
        for order in range(3):
            near = [col.get((idx, min(order, 1)), col[(idx, 0)]) for idx in range(plant.npos)]
            self.channel_map.append(([(idx, col[(idx, order)]) for idx in range(plant.npos)
                                      if (idx, order) in col], bound[near]))
        # noise-free, exact rates, the base mechanical maps: one compiled pass (measured
        # 0.4 ms -> 0.05 ms per Delchev trial) computing exactly what the numpy path does
        base = all(getattr(type(plant), name).__qualname__ == f"Plant.{name}"
                   for name in ("positions", "outputs", "assemble"))   # not overridden
        self.compiled = (plant.mechanical and not difference and not noise.spec.output.active
                         and base and all(order < 2 for _, _, order in plant.layout))
        if self.compiled:
            self.layout = (np.array([i for _, i, _ in plant.layout], dtype=np.int64),
                           np.array([o for _, _, o in plant.layout], dtype=np.int64))
            self.gear = np.ascontiguousarray(plant.gear(plant.p_true), dtype=np.float64)
        # a linear plant's noise-free measurement, compiled as well (y = C x + D u)
        from .engine import RATE_DIFFERENCE, RATE_EXACT

        self.linear = (plant.linear and not noise.spec.output.active
                       and type(plant).positions.__qualname__ == "Linear.positions"
                       and type(plant).outputs.__qualname__ == "Plant.outputs")
        if self.linear:
            self.linear_args = (np.ascontiguousarray(plant.C, dtype=np.float64),
                                np.ascontiguousarray(plant.D, dtype=np.float64),
                                np.ascontiguousarray(yd, dtype=np.float64),
                                np.ascontiguousarray(yd_dot, dtype=np.float64), float(h),
                                RATE_EXACT if plant.time == "continuous" and not difference
                                else RATE_DIFFERENCE)

    def __call__(self, i: int, data) -> tuple[Measured, np.ndarray]:
        """(what the law sees, the measured outputs y) of trial i."""
        if self.compiled:
            return self._compiled(data)
        if self.linear:
            return self._linear(data)
        plant, n1, noise = self.plant, len(self.t), self.noise
        u_total = data.u + data.u_fb
        signals = plant.positions(data.x, data.xdot, u_total, plant.p_true)
        y, ydot = plant.outputs(signals)
        y = y + noise.draw("output", "output", i, (n1, plant.ny))
        if ydot is None or self.difference:
            ydot = np.gradient(y, self.h, axis=0)
        else:
            ydot = ydot + noise.draw("output", "rate", i, (n1, plant.ny))
        m = Measured(t=self.t, h=self.h, e=self.yd - y, edot=self.yd_dot - ydot, x=data.x)
        if plant.mechanical:
            m.ep, m.ep_dot, m.ep_ddot = self._position_errors(i, signals, y)
        return m, y

    def _compiled(self, data):
        from ..jit import call
        from .engine import measure_exact

        plant, n1 = self.plant, len(self.t)
        y, e, edot = (np.empty((n1, plant.ny)) for _ in range(3))
        ep, ep_dot, ep_ddot = (np.empty((n1, plant.npos)) for _ in range(3))
        pd, vd, ad = self.pd
        call(measure_exact, data.x, data.xdot, self.gear, *self.layout, self.yd, self.yd_dot,
             pd, vd, ad, y, e, edot, ep, ep_dot, ep_ddot)
        return Measured(t=self.t, h=self.h, e=e, edot=edot, x=data.x, ep=ep, ep_dot=ep_dot,
                        ep_ddot=ep_ddot), y

    def _linear(self, data):
        from ..jit import call
        from .engine import measure_linear

        n1, ny = len(self.t), self.plant.ny
        y, e, edot = (np.empty((n1, ny)) for _ in range(3))
        call(measure_linear, data.x, data.xdot, data.u, data.u_fb, *self.linear_args, y, e,
             edot)
        return Measured(t=self.t, h=self.h, e=e, edot=edot, x=data.x), y

    def _position_errors(self, i, signals, y):
        plant, n1 = self.plant, len(self.t)
        signals = list(signals)
        for order in range(3):
            columns, bounds = self.channel_map[order]
            draw = self.noise.draw("output", self.STREAMS[order], i, (n1, plant.npos), bounds)
            if np.ndim(draw) == 0:     # no output noise: the measured channels are these
                continue
            measured = signals[order] + draw          # a new array: positions() stays
            for idx, col in columns:
                measured[:, idx] = y[:, col]
            signals[order] = measured
        if self.difference:
            signals[1] = np.gradient(signals[0], self.h, axis=0)
            signals[2] = np.gradient(signals[1], self.h, axis=0)
        pd, vd, ad = self.pd
        return pd - signals[0], vd - signals[1], ad - signals[2]
