"""A rehearsal: the session protocol driven against a simulated machine, so that the whole
workflow (inputs out, logs in, alignment, gates, notebook) runs without hardware.

The machine is ``plant.rehearsal.plant`` (default: the model) simulated on a grid of the
log's own rate; each trial's input is the session's next input held or interpolated as the
law says, the output is delayed by ``delay`` (a transport delay of the machine: part of the
plant, which the learning must cope with), noise of ``noise`` is added, and the log's time
stamps run on their own clock (``clock_offset``, ``jitter``) from ``lead`` seconds before the
trial to ``tail`` seconds after it. The log carries the input applied beside the outputs
(unless ``log_input: false``) and, where the spec declares one (``plant.log.trigger``), a
trigger column high while the trial runs, as rigs log them. It is written to a file and
recorded through exactly the path a real log takes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UsageError


class Machine:
    """The simulated machine of a session's spec (``plant.rehearsal``)."""

    def __init__(self, exp, seed: int = 0, **settings):
        """``settings``: fields of ``plant.rehearsal`` to change (a stand-in rig's own
        delay, lead, tail, clock offset, whether it logs the input)."""
        from ..runner import prepare

        machine = exp.machine
        if machine is None:
            raise UsageError("a rehearsal needs a plant of kind external (with a model or "
                             "plant.rehearsal.plant)")
        self.settings = settings = machine.spec.rehearsal.model_copy(update=settings)
        self.trigger = machine.spec.log.trigger
        plant = settings.plant or machine.spec.model
        if plant is None:
            raise UsageError("a rehearsal needs a plant to simulate: give plant.model or "
                             "plant.rehearsal.plant")
        spec = exp.spec.to_dict()
        h = 1.0 / settings.rate
        plant = dict(plant)
        if "h" in plant:                     # a sampled model: sample it at the log's rate
            plant["h"] = h
        nu, ny = exp.plant.nu, exp.plant.ny
        T = exp.spec.grid.T + settings.tail          # the log goes on a little after the trial
        fine = spec | {"plant": plant, "grid": {"T": round(T * settings.rate) * h, "h": h},
                       "law": {"kind": "p_type", "gains": {"L": [[0.0] * ny] * nu}},
                       "noise": {}, "name": f"{exp.spec.name}-machine", "iterations": 0,
                       "safety": None}
        if "inputs" in _fields(plant):
            plant.setdefault("inputs", list(exp.plant.input_names))
            plant.setdefault("outputs", list(exp.plant.output_names))
        self.fine = prepare(fine)
        if tuple(self.fine.plant.output_names) != tuple(exp.plant.output_names):
            raise UsageError(f"plant.rehearsal.plant's outputs {self.fine.plant.output_names}"
                             f" are not the machine's {exp.plant.output_names}")
        self.exp = exp
        self.rng = np.random.default_rng(seed)

    def log(self, u: np.ndarray, path: Path, spike: float = 0.0) -> Path:
        """Run one trial with the input u (on the session grid); write its log to path.
        ``spike``: an outlier, added to the outputs over the middle tenth of the trial."""
        s, exp, fine = self.settings, self.exp, self.fine
        tf = fine.t
        if exp.law.interpolation == "hold":      # and after the trial, its last value held
            k = np.minimum(np.floor(tf / exp.engine.h + 1e-9).astype(int), len(exp.t) - 1)
            uf = u[k]
        else:
            uf = np.column_stack([np.interp(tf, exp.t, u[:, j]) for j in range(u.shape[1])])
        data, _, y = fine.trial(0, uf)
        if y is None:
            raise UsageError("the rehearsal's machine blew up on this input")
        y = np.column_stack([np.interp(tf - s.delay, tf, y[:, j], left=y[0, j])
                             for j in range(y.shape[1])])
        lead = np.arange(-int(round(s.lead * s.rate)), 0) / s.rate
        t = np.concatenate([lead, tf])
        y = np.vstack([np.repeat(y[:1], len(lead), axis=0), y])
        ua = np.vstack([np.zeros((len(lead), uf.shape[1])), uf])
        y = y + self.rng.uniform(-s.noise, s.noise, y.shape) if s.noise else y
        if spike:
            mid = (t > 0.45 * tf[-1]) & (t < 0.55 * tf[-1])
            y[mid] += spike
        stamps = s.clock_offset + t + (self.rng.uniform(-s.jitter, s.jitter, len(t))
                                       if s.jitter else 0.0)
        from .trial import write_log

        columns = {"time": stamps}
        if self.trigger:                      # high while the trial runs
            columns[self.trigger] = ((t >= -1e-12) & (t <= tf[-1] - s.tail + 1e-12)) \
                .astype(float)
        if s.log_input:
            columns |= {n: ua[:, j] for j, n in enumerate(exp.plant.input_names)}
        columns |= {n: y[:, j] for j, n in enumerate(exp.plant.output_names)}
        write_log(path, columns, exp.plant.units)
        return path


def _fields(plant: dict) -> set:
    from ..plants import PLANTS

    try:
        return set(PLANTS.get(str(plant.get("kind"))).Spec.model_fields)
    except KeyError:
        return set()


def rehearse(spec, overrides=(), out=None, trials: int | None = None, outliers=(),
             spike: float = 1.0, seed: int = 0, results_root="results", argv=None,
             on_trial=None):
    """A session of ``spec`` against its simulated machine: start, then until the planned
    trials are accepted (or ``trials`` are recorded) the next input is run on the machine,
    logged to ``out/rehearsal/`` and recorded; the trials in ``outliers`` get a spike of
    ``spike`` in their outputs and are rejected as outliers (so the session records one
    more trial for each). Returns the :class:`~ilcbench.machine.session.Session`."""
    from ..runner import prepare
    from .gates import GateRefused
    from .session import Session

    exp = prepare(spec, list(overrides))       # once: the outliers are checked against it
    planned = exp.spec.iterations + 1
    n = planned + len(set(outliers)) if trials is None else trials
    wrong = [k for k in outliers if not 0 <= k < n]
    if wrong:                        # said before any directory is made
        raise UsageError(f"--outlier {wrong[0]}: the rehearsal runs trials 0 to {n - 1}")
    session = Session.start(spec, out=out, overrides=overrides, results_root=results_root,
                            argv=argv, experiment=exp)
    machine = Machine(session.experiment, seed)
    suffix = {"csv": ".csv", "parquet": ".parquet", "hdf5": ".h5"}[machine.settings.format]
    folder = session.path / "rehearsal"
    folder.mkdir(exist_ok=True)
    for k in range(n):
        if session.status(repair=False)["next_input"] is None:
            break
        _, u = session.next_input()
        log = machine.log(u, folder / f"machine_log_{k:03d}{suffix}",
                          spike=spike if k in outliers else 0.0)
        refused = None
        try:
            session.record(log, note="rehearsal" + (": an outlier" if k in outliers else ""))
        except GateRefused as exc:
            refused = exc
        if k in outliers:     # as an operator would: the outlier is rejected, learning goes on
            session.reject(k, "rehearsal: an outlier (a spike in the outputs)")
        if on_trial:
            on_trial(session.ledger()["trials"][-1], refused=refused)
        if refused is not None and k not in outliers:
            break
    return session
