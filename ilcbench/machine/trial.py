"""A trial that ran outside ilcbench, as the learning loop sees it: its data, what the law
measures from the logged outputs, and the files a machine reads and writes (the input it is
sent, a log as a lab writes it). Shared by the session, the command and the FMU plants."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


class LoggedTrial:
    """A trial that ran outside ilcbench, as Experiment.record needs it: the input applied,
    no feedback of ilcbench's, the state unknown."""

    def __init__(self, u, exp):
        self.u = u
        self.u_fb = np.zeros_like(u)
        self.x = np.full((len(exp.t), exp.plant.nx), np.nan)
        self.completed = len(exp.t)
        self.ok = True


def measured(exp, y: np.ndarray):
    """A logged trial as the learning law sees it: e = y_d - y, rates by differences, and
    for a mechanical model its state and position-signal errors from the logged positions."""
    from ..simulation.measurement import Measured

    h = exp.engine.h
    e = exp.yd - y
    ydot = np.gradient(y, h, axis=0)
    edot = exp.yd_dot - ydot
    plant = exp.plant
    x = np.full((len(exp.t), plant.nx), np.nan)
    ep = ep_dot = ep_ddot = None
    if plant.mechanical:
        pd, vd, ad = exp.pd
        p = np.zeros_like(pd)
        for c, (_, idx, order) in enumerate(plant.layout):
            if order == 0:
                p[:, idx] = y[:, c]
        rates = {idx: c for c, (_, idx, order) in enumerate(plant.layout) if order == 1}
        v = np.gradient(p, h, axis=0)
        for idx, c in rates.items():
            v[:, idx] = y[:, c]
        a = np.gradient(v, h, axis=0)
        gear = plant.gear(plant.p_true)
        x = np.hstack([p * gear, v * gear])
        ep, ep_dot, ep_ddot = pd - p, vd - v, ad - a
    return Measured(t=exp.t, h=h, e=e, edot=edot, x=x, ep=ep, ep_dot=ep_dot, ep_ddot=ep_ddot)


def write_input(path: Path, t: np.ndarray, u: np.ndarray, names: list[str]) -> None:
    """An input file: a ``t`` column and one column per input channel (floats exact)."""
    from ..rundir.writer import csv_line, write_atomic

    lines = [",".join(["t", *names]) + "\n"]
    lines += [csv_line([float(t[k]), *map(float, u[k])]) for k in range(len(t))]
    write_atomic(path, "".join(lines))


def write_log(path: Path, columns: dict[str, np.ndarray], units: dict | None = None) -> None:
    """A log as a lab would write it: CSV, Parquet or HDF5 by the file's suffix."""
    units = units or {}
    header = {name: f"{name} [{units[name]}]" if units.get(name) else name for name in columns}
    suffix = Path(path).suffix.lower()
    tmp = Path(path).with_name(f".{Path(path).name}.{os.getpid()}.tmp{suffix}")
    if suffix in (".h5", ".hdf5"):
        import h5py

        with h5py.File(tmp, "w") as f:
            for name, values in columns.items():
                ds = f.create_dataset(name, data=np.asarray(values, float))
                if units.get(name):
                    ds.attrs["units"] = units[name]
    else:
        import pandas as pd

        frame = pd.DataFrame({header[k]: np.asarray(v, float) for k, v in columns.items()})
        if suffix in (".parquet", ".pq"):
            frame.to_parquet(tmp, index=False)
        else:
            frame.to_csv(tmp, index=False, float_format="%.17g")
    os.replace(tmp, path)
