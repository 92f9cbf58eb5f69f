"""Analysis from measured trials: what experimentalists do before and while learning.

* :func:`potential`: from several trials of the same input (feedback only, before any
  learning), the error splits into its trial-invariant part, the mean over the trials (what
  ILC can remove: it repeats), and its trial-varying part, the spread about the mean (what it
  cannot: noise, disturbances that do not repeat). Per frequency, the band where the
  invariant part dominates is where learning pays; the varying part's RMS is the least
  error ILC can reach (optimistic: a learning law adds some of the noise it learns from).
  This is the "ILC potential" analysis of the motion-control literature.
* :func:`frequency_check`: the plant's frequency response estimated from logged trials
  (the H1 estimator G = S_yu / S_uu of scipy.signal's ``csd`` and ``welch``, on the changes
  between consecutive trials, so that the reference's own response and the repeating
  disturbance cancel), and the learning law's test sup |Q (1 - L G)| < 1 evaluated on it,
  with its failing band: a learning filter chosen from data rather than from a model.
"""

from __future__ import annotations

import numpy as np


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def potential(errors: np.ndarray, h: float) -> dict:
    """``errors``: (K >= 2 trials, N+1 samples, channels) of trials with the same input."""
    e = np.asarray(errors, float)
    if e.ndim == 2:
        e = e[:, :, None]
    k = e.shape[0]
    if k < 2:
        raise ValueError("the potential analysis needs at least two trials of the same input")
    invariant = e.mean(axis=0)
    varying = e - invariant
    unbiased = np.sqrt(k / (k - 1))           # the spread about a mean of K trials
    f = np.fft.rfftfreq(e.shape[1], h)
    spec_inv = np.abs(np.fft.rfft(invariant, axis=0)) / e.shape[1]
    spec_var = np.sqrt(np.mean(np.abs(np.fft.rfft(varying, axis=1)) ** 2, axis=0)) \
        * unbiased / e.shape[1]
    inv, var = spec_inv.sum(axis=1), spec_var.sum(axis=1)
    pays = inv > var
    band = [float(f[pays].min()), float(f[pays].max())] if pays.any() else None
    out = {"trials": k, "rms_total": _rms(e), "rms_invariant": _rms(invariant),
           "rms_varying": _rms(varying) * unbiased,
           "max_invariant": float(np.max(np.linalg.norm(invariant, axis=1))),
           "max_varying": float(np.median(np.max(np.linalg.norm(varying, axis=2), axis=1)))
           * unbiased, "band_hz": band,
           "curve": {"hz": f.tolist(), "invariant": inv.tolist(), "varying": var.tolist()}}
    share = out["rms_invariant"] ** 2 / max(out["rms_total"] ** 2, 1e-300)
    out["summary"] = (f"{k} trials: RMS error {out['rms_total']:.4g}, of which trial-invariant "
                      f"{out['rms_invariant']:.4g} ({100 * share:.0f} % of the power: what ILC "
                      f"can remove) and trial-varying {out['rms_varying']:.4g} (what it "
                      f"cannot: the least RMS error learning can reach)"
                      + (f"; the invariant part dominates on {band[0]:.3g}..{band[1]:.3g} Hz"
                         if band else "; the varying part dominates at every frequency"))
    return out


def measured_response(u: np.ndarray, y: np.ndarray, h: float, nperseg: int | None = None):
    """(f [Hz], G(f), coherence) of a SISO plant from trials' inputs and outputs (K, N+1),
    from the changes between consecutive trials."""
    from scipy.signal import coherence, csd, welch

    u, y = np.asarray(u, float), np.asarray(y, float)
    if u.ndim == 3:
        u, y = u[:, :, 0], y[:, :, 0]
    if len(u) < 2:
        raise ValueError("a measured response needs at least two trials")
    du, dy = np.diff(u, axis=0), np.diff(y, axis=0)
    keep = np.ptp(du, axis=1) > 0
    if not keep.any():
        raise ValueError("the input never changed between trials: nothing excites the plant")
    du, dy = du[keep].ravel(), dy[keep].ravel()
    n = nperseg or min(256, u.shape[1])
    f, suu = welch(du, fs=1.0 / h, nperseg=n)
    _, syu = csd(du, dy, fs=1.0 / h, nperseg=n)
    _, coh = coherence(du, dy, fs=1.0 / h, nperseg=n)
    with np.errstate(all="ignore"):
        G = syu / suu
    return f, G, coh


def frequency_check(law, u: np.ndarray, y: np.ndarray, h: float, min_coherence: float = 0.5,
                    nperseg: int | None = None) -> dict:
    """sup |Q (1 - L G_measured)| over the frequencies where the measurement is coherent,
    with the band where it is >= 1; ``law.frequency`` gives Q and L."""
    f, G, coh = measured_response(u, y, h, nperseg)
    w = 2 * np.pi * f
    ok = (f > 0) & (coh >= min_coherence) & np.isfinite(G)
    if not ok.any():
        raise ValueError(f"no frequency where the measured response is coherent (>= "
                         f"{min_coherence}); excite the plant more (larger input changes)")
    terms = law.frequency(G[ok], w[ok])
    if terms is None:
        raise ValueError(f"law '{law.kind}' has no frequency-domain form (Q, L)")
    Q, L = terms
    value = np.abs(Q * (1.0 - L * G[ok]))
    fails = value >= 1.0
    fo = f[ok]
    band = [float(fo[fails].min()), float(fo[fails].max())] if fails.any() else None
    i = int(np.argmax(value))
    summary = (f"measured sup|Q(1 - LG)| = {value[i]:.4g} at {fo[i]:.4g} Hz over "
               f"{ok.sum()} coherent frequencies: "
               + (f"fails on {band[0]:.4g}..{band[1]:.4g} Hz (lower the filter's cutoff "
                  f"below {band[0]:.3g} Hz)" if band else "< 1 at every one (monotone in "
                                                            "the frequency domain)"))
    return {"sup": float(value[i]), "at_hz": float(fo[i]), "band_hz": band,
            "holds": band is None, "summary": summary,
            "curve": {"hz": fo.tolist(), "value": value.tolist(),
                      "gain": np.abs(G[ok]).tolist(), "coherence": coh[ok].tolist()}}


def from_session(session) -> dict:
    """Both analyses on a session's recorded trials: the potential on the largest group of
    accepted trials that were sent the same input, the frequency check on the accepted
    trials in order."""
    import h5py

    from ..rundir import layout

    exp = session.experiment
    ledger = session.ledger()
    rows = {t["trial"]: i for i, t in enumerate(ledger["trials"])}
    accepted = [t for t in ledger["trials"] if t["accepted"]]
    with h5py.File(session.path / layout.TRIALS, "r", locking=False) as fh:
        grp = fh[layout.ITERATIONS]
        data = {name: grp[name][()] for name in ("u", "y", "e")}
    out: dict = {}
    groups: dict[str, list[int]] = {}
    for t in accepted:
        groups.setdefault(t["input_sha256"], []).append(rows[t["trial"]])
    same = max(groups.values(), key=len) if groups else []
    if len(same) >= 2:
        out["potential"] = potential(data["e"][same][:, :, exp.tracked], exp.engine.h)
    else:
        out["potential"] = {"summary": "not available: record two or more trials of the same "
                            "input (e.g. the first input again, or with learning off)"}
    order = [rows[t["trial"]] for t in accepted]
    if exp.plant.nu == 1 and exp.plant.ny == 1 and len(order) >= 2:
        try:
            out["frequency"] = frequency_check(exp.law, data["u"][order], data["y"][order],
                                               exp.engine.h)
        except ValueError as exc:
            out["frequency"] = {"summary": f"not available: {exc}"}
    else:
        out["frequency"] = {"summary": "not available: a SISO plant and two accepted trials "
                            "are needed"}
    return out
