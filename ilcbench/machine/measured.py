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

from ..errors import IlcbenchError, UsageError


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


class NotEstablished(IlcbenchError, ValueError):
    """The measured test cannot be judged (no frequency good enough, no (Q, L) form): the
    condition is not established, exit 1."""

    exit_code = 1


class UnusableResponse(UsageError, ValueError):
    """A measured-response file that cannot be read as one: exit 2."""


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


def _one_thread():
    """BLAS on one thread: the fit's matrices are small, and OpenBLAS's threads on a busy
    machine made one Cholesky factorisation of 301 x 301 take 230 ms instead of 3."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:                 # pragma: no cover  (threadpoolctl is optional)
        from contextlib import nullcontext

        return nullcontext()
    return threadpool_limits(1, user_api="blas")


def _tc_fit(C: np.ndarray, b: np.ndarray, yy: float, nobs: int, nu: int, n: int,
            sigma2: float | None):
    """One output's TC-kernel fit (Chen, Ohlsson & Ljung 2012; MATLAB impulseest's default
    kernel): the prior g_j ~ N(0, c_j P), P_ik = lambda^max(i,k) (the response decays
    exponentially and smoothly), hyperparameters (c_j per input, lambda shared, and sigma2
    where it is not given) by the marginal likelihood (empirical Bayes). P = U D U^T, U the
    upper-triangular ones, D = diag(lambda^k (1 - lambda)) (the last lambda^n), so
    F = U D^1/2 factors it exactly; ``C`` = U^T A U and ``b`` = U^T Phi^T dy per input
    block (cumulative sums). Returns (s, chol(M), x): M = sigma2 I + diag(s) C diag(s),
    x = M^-1 (s b), the estimate g = U (s x), its posterior covariance
    sigma2 U diag(s) M^-1 diag(s) U^T; and (c, lambda, sigma2)."""
    from scipy.linalg import solve_triangular
    from scipy.optimize import minimize

    p = nu * n
    k = np.arange(1, n + 1)
    free = sigma2 is None

    def unpack(eta):
        lam = 1.0 / (1.0 + np.exp(-eta[nu]))
        d = lam ** k * (1.0 - lam)
        d[-1] = lam ** n
        s = np.sqrt(np.concatenate([np.exp(eta[j]) * d for j in range(nu)]))
        return s, lam, (float(np.exp(eta[nu + 1])) if free else sigma2)

    def factor(eta):
        s, lam, s2 = unpack(eta)
        M = s[:, None] * C * s[None, :]
        M[np.diag_indices(p)] += s2
        return s, s2, np.linalg.cholesky(M)

    def nll(eta):                    # -2 log p(dy | c, lambda, sigma2) less a constant
        try:
            s, s2, R = factor(eta)
        except np.linalg.LinAlgError:
            return np.inf
        z = solve_triangular(R, s * b, lower=True)
        return ((nobs - p) * np.log(s2) + 2 * np.sum(np.log(np.diag(R)))
                + max(yy - float(z @ z), 0.0) / s2)

    c0 = max(yy, 1e-300) / max(float(np.trace(C[::n, ::n])), 1e-300)  # g's scale
    s2_guess = np.log(sigma2 if not free else max(yy / nobs, 1e-300) * 1e-2)
    starts = []
    for c in c0 * 10.0 ** np.arange(-3, 4):
        for lam in (0.5, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995):
            eta = np.r_[[np.log(c)] * nu, np.log(lam / (1 - lam))]
            starts.append(np.r_[eta, s2_guess] if free else eta)
    start = min(starts, key=nll)
    eta = minimize(nll, start, method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 400 * len(start)}).x
    s, s2, R = factor(eta)
    x = np.linalg.solve(R.T, solve_triangular(R, s * b, lower=True))
    _, lam, _ = unpack(eta)
    return s, R, x, (np.exp(eta[:nu]), float(lam), float(s2))


def measured_response(u: np.ndarray, y: np.ndarray, h: float, taps: int | None = None,
                      nperseg: int | None = None) -> dict:
    """The plant's response from trials' inputs u (K, N+1, nu) and outputs y (K, N+1, ny)
    (or (K, N+1) for one channel), from the changes between consecutive trials.

    The impulse response g (``taps`` samples, default the trial's N+1 up to
    :data:`MAX_TAPS`: exact for changes from rest, no truncation) solves dy = g * du for
    every change at once, by regularised least squares with a TC ("tuned/correlated")
    kernel, its hyperparameters by the marginal likelihood (:func:`_tc_fit`: the standard
    of system identification, MATLAB impulseest's default): the data decide how long the
    response is, so an input that excites little (learning's smooth, shrinking changes)
    gives a well-conditioned estimate. Plain least squares of that length had a condition
    number of 2e5 on such data (DC 2.07 +- 1.43 against a true 2.40). The noise variance
    comes from plain least squares' residual (exact: unbiased whatever the conditioning)
    where there are twice as many samples as taps, else from the marginal likelihood too.
    G(f) = sum_k g_k e^{-j 2 pi f k h} on Welch's frequency grid (``nperseg``, default the
    trial up to 256 samples). Returns ``hz`` (F,), ``G`` (F, ny, nu), ``std`` (F, ny, nu)
    its standard error (the posterior's: where the data say little it is the prior's
    spread, so it is large there, never falsely small), ``coherence`` (F, ny)
    gamma^2 = 1 - S_rr / S_yy (r the residual, dof-corrected by the effective number of
    parameters), ``changes`` (how many trial changes), ``noise_rms`` (ny,) the noise's
    RMS, ``taps``, ``kernel`` (per output: c, lambda, the effective parameters, the decay
    time lambda^k reaches 1 % in)."""
    from scipy.linalg import solve_triangular, toeplitz
    from scipy.signal import welch

    du, dy = _changes(u, y)
    m, n1, nu = du.shape
    ny = dy.shape[2]
    n = max(1, min(taps or n1, n1, MAX_TAPS))
    p, nobs = nu * n, m * n1
    Phi = np.vstack([np.hstack([toeplitz(du[k, :, j], np.zeros(n)) for j in range(nu)])
                     for k in range(m)])
    Y = dy.reshape(nobs, ny)
    with _one_thread():
        A, B = Phi.T @ Phi, Phi.T @ Y
        C = np.cumsum(np.cumsum(A.reshape(nu, n, nu, n), axis=1), axis=3).reshape(p, p)
        Bc = np.cumsum(B.reshape(nu, n, ny), axis=1).reshape(p, ny)
        sigma2 = [None] * ny
        if nobs >= 2 * p:
            g_ls = np.linalg.lstsq(Phi, Y, rcond=None)[0]
            sigma2 = list(np.sum((Y - Phi @ g_ls) ** 2, axis=0) / (nobs - p))
        seg = min(nperseg or min(n1, 256), n1)
        hz, syy = welch(dy, fs=1.0 / h, nperseg=seg, axis=1)    # (m, F, ny)
        cphi = np.cumsum(np.exp(-1j * np.outer(2 * np.pi * hz * h, np.arange(n))), axis=1)
        G = np.empty((len(hz), ny, nu), complex)
        std = np.empty((len(hz), ny, nu))
        g = np.empty((p, ny))
        coh = np.empty((len(hz), ny))
        noise, kernel = np.empty(ny), []
        for i in range(ny):
            yy = float(Y[:, i] @ Y[:, i])
            if yy <= 0 or not np.any(Bc[:, i]):
                raise ValueError("the outputs never changed between trials")
            s, R, x, (c, lam, s2) = _tc_fit(C, Bc[:, i], yy, nobs, nu, n, sigma2[i])
            v = (s * x).reshape(nu, n)
            g[:, i] = np.cumsum(v[:, ::-1], axis=1)[:, ::-1].ravel()     # U (s x)
            r = (Y[:, i] - Phi @ g[:, i]).reshape(m, n1)
            hat = np.linalg.solve(R.T, solve_triangular(R, s[:, None] * C * s[None, :],
                                                        lower=True))
            dof = max(nobs - float(np.trace(hat)), 1.0)
            _, srr = welch(r, fs=1.0 / h, nperseg=seg, axis=1)
            with np.errstate(all="ignore"):
                coh[:, i] = 1.0 - srr.sum(axis=0) * (nobs / dof) / syy[:, :, i].sum(axis=0)
            for j in range(nu):
                cols = slice(j * n, (j + 1) * n)
                G[:, i, j] = np.exp(-1j * np.outer(2 * np.pi * hz * h, np.arange(n))) \
                    @ g[cols, i]
                W = np.zeros((len(hz), p), complex)
                W[:, cols] = cphi * s[cols]                          # phi U diag(s)
                Z = solve_triangular(R, W.T, lower=True)
                std[:, i, j] = np.sqrt(s2 * np.sum(np.abs(Z) ** 2, axis=0))
            noise[i] = np.sqrt(s2)
            kernel.append({"c": c.tolist(), "lambda": lam, "parameters": nobs - dof,
                           "decay_s": float(np.log(0.01) / np.log(lam) * h)
                           if 0 < lam < 1 else float("inf")})
    coh = np.clip(np.nan_to_num(coh, nan=0.0), 0.0, 1.0)
    return {"hz": hz, "G": G, "std": std, "coherence": coh, "changes": int(m), "taps": n,
            "noise_rms": noise, "kernel": kernel}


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
        raise NotEstablished(f"law '{exp.law.kind}' on this plant has no frequency-domain form "
                         f"(Q, L): the frequency test needs a SISO linear model and a law "
                         f"with one")
    skipped = _ranges(hz, (hz > 0) & ~ok)
    excluded = {"count": int(((hz > 0) & ~ok).sum()), "hz": skipped,
                "rule": f"coherence < {min_coherence:g} or standard error > "
                        f"{100 * max_relative_error:g} % of |G|"}
    if not ok.any():
        said = ""
        if std is not None:
            with np.errstate(all="ignore"):
                rel = np.reshape(std, len(hz)) / np.abs(G)
            rel = np.where((hz > 0) & np.isfinite(rel), rel, np.inf)
            if np.isfinite(rel).any():
                k = int(np.argmin(rel))
                said = (f"; its smallest standard error is {100 * rel[k]:.3g} % of |G| (at "
                        f"{hz[k]:.3g} Hz): more trials or larger input changes lower it "
                        f"(and `session analyse --frf` writes a session's response again "
                        f"with the current estimator)")
        raise NotEstablished(f"no frequency where the measured response is good enough to "
                             f"judge ({excluded['rule']} at every one){said}")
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
        raise UnusableResponse(f"{path}: no such file")
    try:
        out = _read_mat(path) if path.suffix.lower() == ".mat" else _read_csv(path)
    except UnusableResponse:
        raise
    except (ValueError, OSError, KeyError, IndexError, NotImplementedError) as exc:
        raise UnusableResponse(f"{path}: not a measured response ({exc})") from None
    if not len(out["hz"]) or not np.all(np.isfinite(out["hz"])):
        raise UnusableResponse(f"{path}: the frequency vector is empty or not finite")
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
    raise UnusableResponse(f"{path}: no {what} (looked for {', '.join(names)}; found "
                           f"{', '.join(sorted(d))})")


def _read_mat(path: Path) -> dict:
    from scipy.io import loadmat

    raw = {k.lower(): v for k, v in loadmat(path).items() if not k.startswith("__")}
    hz = np.ravel(_first(path, raw, ("frequency_hz", "f", "freq", "frequency", "hz"),
                         "frequency vector")).astype(float)
    G = np.asarray(_first(path, raw, ("g", "h", "frf", "txy"), "response"))
    if G.size != hz.size:
        raise UnusableResponse(f"{path}: the response has {G.size} values, the frequency "
                               f"vector {hz.size}; give a SISO response (one per frequency)")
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
        raise UnusableResponse(f"{path}: {len(header)} column names, {data.shape[1]} columns")
    cols = {name.lower(): data[:, k] for k, name in enumerate(header)}
    if any(name.startswith("real ") for name in cols):
        raise UnusableResponse(f"{path}: a MIMO response (columns per channel pair); the "
                               f"frequency test is for a SISO plant")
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


OUTLIER = 3.0      # a trial whose spread is this many times the group's median: left out


def _session_potential(exp, trials: list[dict], rows: dict, e: np.ndarray) -> dict:
    """The potential on the largest group of recorded trials sent byte-identical inputs
    (the same ``input_sha256``), rejected trials included: rejecting a trial keeps it out of
    learning, so the law sends the same input again (the usual way to repeat one), and the
    potential is the record's trial-to-trial variation, not learning. In a group of three
    or more, a trial whose RMS difference from the group's median error (per sample) is
    over :data:`OUTLIER` times the median trial's is an outlier and left out (with two,
    neither can be singled out). The summary says which trials it used and why any were left out."""
    groups: dict[str, list[dict]] = {}
    for t in trials:
        groups.setdefault(t["input_sha256"], []).append(t)
    same = max(groups.values(), key=len) if groups else []
    if len(same) < 2:
        return {"summary": "not available: record two or more trials of the same input (e.g. "
                           "the first input again, or with learning off; a rejected trial "
                           "counts, and rejecting one makes the law send its input again)",
                "trials_used": [], "left_out": []}
    err = np.stack([e[rows[t["trial"]]][:, exp.tracked] for t in same])
    left: list[dict] = []
    if len(same) >= 3:
        middle = np.median(err, axis=0)          # robust: an outlier does not move it
        spread = np.array([_rms(err[i] - middle) for i in range(len(same))])
        typical = float(np.median(spread))
        for i in np.flatnonzero(spread > OUTLIER * max(typical, 1e-300)):
            left.append({"trial": same[i]["trial"], "why": f"an outlier: its RMS difference from "
                         f"the group's median error is {spread[i] / typical:.1f} times the "
                         f"typical trial's"})
        keep = [i for i in range(len(same)) if same[i]["trial"] not in
                {d["trial"] for d in left}]
        same, err = [same[i] for i in keep], err[keep]
    out = potential(err, exp.engine.h)
    def name(t):
        why = f": {t['rejected_why']}" if t.get("rejected_why") else ""
        return str(t["trial"]) + ("" if t["accepted"] else f" (rejected{why})")

    named = ", ".join(name(t) for t in same)
    said = f"trials {named}, of the same input"
    if any(not t["accepted"] for t in same):
        said += " (a rejected trial counts: it is left out of learning, not of the record)"
    if left:
        said += "; left out: " + "; ".join(f"trial {d['trial']} ({d['why']})" for d in left)
    others = sorted({t["trial"] for g in groups.values() if g is not same for t in g}
                    - {d["trial"] for d in left} - {t["trial"] for t in same})
    if others:
        said += f"; the other trials ({_say_trials(others)}) had other inputs"
    out["summary"] = f"{said}: {out['summary']}"
    out["trials_used"] = [t["trial"] for t in same]
    out["left_out"] = left
    return out


def _say_trials(trials: list[int]) -> str:
    runs, start = [], None
    for i, k in enumerate(trials):
        if start is None:
            start = k
        if i == len(trials) - 1 or trials[i + 1] != k + 1:
            runs.append(str(start) if start == k else f"{start}-{k}")
            start = None
    return ", ".join(runs)


def from_session(session, min_coherence: float = MIN_COHERENCE,
                 max_relative_error: float = MAX_RELATIVE_ERROR) -> dict:
    """Both analyses on a session's recorded trials: the potential on the largest group of
    trials that were sent the same input (:func:`_session_potential`: rejected ones too),
    the measured response from the accepted trials in order (``response``:
    :func:`measured_response`, None where there is none) and the law's frequency test on
    it (``frequency``)."""
    import h5py

    from ..rundir import layout

    exp = session.experiment
    ledger = session.ledger()
    rows = {t["trial"]: i for i, t in enumerate(ledger["trials"])}
    accepted = [t for t in ledger["trials"] if t["accepted"]]
    with h5py.File(session.path / layout.TRIALS, "r", locking=False) as fh:
        grp = fh[layout.ITERATIONS]
        data = {name: grp[name][()] for name in ("u", "y", "e")}
    out: dict = {"potential": _session_potential(exp, ledger["trials"], rows, data["e"])}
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
