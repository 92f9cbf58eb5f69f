"""Analysis from measured trials: what experimentalists do before and while learning.

* :func:`potential`: from several trials of the same input (feedback only, before any
  learning), the error splits into its trial-invariant part, the mean over the trials (what
  ILC can remove: it repeats), and its trial-varying part, the spread about the mean (what it
  cannot: noise, disturbances that do not repeat). Per frequency, the band where the
  invariant part dominates is where learning pays; the varying part's RMS is the least
  error ILC can reach (optimistic: a learning law adds some of the noise it learns from).
  This is the "ILC potential" analysis of the motion-control literature.
* :func:`measured_response`: the plant's frequency response from logged trials. Every trial
  starts from the same rest, so the change between two trials' outputs is the plant's
  response, from rest, to the change of their inputs: dy = g * du, exactly, over the
  trial (the reference's own response and the repeating disturbance cancel). The impulse
  response g is fitted to the changes between every pair of consecutive trials at once
  (least squares, all trials averaged in one fit) and G(f) is its transform: no window and
  no leakage, which a Welch estimate of a short trial that ends mid-response has (its
  H1 = S_yu / S_uu was off by 100 % from 1 Hz up on the rehearsal). Per frequency come the
  coherence, gamma^2 = 1 - S_rr / S_yy (the share of the output changes' power the
  response explains, r the residual, Welch segments averaged over every change: H1's
  coherence), and the estimate's standard error from the fit.
* :func:`measured_test`: the law's frequency test sup |Q (1 - L G)| < 1 with the law
  exactly as run (Q and L as :func:`ilcbench.analysis.frequency_value` evaluates them for
  ``ilcbench check``: the learning filter, lookahead, gains) on the measured G, judged only
  at frequencies where the measurement is good (coherence >= :data:`MIN_COHERENCE` and a
  relative standard error <= :data:`MAX_RELATIVE_ERROR`); the others are reported as not
  judged. Advice (a lower cutoff, a smaller gain) is given only where the test fails.
"""

from __future__ import annotations

from pathlib import Path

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


MIN_COHERENCE = 0.5          # gamma^2 below this: the frequency is not judged
MAX_RELATIVE_ERROR = 0.1     # a standard error of G above 10 % of |G|: not judged
MAX_TAPS = 600               # the longest impulse response fitted (samples)


def _changes(u: np.ndarray, y: np.ndarray):
    u, y = np.asarray(u, float), np.asarray(y, float)
    if u.ndim == 2:
        u, y = u[:, :, None], y[:, :, None]
    if len(u) < 2:
        raise ValueError("a measured response needs at least two trials")
    du, dy = np.diff(u, axis=0), np.diff(y, axis=0)
    keep = np.ptp(du, axis=1).max(axis=1) > 0
    if not keep.any():
        raise ValueError("the input never changed between trials: nothing excites the plant")
    return du[keep], dy[keep]


def measured_response(u: np.ndarray, y: np.ndarray, h: float, taps: int | None = None,
                      nperseg: int | None = None) -> dict:
    """The plant's response from trials' inputs u (K, N+1, nu) and outputs y (K, N+1, ny)
    (or (K, N+1) for one channel), from the changes between consecutive trials.

    The impulse response g (``taps`` samples, default the trial's N+1 up to
    :data:`MAX_TAPS`: exact, no truncation) solves dy = g * du for every change at once, by
    least squares (a relative ridge of 1e-12 keeps unexcited directions finite and their
    variance large);
    G(f) = sum_k g_k e^{-j 2 pi f k h} on Welch's frequency grid (``nperseg``, default the
    trial up to 256 samples). Returns ``hz`` (F,), ``G`` (F, ny, nu), ``std`` (F, ny, nu)
    its standard error (the residual's variance through the fit), ``coherence`` (F, ny)
    gamma^2 = 1 - S_rr / S_yy, ``changes`` (how many trial changes), ``noise_rms`` (ny,)
    the residual's RMS."""
    from scipy.linalg import toeplitz
    from scipy.signal import welch

    du, dy = _changes(u, y)
    m, n1, nu = du.shape
    ny = dy.shape[2]
    top = min(taps or n1, n1, MAX_TAPS)
    blocks = [np.hstack([toeplitz(du[k, :, j], np.zeros(top)) for j in range(nu)])
              for k in range(m)]
    A = sum(T.T @ T for T in blocks)
    b = sum(T.T @ dy[k] for k, T in enumerate(blocks))
    # the response as long as the trial: exact for changes from rest. A shorter one (which
    # Akaike's FPE would pick where the changes are alike) has a bias its standard error
    # does not show: 14 % at 4 Hz on a rehearsal whose stated error was 7 %
    lengths = [top]
    best = None
    for n in lengths:
        p = nu * n
        if m * n1 <= p:
            continue
        cols = np.concatenate([np.arange(j * top, j * top + n) for j in range(nu)])
        s, V = np.linalg.eigh(A[np.ix_(cols, cols)])
        s = np.maximum(s, 0.0) + 1e-12 * max(float(s.max()), 1e-300)
        inverse = (V / s) @ V.T
        g = inverse @ b[cols]                                      # (nu n, ny)
        r = np.stack([dy[k] - T[:, cols] @ g for k, T in enumerate(blocks)])
        dof = m * n1 - p
        sigma2 = np.sum(r ** 2, axis=(0, 1)) / dof                 # (ny,)
        fpe = float(np.sum(sigma2)) * (1 + p / (m * n1)) / (1 - p / (m * n1))
        if best is None or fpe < best[0]:
            best = (fpe, n, inverse, g, r, dof, sigma2)
    if best is None:
        raise ValueError(f"{m} trial change(s) of {n1} samples cannot fit a response of "
                         f"{lengths[0]} samples per input; record more trials")
    _, n, inverse, g, r, dof, sigma2 = best
    seg = min(nperseg or min(n1, 256), n1)
    hz, syy = welch(dy, fs=1.0 / h, nperseg=seg, axis=1)    # (m, F, ny)
    _, srr = welch(r, fs=1.0 / h, nperseg=seg, axis=1)
    with np.errstate(all="ignore"):
        coh = 1.0 - srr.sum(axis=0) * (m * n1 / dof) / syy.sum(axis=0)
    coh = np.clip(np.nan_to_num(coh, nan=0.0), 0.0, 1.0)
    phi = np.exp(-1j * np.outer(2 * np.pi * hz * h, np.arange(n)))     # (F, n)
    G = np.empty((len(hz), ny, nu), complex)
    std = np.empty((len(hz), ny, nu))
    for j in range(nu):
        cols = slice(j * n, (j + 1) * n)
        G[:, :, j] = phi @ g[cols]
        quad = np.real(np.einsum("fi,ij,fj->f", phi, inverse[cols, cols], phi.conj()))
        std[:, :, j] = np.sqrt(np.maximum(quad, 0.0))[:, None] * np.sqrt(sigma2)[None]
    return {"hz": hz, "G": G, "std": std, "coherence": coh, "changes": int(m), "taps": n,
            "noise_rms": np.sqrt(sigma2)}


def judged(response: dict, min_coherence: float = MIN_COHERENCE,
           max_relative_error: float = MAX_RELATIVE_ERROR) -> np.ndarray:
    """Per frequency: whether the measurement is good enough to judge there (f > 0, finite,
    coherence >= ``min_coherence`` on every output, standard error <= ``max_relative_error``
    of |G| on every channel pair); a response without coherence or std (read from a file
    that has none) is judged wherever it is finite."""
    G = np.asarray(response["G"])
    G = G.reshape(len(G), -1)
    ok = (np.asarray(response["hz"]) > 0) & np.all(np.isfinite(G), axis=1)
    coh = response.get("coherence")
    if coh is not None:
        ok &= np.all(np.reshape(coh, (len(G), -1)) >= min_coherence, axis=1)
    std = response.get("std")
    if std is not None:
        with np.errstate(all="ignore"):
            rel = np.reshape(std, G.shape) / np.abs(G)
        ok &= np.all(rel <= max_relative_error, axis=1)
    return ok


def _ranges(f: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    """The runs of ``mask`` over the grid f as [first, last] Hz."""
    out, start = [], None
    for i, flag in enumerate(mask):
        if flag and start is None:
            start = i
        if start is not None and (not flag or i == len(mask) - 1):
            stop = i if flag else i - 1
            out.append([float(f[start]), float(f[stop])])
            start = None
    return out


def _say_ranges(ranges: list[list[float]], limit: int = 4) -> str:
    said = [f"{a:.3g}" if a == b else f"{a:.3g}..{b:.3g}" for a, b in ranges[:limit]]
    return ", ".join(said) + (f" and {len(ranges) - limit} more" if len(ranges) > limit
                              else "") + " Hz"


def measured_test(exp, hz: np.ndarray, G: np.ndarray, ok: np.ndarray | None = None,
                  min_coherence: float = MIN_COHERENCE,
                  max_relative_error: float = MAX_RELATIVE_ERROR,
                  std: np.ndarray | None = None) -> dict:
    """The law's frequency test sup |Q (1 - L G)| < 1 of ``exp`` (its law exactly as run:
    :func:`ilcbench.analysis.frequency_value`, which ``ilcbench check`` uses on the model)
    on a measured SISO response G at ``hz``, judged where ``ok`` (default: everywhere
    finite above 0 Hz); the band where it fails, the frequencies not judged, and advice only
    where it fails."""
    from ..analysis import frequency_value

    hz = np.asarray(hz, float)
    G = np.asarray(G).reshape(len(hz))
    ok = (hz > 0) & np.isfinite(G) if ok is None else np.asarray(ok, bool)
    w = 2 * np.pi * hz
    if frequency_value(exp, w[:1] if len(w) else np.ones(1), np.ones(1)) is None:
        raise ValueError(f"law '{exp.law.kind}' on this plant has no frequency-domain form "
                         f"(Q, L): the frequency test needs a SISO linear model and a law "
                         f"with one")
    skipped = _ranges(hz, (hz > 0) & ~ok)
    excluded = {"count": int(((hz > 0) & ~ok).sum()), "hz": skipped,
                "rule": f"coherence < {min_coherence:g} or standard error > "
                        f"{100 * max_relative_error:g} % of |G|"}
    if not ok.any():
        raise ValueError(f"no frequency where the measured response is good enough to judge "
                         f"({excluded['rule']} at every one); excite the plant more (larger "
                         f"input changes, more trials)")
    fo, Go = hz[ok], G[ok]
    value = frequency_value(exp, w[ok], Go)
    fails = value >= 1.0
    band = _ranges(fo, fails) if fails.any() else None
    i = int(np.argmax(value))
    out = {"sup": float(value[i]), "at_hz": float(fo[i]),
           "band_hz": [band[0][0], band[-1][1]] if band else None, "failing_hz": band,
           "holds": band is None, "judged": int(ok.sum()), "excluded": excluded,
           "judged_hz": [float(fo.min()), float(fo.max())], "advice": None}
    unresolved = None
    if std is not None:          # the test's own uncertainty from G's: |Q L| std(G)
        std = np.reshape(std, len(hz))
        terms = _terms(exp, w[ok])
        out["sup_std"] = float(np.abs(terms[0] * terms[1])[i] * std[ok][i])
        # where G is not judged, the test is bounded by G's two standard errors; a
        # frequency where that bound reaches 1 leaves the verdict not established
        rest = (hz > 0) & ~ok & np.isfinite(G) & np.isfinite(std)
        if rest.any():
            Q, L = _terms(exp, w[rest])
            bound = np.abs(Q) * (np.abs(1.0 - L * G[rest]) + 2 * np.abs(L) * std[rest])
            if np.any(bound >= 1.0):
                unresolved = _ranges(hz[rest], bound >= 1.0)
                out["holds"] = False
    out["unresolved_hz"] = unresolved
    if band:
        out["advice"] = advice(exp, w[ok], Go, fo)
    said = (f"measured sup|Q(1 - LG)| = {value[i]:.4g} at {fo[i]:.4g} Hz"
            + (f" (+- {out['sup_std']:.2g})" if "sup_std" in out else "")
            + f" over {ok.sum()} judged frequencies ({fo.min():.3g}..{fo.max():.3g} Hz): "
            + (f"fails on {_say_ranges(band)}" if band else
               "< 1 at every one (monotone in the frequency domain)"))
    if excluded["count"]:
        said += (f"; {excluded['count']} frequencies not judged ({excluded['rule']}): "
                 f"{_say_ranges(skipped)}")
    if unresolved and not band:
        said += (f"; not established: at {_say_ranges(unresolved)} the measurement cannot "
                 f"rule out |Q(1 - LG)| >= 1 (G within two standard errors): excite the "
                 f"plant more there (more trials, larger changes)")
    out["summary"] = said
    out["curve"] = {"hz": fo.tolist(), "value": value.tolist(), "gain": np.abs(Go).tolist()}
    return out


def _terms(exp, w):
    from ..analysis import law_terms_at

    return law_terms_at(exp, w)


def advice(exp, w: np.ndarray, G: np.ndarray, f: np.ndarray) -> str:
    """What makes the measured test pass, from the same G at the judged frequencies: the
    highest Butterworth cutoff (the law's own filter's, lowered, or a new order-2 zero-phase
    one) and the largest share of the learning gain that give sup |Q (1 - L G)| < 1."""
    from ..analysis import frequency_value
    from ..laws.filters import LearningFilter
    from ..spec.model import FilterSpec

    law = exp.law
    said = []
    spec = law.spec.filter
    if spec is None or spec.cutoff is not None:
        top = spec.cutoff if spec is not None else 0.5 / exp.engine.h
        base = spec if spec is not None else FilterSpec(cutoff=top)
        found = None
        for c in top * 0.98 ** np.arange(1, 400):
            if c < 0.5 * f.min():
                break
            try:
                q = LearningFilter(base.model_copy(update={"cutoff": float(c)}),
                                   exp.engine.h, exp.engine.N + 1)
            except Exception:            # noqa: BLE001  (a design the grid cannot take)
                continue
            if np.max(frequency_value(exp, w, G, learning_filter=q)) < 1.0:
                found = float(c)
                break
        if found is not None and spec is not None:
            said.append(f"lower the learning filter's cutoff from {spec.cutoff:.4g} Hz to "
                        f"{found:.3g} Hz")
        elif found is not None:
            said.append(f"add a learning filter: filter: {{cutoff: {found:.3g}}} (order 2, "
                        f"zero phase)")
        else:
            said.append("no lower cutoff makes it pass on the judged frequencies (it fails "
                        "where the filter passes everything)")
    for share in np.linspace(0.98, 0.02, 49):
        if np.max(frequency_value(exp, w, G, gain=float(share))) < 1.0:
            said.append(f"or scale the learning gain by {share:.2f} (e.g. L or alpha x "
                        f"{share:.2f})")
            break
    return "; ".join(said)


def frequency_check(exp, u: np.ndarray, y: np.ndarray, min_coherence: float = MIN_COHERENCE,
                    max_relative_error: float = MAX_RELATIVE_ERROR,
                    taps: int | None = None, nperseg: int | None = None) -> dict:
    """The measured response of trials u, y (:func:`measured_response`) and the law's test on
    it (:func:`measured_test`)."""
    response = measured_response(u, y, exp.engine.h, taps, nperseg)
    return judge_response(exp, response, min_coherence, max_relative_error)


def judge_response(exp, response: dict, min_coherence: float = MIN_COHERENCE,
                  max_relative_error: float = MAX_RELATIVE_ERROR) -> dict:
    """:func:`measured_test` on a :func:`measured_response`, with its coherence and noise."""
    ok = judged(response, min_coherence, max_relative_error)
    out = measured_test(exp, response["hz"], response["G"][:, 0, 0], ok, min_coherence,
                        max_relative_error, std=response["std"][:, 0, 0])
    out["curve"]["coherence"] = response["coherence"][ok, 0].tolist()
    out["noise_rms"] = float(response["noise_rms"][0])
    out["changes"] = response["changes"]
    return out


# --- a measured response on disk ------------------------------------------------------------

def _pair(exp, i: int, j: int) -> str:
    return f"{exp.plant.output_names[i]}/{exp.plant.input_names[j]}"


def write_frf(path, response: dict, exp) -> Path:
    """The measured response as CSV (``frequency [Hz]``, ``real``, ``imag``, ``std``,
    ``coherence``; MIMO: ``real y/u``, ``imag y/u``, ``std y/u`` per channel pair and
    ``coherence y`` per output) or MATLAB .mat (``frequency_hz``, ``G`` (F, ny, nu),
    ``std``, ``coherence``, ``inputs``, ``outputs``), by the suffix."""
    path = Path(path)
    hz, G, std, coh = (response[k] for k in ("hz", "G", "std", "coherence"))
    ny, nu = G.shape[1:]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mat":
        from scipy.io import savemat

        savemat(path, {"frequency_hz": hz, "G": G, "std": std, "coherence": coh,
                       "inputs": list(exp.plant.input_names),
                       "outputs": list(exp.plant.output_names)})
        return path
    cols = {"frequency [Hz]": hz}
    if ny == nu == 1:
        cols |= {"real": G[:, 0, 0].real, "imag": G[:, 0, 0].imag, "std": std[:, 0, 0],
                 "coherence": coh[:, 0]}
    else:
        for i in range(ny):
            for j in range(nu):
                name = _pair(exp, i, j)
                cols |= {f"real {name}": G[:, i, j].real, f"imag {name}": G[:, i, j].imag,
                         f"std {name}": std[:, i, j]}
            cols[f"coherence {exp.plant.output_names[i]}"] = coh[:, i]
    data = np.column_stack(list(cols.values()))
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")
    return path


def read_frf(path) -> dict:
    """A SISO measured response from CSV (a column ``frequency [Hz]`` (or ``frequency``,
    ``f``, ``hz``), ``real``, ``imag``, optionally ``std``, ``coherence``) or MATLAB .mat
    (a frequency vector ``frequency_hz``, ``f``, ``freq`` or ``frequency`` [Hz] and a
    complex ``G``, ``H``, ``frf`` or ``txy`` (tfestimate's), optionally ``coherence``,
    ``coh`` or ``cxy`` (mscohere's) and ``std``). Returns hz, G (F, 1, 1), and std and
    coherence where given."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    out = _read_mat(path) if path.suffix.lower() == ".mat" else _read_csv(path)
    if not len(out["hz"]) or not np.all(np.isfinite(out["hz"])):
        raise ValueError(f"{path}: the frequency vector is empty or not finite")
    out["G"] = out["G"].reshape(-1, 1, 1)
    if "std" in out:
        out["std"] = out["std"].reshape(-1, 1, 1)
    if "coherence" in out:
        out["coherence"] = out["coherence"].reshape(-1, 1)
    return out


def _first(path, d: dict, names, what):
    for name in names:
        if name in d:
            return d[name]
    if what is None:
        return None
    raise ValueError(f"{path}: no {what} (looked for {', '.join(names)}; found "
                     f"{', '.join(sorted(d))})")


def _read_mat(path: Path) -> dict:
    from scipy.io import loadmat

    raw = {k.lower(): v for k, v in loadmat(path).items() if not k.startswith("__")}
    hz = np.ravel(_first(path, raw, ("frequency_hz", "f", "freq", "frequency", "hz"),
                         "frequency vector")).astype(float)
    G = np.asarray(_first(path, raw, ("g", "h", "frf", "txy"), "response"))
    if G.size != hz.size:
        raise ValueError(f"{path}: the response has {G.size} values, the frequency vector "
                         f"{hz.size}; give a SISO response (one per frequency)")
    out = {"hz": hz, "G": np.ravel(G).astype(complex)}
    for key, names in (("coherence", ("coherence", "coh", "cxy")), ("std", ("std",))):
        v = _first(path, raw, names, None)
        if v is not None:
            out[key] = np.ravel(v).astype(float)
    return out


def _read_csv(path: Path) -> dict:
    with open(path, encoding="utf-8") as fh:
        header = [c.strip() for c in fh.readline().strip().split(",")]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.shape[1] != len(header):
        raise ValueError(f"{path}: {len(header)} column names, {data.shape[1]} columns")
    cols = {name.lower(): data[:, k] for k, name in enumerate(header)}
    if any(name.startswith("real ") for name in cols):
        raise ValueError(f"{path}: a MIMO response (columns per channel pair); the frequency "
                         f"test is for a SISO plant")
    out = {"hz": _first(path, cols, ("frequency [hz]", "frequency", "f", "hz"),
                        "frequency column"),
           "G": _first(path, cols, ("real",), "column 'real'")
           + 1j * _first(path, cols, ("imag",), "column 'imag'")}
    for key in ("coherence", "std"):
        if key in cols:
            out[key] = cols[key]
    return out


def frf_report(found: dict, path) -> str:
    """``check --frf``'s lines: the test, advice where it fails, the verdict."""
    lines = [f"frequency: {found['summary']}"]
    if found["advice"]:
        lines.append(f"advice:    {found['advice']}")
    lines.append(f"verdict:   {'satisfied' if found['holds'] else 'violated'} (on the measured "
                 f"response {path})")
    return "\n".join(lines)


def check_frf(exp, path, min_coherence: float = MIN_COHERENCE,
              max_relative_error: float = MAX_RELATIVE_ERROR) -> dict:
    """The law's frequency test of ``exp`` on a measured response read from ``path``
    (:func:`read_frf`), judged where its coherence and standard error (if it gives them)
    are good enough."""
    response = read_frf(path)
    ok = judged(response, min_coherence, max_relative_error)
    std = response.get("std")
    return measured_test(exp, response["hz"], response["G"][:, 0, 0], ok, min_coherence,
                         max_relative_error, std=None if std is None else std[:, 0, 0])


def from_session(session, min_coherence: float = MIN_COHERENCE,
                 max_relative_error: float = MAX_RELATIVE_ERROR) -> dict:
    """Both analyses on a session's recorded trials: the potential on the largest group of
    accepted trials that were sent the same input, the measured response from the accepted
    trials in order (``response``: :func:`measured_response`, None where there is none)
    and the law's frequency test on it (``frequency``)."""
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
    out["response"] = None
    if len(order) < 2:
        out["frequency"] = {"summary": "not available: two accepted trials are needed"}
        return out
    try:
        out["response"] = measured_response(data["u"][order], data["y"][order], exp.engine.h)
    except ValueError as exc:
        out["frequency"] = {"summary": f"not available: {exc}"}
        return out
    if exp.plant.nu != 1 or exp.plant.ny != 1:
        out["frequency"] = {"summary": "not available: the frequency test is for a SISO plant "
                            "(the measured response is there for --frf)"}
        return out
    try:
        out["frequency"] = judge_response(exp, out["response"], min_coherence,
                                         max_relative_error)
    except ValueError as exc:
        out["frequency"] = {"summary": f"not available: {exc}"}
    return out
