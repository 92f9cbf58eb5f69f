"""Convergence conditions: the shared machinery the laws and plants use to answer theirs.

A law owns its theory: ``law.condition(exp)`` evaluates the paper's condition for it, and a
plant that knows better (a linear plant's exact lifted system) answers ``plant.condition(exp)``
first. Both return a :class:`Condition`. This module evaluates, vectorised over states:

* Wang 2000 (13)/(43), Wang 1998 (4), D-type: rho = max ||I - L M(x, t)|| with M the
  law's input-output gain over one learning shift (:func:`shift_condition`), over the
  reference trajectory and a box of states around it;
* Delchev 2012 (5)/(11): ||I - A^(q) A(q)^-1|| (:func:`inertia_condition`);
* linear plants: the lifted error map e_{i+1} = (I - P Q) e_i, or the input iteration
  M - K P of a filtering law (:func:`lifted_condition`), and on SISO plants the
  frequency-domain test sup |Q (1 - L G)| < 1 (:func:`frequency_test`).

``condition_of`` memoises per (plant, reference, grid, integrator, law): a sweep over
feedback gains, noise or seeds evaluates it once.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from .memo import Memo

VERDICTS = ("satisfied", "violated", "asymptotic only", "not applicable")


@dataclass
class Condition:
    """A convergence condition evaluated for one experiment."""

    name: str                  # the quantity, e.g. "||I - L int g_x B||"
    equation: str              # where it comes from, e.g. "Wang 2000 (43)"
    verdict: str               # one of VERDICTS
    value: float | None = None
    reason: str = ""           # why this verdict (always given for 'not applicable')
    worst: dict | None = None  # where the value is reached
    details: dict = field(default_factory=dict)   # model_value, spectral radius, curve, ...

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict {self.verdict!r} is not one of {VERDICTS}")

    @property
    def holds(self) -> bool:
        return self.verdict == "satisfied"

    @classmethod
    def not_applicable(cls, reason: str, name: str = "none", equation: str = "") -> Condition:
        return cls(name=name, equation=equation, verdict="not applicable", reason=reason)

    def __str__(self) -> str:
        """One line naming what the number is about, with the digits that decide it against
        1 (as :func:`against_one`: 0.999999988 never prints as 1): "convergence condition
        lifted ||(1 - gamma) I - P Q|| = 0.650045 < 1 (satisfied)"."""
        head = f"convergence condition {self.name}" if self.name and self.name != "none" \
            else "convergence condition"
        value = self.value
        if value is None:
            return f"{head}: {self.verdict}" + (f" ({self.reason})" if self.reason else "")
        if not np.isfinite(value):
            return f"{head} = {value} ({self.verdict})"
        margin = 1.0 - value
        if margin == 0:
            return f"{head} = 1 exactly ({self.verdict})"
        digits = min(17, max(6, int(np.ceil(-np.log10(abs(margin)))) + 2))
        return f"{head} = {value:.{digits}g} {'<' if value < 1 else '>'} 1 ({self.verdict})"

    def __repr__(self) -> str:
        value = "" if self.value is None else f", value {against_one(self.value)}"
        return f"<Condition {self.name}: {self.verdict}{value}>"

    def _repr_html_(self) -> str:
        import html

        rows = [("condition", self.name), ("equation", self.equation),
                ("verdict", self.verdict), ("value", against_one(self.value)
                                            if self.value is not None else "-"),
                ("reason", self.reason)]
        return "<table>" + "".join(f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
                                   f"<td>{html.escape(str(v))}</td></tr>"
                                   for k, v in rows) + "</table>"

    def to_dict(self) -> dict:
        return asdict(self)

    def brief(self) -> dict:
        """Without the curve (what meta.json keeps; ``check --json`` gives it all)."""
        return {"name": self.name, "equation": self.equation, "verdict": self.verdict,
                "value": self.value, "reason": self.reason, "worst": self.worst,
                "details": {k: v for k, v in self.details.items()
                            if not k.endswith("curve")}}


def against_one(value: float | None) -> str:
    """A value judged against 1, with the digits that decide it and the margin: 0.9999999976
    prints as "0.99999999763 (margin 2.4e-09)", never as "1"."""
    if value is None or not np.isfinite(value):
        return str(value)
    margin = 1.0 - value
    if margin == 0:
        return f"{value:.17g} (exactly 1)"
    digits = min(17, max(6, int(np.ceil(-np.log10(abs(margin)))) + 2))
    return f"{value:.{digits}g} (margin {margin:.2g})"


def below_one(value: float) -> str:
    return "satisfied" if value < 1 else "violated"


# --- memo ----------------------------------------------------------------------------------

_MEMO = Memo(64)
CONDITION_SECTIONS = ("plant", "reference", "grid", "integrator", "law")


def _evaluate(exp, options) -> Condition:
    result = exp.plant.condition(exp, **options)
    if result is None or result.verdict == "not applicable":
        law_result = exp.law.condition(exp, **options)
        if result is None or law_result.verdict != "not applicable":
            result = law_result
    if not exp.plant.linear and exp.plant.mechanical and exp.law.lifted:
        linear = linearised_numbers(exp)     # the same numbers as a linear plant's, along
        if linear is not None:               # the reference trajectory
            result.details["linearised"] = linear
    return result


def condition_of(exp, **options) -> Condition:
    """The experiment's condition: the plant's own if it has one, else the law's. Memoised
    on the spec sections it depends on (not feedback, noise, seed or iterations, and of the
    law only its ``condition_inputs``)."""
    spec = exp.spec.to_dict()
    inputs = {s: spec[s] for s in CONDITION_SECTIONS}
    if exp.law.condition_inputs is not None:
        inputs["law"] = {k: v for k, v in inputs["law"].items() if k in exp.law.condition_inputs}
    key = json.dumps([inputs, options], sort_keys=True)
    if ":" in exp.plant.kind or ":" in exp.law.kind:
        key = None                      # a plugin's code may change between calls
    if key is not None and key in _MEMO:
        return _MEMO[key]
    try:
        with np.errstate(all="ignore"):     # an overflow is judged below, not printed
            result = _evaluate(exp, options)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError) as exc:
        result = Condition.not_applicable(f"not established: the analysis failed numerically "
                                          f"({type(exc).__name__}: {exc}); the plant or the "
                                          f"lifted matrix overflows or is singular")
    if result.value is not None and not np.isfinite(result.value):
        result = Condition.not_applicable(
            f"not established: the condition's value is {result.value} (the plant or the "
            f"gains overflow it); no verdict is drawn from a non-finite number",
            result.name, result.equation)
    if key is not None:
        _MEMO[key] = result
    return result


# --- states -------------------------------------------------------------------------------


def reference_states(exp, p: np.ndarray | None = None) -> np.ndarray:
    """x_d(t_k) along the reference, (N+1, nx), in the coordinates of parameter set p (the
    real plant's by default: its gear ratios)."""
    plant = exp.plant
    pd, vd, _ = exp.pd
    g = plant.gear(plant.p_true if p is None else p)
    n = plant.npos
    if plant.nx != 2 * n:
        return np.zeros((len(pd), plant.nx))
    return np.concatenate([pd * g, vd * g], axis=1)


def box_offsets(plant, box_position: float, box_rate: float) -> np.ndarray:
    """Corners, edge midpoints and centre of the box around a state: (3^nx, nx)."""
    n = plant.npos
    unit = np.array(np.meshgrid(*[[-1.0, 0.0, 1.0]] * plant.nx)).reshape(plant.nx, -1).T
    half = np.array([box_position] * n + [box_rate] * (plant.nx - n))
    return unit * half


def _samples(N: int, samples: int) -> np.ndarray:
    return np.unique(np.linspace(0, N - 1 if N > 1 else 0, min(samples, max(N, 1))).astype(int))


# --- the papers' conditions -----------------------------------------------------------------


def shift_condition(exp, G: np.ndarray, form: str, steps: int, name: str, equation: str,
                    box_position: float = 0.2, box_rate: float = 0.5,
                    samples: int = 200) -> Condition:
    """rho = max_{k, x} ||I - G(k) M(x, k)||_2 over the reference and a box around it.

    ``form``: ``rate``, M = g_x B (D-type); ``euler``, M = h g_x B (one step of an
    Euler-discretised plant: A(k+1) B(x, k)); ``integral``, M = int_t^{t+steps h} g_x B
    (trapezoid along the desired path, Wang (13)/(43)); ``difference``, that integral / h
    (the numerical D-type (35)).
    """
    plant, h, N = exp.plant, exp.engine.h, exp.engine.N
    xd = reference_states(exp)
    offsets = box_offsets(plant, box_position, box_rate)
    ks = _samples(N, samples)
    k2 = np.minimum(ks + steps, N)
    values = {}
    for label, p in (("true", plant.p_true), ("model", plant.p_model)):
        X0 = (xd[ks][:, None, :] + offsets[None]).reshape(-1, plant.nx)
        M = plant.gxb_batch(X0, p)                                   # (K*O, ny, nu)
        if form == "euler":
            M = h * M
        elif form in ("integral", "difference"):
            X1 = (xd[k2][:, None, :] + offsets[None]).reshape(-1, plant.nx)
            M = 0.5 * (M + plant.gxb_batch(X1, p)) * steps * h
            if form == "difference":
                M = M / h
        Gk = np.repeat(G[ks], len(offsets), axis=0)                  # (K*O, nu, ny)
        E = np.eye(plant.nu)[None] - Gk @ M
        rho = np.linalg.norm(E, 2, axis=(1, 2))
        j = int(np.argmax(rho))
        values[label] = (float(rho[j]), {"t": float(exp.t[ks[j // len(offsets)]]),
                                         "x": X0[j].tolist()})
    value, worst = values["true"]
    return Condition(name=name, equation=equation, verdict=below_one(value), value=value,
                     worst=worst, reason="the value on the actual parameter set; model_value "
                     "is what a designer who believes the model set computes",
                     details={"model_value": values["model"][0],
                              "box": {"position": box_position, "rate": box_rate}})


def inertia_condition(exp, **_) -> Condition:
    """Delchev 2012 (5)/(11): max ||I - A^(q) A(q)^-1|| over the plant's configurations
    (for the two-link arm: z = cos q2 in [-1, 1], his Fig. 4)."""
    plant = exp.plant
    n = plant.npos
    axis, X = plant.inertia_configurations(exp)
    A = plant.inertia_batch(X, plant.p_true).reshape(-1, n, n)
    Ah = plant.inertia_batch(X, plant.p_model).reshape(-1, n, n)
    values = np.linalg.norm(np.eye(n)[None] - Ah @ np.linalg.inv(A), 2, axis=(1, 2))
    i = int(np.argmax(values))
    name = "||I - A^(q) A(q)^-1||"
    details = {}
    if axis is not None:
        label, coords = axis
        name += f", {label}"
        worst = {label.split(" ")[0]: float(coords[i])}
        details["curve"] = {"axis": label, label.split(" ")[0]: coords.tolist(),
                            "value": values.tolist()}
    else:
        worst = {"x": X[i].tolist()}
    return Condition(name=name, equation="Delchev 2012 (5)/(11)",
                     verdict=below_one(float(values[i])), value=float(values[i]), worst=worst,
                     reason="independent of the learning and feedback gains (Delchev "
                            "section 4)", details=details)


ERROR_ITERATION = ("lifted ||(1 - gamma) I - P Q||", "e_{i+1} = (I - PQ) e_i")
INPUT_ITERATION = ("lifted ||M - K P|| (input iteration)", "u_{i+1} = (M - K P) u_i + K y_d")


def frequency_details(freq: dict) -> dict:
    """The frequency test as a condition's details: its numbers, and its curve apart (what
    meta.json leaves out)."""
    return {"frequency": {k: v for k, v in freq.items() if k != "curve"},
            "frequency_curve": freq["curve"]}


def lifted_condition(exp, max_size: int = 3000) -> Condition:
    """The lifted iteration of a linear plant and a law linear in (u, e), evaluated exactly.

    For a law u_{i+1} = (1 - gamma) u_i + Q e_i the error obeys e_{i+1} = E e_i with
    E = (1 - gamma) I - P Q: largest singular value < 1 is monotone convergence of the error
    in the 2-norm, spectral radius < 1 asymptotic convergence only. For a law that also
    filters the input (u_{i+1} = M u_i + K e_i, M not a multiple of I: Q-filtered,
    inverse-model) the iteration is on the input, T = M - K P, and its norm is monotone
    convergence of the input to its limit. On a SISO plant the frequency-domain test
    sup |Q (1 - L G)| < 1 is added (:func:`frequency_test`)."""
    plant, law = exp.plant, exp.law
    N, h = exp.engine.N, exp.engine.h
    name, equation = ERROR_ITERATION
    if not law.lifted:
        return Condition.not_applicable("the lifted check covers laws linear in the error "
                                        "samples (not rate-based laws)", name, equation)
    if N * max(plant.ny, plant.nu) > max_size:
        return structured_condition(exp, max_size)
    P = plant.lifted(N, h)
    M, K = lifted_iteration(law, plant, N, h, exp.t)
    nu = plant.nu
    gamma = float(getattr(law.spec, "forgetting", 0.0) or 0.0)   # Wang (7)
    scalar = np.allclose(M[:N * nu, :N * nu], (1.0 - gamma) * np.eye(N * nu), rtol=0,
                         atol=1e-12) and not np.any(M[:N * nu, N * nu:])
    if scalar:
        E = (1.0 - gamma) * np.eye(N * plant.ny) - P @ K[:N * nu]
        space = "error"
    else:
        # the input the law reads at sample N is what was applied there: with a held input
        # the left limit u_{N-1} (so the iteration is on u_0..u_{N-1}), else its own u_N
        n = N * nu
        if law.interpolation == "hold":
            R = np.vstack([np.eye(n), np.eye(n)[-nu:]])        # u_N = u_{N-1}
            E = (M @ R - K @ P)[:n]
        else:
            E = M - K @ np.hstack([P, np.zeros((P.shape[0], nu))])   # u_N reaches no output
        name, equation = INPUT_ITERATION
        space = "input"
    d = lifted_relative_degree(P, plant.ny, plant.nu) or 1
    E, unreachable = reachable(E, d, space, N, plant.ny, plant.nu)
    rho = float(np.max(np.abs(np.linalg.eigvals(E))))
    norm = float(np.linalg.norm(E, 2))
    verdict = "satisfied" if norm < 1 else ("asymptotic only" if rho < 1 else "violated")
    exact = plant.time == "discrete" or law.interpolation == "hold"
    what = "the error" if space == "error" else "the input"
    reason = (f"largest singular value < 1: {what} converges monotonically in the 2-norm"
              if norm < 1 else "spectral radius < 1 but largest singular value >= 1: "
              f"{what} converges only asymptotically, with transient growth" if rho < 1
              else "spectral radius >= 1: the iteration does not converge")
    if not exact:
        reason += ("; P uses a zero-order hold, the law interpolates linearly, so this is an "
                   "approximation")
    details = {"norm": norm, "spectral_radius": rho, "exact": exact, "space": space,
               "relative_degree": d}
    if unreachable:
        reason += "; " + unreachable
    freq = frequency_test(exp)
    if freq is not None:
        details |= frequency_details(freq)
        reason += "; " + freq["summary"]
    note = law.lifted_note()            # a law's own bound (the gradient law's beta)
    if note is not None:
        extra, text = note
        details.update(extra)
        reason += "; " + text
    return Condition(name=name, equation=equation, verdict=verdict, value=norm, reason=reason,
                     details=details)


def lifted_relative_degree(P: np.ndarray, ny: int, nu: int) -> int | None:
    """d: the first output sample y_d whose block of P's first block column has full column
    rank (the first Markov parameter that is not singular); None if there is none."""
    scale = np.abs(P).max() or 1.0
    for k in range(P.shape[0] // ny):
        if np.linalg.matrix_rank(P[k * ny:(k + 1) * ny, :nu], 1e-12 * scale) == nu:
            return k + 1
    return None


def reachable(E: np.ndarray, d: int, space: str, N: int, ny: int, nu: int):
    """E on the samples the input can reach: a plant of relative degree d > 1 leaves the
    errors y_1..y_{d-1} (error iteration), or the inputs u_{N-d+1}..u_{N-1} (input
    iteration), outside every learning law's reach; their eigenvalue 1 says nothing about
    convergence. Returns (E restricted, a note for the reason, or '')."""
    skip = d - 1
    if skip <= 0:
        return E, ""
    if space == "error":
        n = skip * ny
        gone = "y_1" if d == 2 else f"y_1..y_{d - 1}"
        return E[n:, n:], (f"relative degree {d}: no input reaches {gone}, so E is "
                           f"evaluated on the reachable samples y_{d}..y_N")
    n = (N - skip) * nu
    gone = f"u_{N - 1}" if d == 2 else f"u_{N - skip}..u_{N - 1}"
    return E[:n, :n], (f"relative degree {d}: {gone} reach(es) no output in the trial, so the "
                       f"iteration is evaluated on u_0..u_{N - skip - 1}")


def structured_condition(exp, max_size: int) -> Condition:
    """The lifted check past the dense limit, without N x N matrices: the iteration as an
    operator (the law's ``lifted_operators``, the real plant's P and P' by recursion,
    :mod:`ilcbench.lifted`), its largest singular value by Lanczos on E'E (ARPACK's
    eigsh) and its spectral radius by Arnoldi (eigs). A law without operators is judged by the
    frequency test alone, which bounds the lifted norm of a causal LTI law (a truncated
    Toeplitz operator's norm is at most its symbol's supremum) and approximates it for one
    with a zero-phase filter (the trial's ends)."""
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs, eigsh

    from .lifted import Model, adjoint, apply

    plant, law = exp.plant, exp.law
    N, h = exp.engine.N, exp.engine.h
    size = N * max(plant.ny, plant.nu)
    ops = law.lifted_operators()
    freq = frequency_test(exp)
    too_large = f"the lifted matrix ({size} x {size}) is past the dense limit {max_size}"
    if ops is None:
        name, equation = "sup |Q (1 - L G)|", "frequency test (Bristow et al. 2006 sec. 3)"
        if freq is None:
            return Condition.not_applicable(f"{too_large}, and this law has no operator form "
                                            f"for the structured check", name, equation)
        verdict = "satisfied" if freq["holds"] else "not applicable"
        reason = (f"{too_large}: {freq['summary']}; for a causal LTI law the lifted norm is at "
                  f"most this supremum" + ("" if freq["holds"] else ", so it fails to bound "
                                           "it: no verdict without the lifted norm"))
        return Condition(name=name, equation=equation, verdict=verdict, value=freq["sup"],
                         reason=reason, details=frequency_details(freq))
    A, B, C, _ = plant.discrete(h, "true")
    P = Model(A, B, C, N)
    nu, ny = plant.nu, plant.ny
    gamma = float(getattr(law.spec, "forgetting", 0.0) or 0.0)
    K, Kt, M, Mt = ops["K"], ops["Kt"], ops.get("M"), ops.get("Mt")
    if M is None:               # e+ = ((1 - gamma) I - P K) e
        n, space = N * ny, "error"
        mv = lambda v: (1 - gamma) * v - apply(P, K(v).reshape(N, nu)).ravel()    # noqa: E731
        rmv = lambda v: (1 - gamma) * v - Kt(adjoint(P, v.reshape(N, ny)).ravel())  # noqa: E731
        name, equation = ERROR_ITERATION
    else:                       # u+ = (M - K P) u
        n, space = N * nu, "input"
        mv = lambda u: M(u) - K(apply(P, u.reshape(N, nu)).ravel())               # noqa: E731
        rmv = lambda u: Mt(u) - adjoint(P, Kt(u).reshape(N, ny)).ravel()         # noqa: E731
        name, equation = INPUT_ITERATION
    from .lifted import relative_degree

    d = relative_degree(P)
    lead = (d - 1) * ny if space == "error" else 0          # the unreachable samples
    tail = (d - 1) * nu if space == "input" else 0
    full = n
    n = full - lead - tail

    def restrict(f):
        def g(v):
            x = np.zeros(full)
            x[lead:full - tail] = np.ravel(v)
            return f(x)[lead:full - tail]
        return g

    mv, rmv = restrict(mv), restrict(rmv)
    op = LinearOperator((n, n), matvec=mv, rmatvec=rmv, dtype=float)
    normal = LinearOperator((n, n), matvec=lambda v: rmv(mv(v)), dtype=float)
    try:                            # sigma_max^2: the largest eigenvalue of E'E (Lanczos)
        top = eigsh(normal, k=1, which="LA", return_eigenvectors=False, tol=1e-10,
                    v0=np.ones(n), ncv=40, maxiter=100)
        top, resolved = float(top[0]), True
    except ArpackNoConvergence:     # a cluster at the top: a lower bound by power iteration
        top, resolved = _power_iteration(normal.matvec, n), False
    norm = float(np.sqrt(max(top, 0.0)))
    rho = None                      # needed only where the norm does not settle it
    if not (norm < 1 and resolved):
        try:
            rho = float(np.abs(eigs(op, k=1, which="LM", return_eigenvectors=False,
                                    tol=1e-10, v0=np.ones(n), ncv=40, maxiter=100)[0]))
        except ArpackNoConvergence:
            rho = None
    monotone = norm < 1 and resolved
    verdict = "satisfied" if monotone else ("asymptotic only" if rho is not None and rho < 1
                                            else "violated" if rho is not None
                                            else "not applicable")
    what = "the error" if space == "error" else "the input"
    reason = (f"largest singular value < 1: {what} converges monotonically in the 2-norm"
              if monotone else "largest singular value >= 1: transient growth is possible"
              if resolved else f"the largest singular values cluster at the top (Lanczos did "
              f"not separate them): at least {norm:.12g}, so monotone convergence is not "
              f"established")
    reason += (f"; {too_large}, so the iteration was evaluated as an operator (Lanczos for "
               f"the singular value, Arnoldi for the spectral radius)")
    details = {"norm": norm, "spectral_radius": rho, "exact": resolved, "space": space,
               "structured": True, "relative_degree": d}
    if d > 1:
        reason += (f"; relative degree {d}: evaluated on the samples the input reaches")
    if freq is not None:
        details |= frequency_details(freq)
        reason += "; " + freq["summary"]
    return Condition(name=name, equation=equation, verdict=verdict, value=norm, reason=reason,
                     details=details)


def _power_iteration(matvec, n: int, iterations: int = 500, rtol: float = 1e-13) -> float:
    """The largest eigenvalue of a symmetric positive semi-definite operator: the Rayleigh
    quotient of the power iteration (it settles on the top cluster's value even where the
    vector does not converge)."""
    x = np.ones(n) / np.sqrt(n)
    value = 0.0
    for _ in range(iterations):
        y = matvec(x)
        new = float(x @ y)
        size = float(np.linalg.norm(y))
        if size == 0:
            return 0.0
        x = y / size
        if abs(new - value) <= rtol * abs(new):
            return new
        value = new
    return value


def linearised_lifted(exp, rel_step: float = 1e-6, which: str = "true") -> np.ndarray:
    """P = dy(1..N)/du(0..N-1) of the simulated (nonlinear) closed loop, linearised along the
    reference trajectory: the trial kernel run noise-free from the desired state, around the
    input that moves the plant along the reference (inverse dynamics, u* = A(q_d) q_d'' +
    h(q_d, q_d')), by forward differences of each input sample (N nu + 1 trials);
    ``which``: the real plant's parameter set, or the model's."""
    plant, eng = exp.plant, exp.engine
    N, nu = eng.N, plant.nu
    p = plant.p_true if which == "true" else plant.p_model
    xd = reference_states(exp, p)
    u_star = plant.inverse_dynamics(xd, exp.pd[2] * plant.gear(p), p)
    drive = np.zeros((N + 1, exp.law.drive_width))
    drive[:, :nu] = u_star
    dist = np.zeros((N, plant.nx))

    def outputs(d):
        data = eng.run(d, xd[0], dist, p)
        if not data.ok:
            raise FloatingPointError("a linearisation trial diverged")
        signals = plant.positions(data.x, data.xdot, data.u + data.u_fb, p)
        return plant.outputs(signals)[0][1:].ravel()

    y0 = outputs(drive)
    P = np.empty((len(y0), N * nu))
    step = rel_step * max(1.0, float(np.abs(u_star).max()))
    for col in range(N * nu):
        d = drive.copy()
        d[col // nu, col % nu] += step
        P[:, col] = (outputs(d) - y0) / step
    return P


def linearised_model(exp, which: str = "model", states=None, drive=None,
                     rel_step: float = 1e-6):
    """The nonlinear closed loop linearised sample by sample: A_t = dx_{t+1}/dx_t,
    B_t = dx_{t+1}/du_t (the feed-forward held over the sample), C_t = dy_t/dx_t, by forward
    differences of the compiled one-sample map (:meth:`Engine.step`), as a time-varying
    :class:`ilcbench.lifted.Model`: (nx + nu + 1) N one-sample runs instead of the N nu + 1
    whole trials of :func:`linearised_lifted`, and O(N n^2) memory. Along the reference
    (inverse dynamics, the default) or along given ``states`` (N+1, nx) under ``drive`` (a
    measured trial: the relinearisation of IterativeLearningControl2.jl)."""
    from .lifted import Model

    plant, eng = exp.plant, exp.engine
    N, nx, nu = eng.N, plant.nx, plant.nu
    p = plant.p_true if which == "true" else plant.p_model
    if states is None:
        xd = reference_states(exp, p)
        drive = np.zeros((N + 1, exp.law.drive_width))
        drive[:, :nu] = plant.inverse_dynamics(xd, exp.pd[2] * plant.gear(p), p)
        data = eng.run(drive, xd[0], np.zeros((N, nx)), p)
        if not data.ok:
            raise FloatingPointError("the linearisation's nominal trial diverged")
        states = data.x
    A, B = np.empty((N, nx, nx)), np.empty((N, nx, nu))
    dx = rel_step * np.maximum(1.0, np.abs(states).max(axis=0))
    du = rel_step * max(1.0, float(np.abs(drive[:, :nu]).max()))
    d = np.array(drive, dtype=float)              # perturbed in place, one sample at a time
    for t in range(N):
        base = eng.step(t, states[t], d, p)
        for i in range(nx):
            x = states[t].copy()
            x[i] += dx[i]
            A[t, :, i] = (eng.step(t, x, d, p) - base) / dx[i]
        for j in range(nu):
            d[t, j] += du
            B[t, :, j] = (eng.step(t, states[t], d, p) - base) / du
            d[t, j] = drive[t, j]
    zeros = np.zeros((N + 1, nx))

    def out(x):
        signals = plant.positions(x, zeros, np.zeros((N + 1, nu)), p)
        return plant.outputs(signals)[0][1:]

    y0 = out(states)
    C = np.empty((N, y0.shape[1], nx))
    for i in range(nx):
        x = states.copy()
        x[:, i] += dx[i]
        C[:, :, i] = (out(x) - y0) / dx[i]
    return Model(A, B, C, N)


def linearised_numbers(exp, max_size: int = 1000) -> dict | None:
    """The lifted check's numbers for a law linear in e on a nonlinear plant, with the plant
    linearised along the reference (:func:`linearised_lifted`): the predicted asymptotic rate
    (spectral radius of E = (1 - gamma) I - P Q) and the monotone bound (its norm)."""
    N, plant = exp.engine.N, exp.plant
    if N * plant.nu > max_size or N * plant.ny > 3 * max_size:    # N nu + 1 trials
        return None
    try:
        P = linearised_lifted(exp)
    except FloatingPointError:
        return None
    Q = lifted_law(exp.law, plant, N, exp.engine.h, exp.t)
    gamma = float(getattr(exp.law.spec, "forgetting", 0.0) or 0.0)
    # more outputs than inputs: the error's uncontrolled directions keep eigenvalue 1, so
    # the iteration is measured on the input, I - Q P (the same non-zero spectrum of PQ)
    space = "error" if plant.ny <= plant.nu else "input"
    if space == "error":
        PQ = P @ Q
    else:                  # inputs the law never updates (no error reaches them) keep an
        keep = np.any(Q != 0, axis=1)        # eigenvalue 1 that the error does not see
        PQ = Q[keep] @ P[:, keep]
    E = (1.0 - gamma) * np.eye(PQ.shape[0]) - PQ
    return {"norm": float(np.linalg.norm(E, 2)),
            "spectral_radius": float(np.max(np.abs(np.linalg.eigvals(E)))), "space": space,
            "about": "the reference trajectory (inverse dynamics), forward differences"}


PROBE_COMPILED = True    # False: every law probed from Python (tests compare)


def lifted_iteration(law, plant, N: int, h: float, t,
                     with_input: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
    """(M, K) with u_{i+1}(0..N) = M u_i(0..N) + K e_i(1..N) + c, probed from the law's own
    update (it is linear in u and e); ``with_input=False`` skips M (None). A compiled law is
    probed in one compiled call (``Law.lifted_probe``), any other a column at a time."""
    from .simulation.measurement import Measured

    probed = law.lifted_probe(t, plant.nx, with_input) if PROBE_COMPILED else None
    if probed is not None:
        return probed[1:]
    ny, nu = plant.ny, plant.nu

    def response(u, e):
        m = Measured(t=t, h=h, e=e, edot=np.zeros_like(e), x=np.zeros((N + 1, plant.nx)))
        return law.linear_update(u, m)[:, :nu].ravel()

    zu, ze = np.zeros((N + 1, nu)), np.zeros((N + 1, ny))
    offset = response(zu, ze)
    M = np.zeros(((N + 1) * nu, (N + 1) * nu)) if with_input else None
    for col in range(M.shape[1] if with_input else 0):
        u = zu.copy()
        u[col // nu, col % nu] = 1.0
        M[:, col] = response(u, ze) - offset
    K = np.zeros(((N + 1) * nu, N * ny))
    for col in range(N * ny):
        e = ze.copy()
        e[1 + col // ny, col % ny] = 1.0
        K[:, col] = response(zu, e) - offset
    return M, K


def law_frequency_terms(exp, points: int = 1024):
    """(w, Q, L) of the law as designed on exp's model, at ``points`` frequencies up to
    Nyquist, the spec's learning filter included; None where there is no such form (MIMO or
    nonlinear plants, laws without ``frequency``)."""
    w = np.linspace(0.0, np.pi / exp.engine.h, points + 1)[1:]
    terms = law_terms_at(exp, w)
    return None if terms is None else (w, *terms)


def law_terms_at(exp, w: np.ndarray, learning_filter=None):
    """(Q, L) of the law as designed on exp's model at angular frequencies w [rad/s]:
    ``law.frequency`` on the model's response, Q with the spec's learning filter (on any
    law), or ``learning_filter``'s (a :class:`~ilcbench.laws.filters.LearningFilter`: a
    redesign evaluated in its place); None where there is no such form (MIMO or nonlinear
    plants, laws without ``frequency``)."""
    plant, law, h = exp.plant, exp.law, exp.engine.h
    if not plant.linear or plant.ny != 1 or plant.nu != 1:
        return None
    w = np.asarray(w, float)
    terms = law.frequency(plant.frequency_response(w, h, "model")[:, 0, 0], w)
    if terms is None:
        return None
    Q, L = terms
    return Q * (law.Q if learning_filter is None else learning_filter).response(w), L


def frequency_value(exp, w: np.ndarray, G: np.ndarray, learning_filter=None,
                    gain: float = 1.0) -> np.ndarray | None:
    """|Q(e^{jwh}) (1 - L(e^{jwh}) G)| at w [rad/s] for a plant response G there: the
    frequency test's one definition, Q and L the law's as designed (:func:`law_terms_at`),
    G the simulated plant's (:func:`frequency_test`) or a measured one
    (:mod:`ilcbench.machine.measured`); ``learning_filter``, ``gain`` (L scaled): a redesign
    evaluated on the same G. None where the test does not apply."""
    terms = law_terms_at(exp, w, learning_filter)
    if terms is None:
        return None
    Q, L = terms
    return np.abs(Q * (1.0 - gain * L * np.asarray(G)))


def frequency_test(exp, points: int = 1024) -> dict | None:
    """sup_w |Q(e^{jwh}) (1 - L(e^{jwh}) G(e^{jwh}))| < 1 on a SISO linear plant, with the
    band where it fails: the learning transient's cause (Bristow et al. 2006, sec. 3). L and Q
    come from the law (``law.frequency`` evaluated on the model's response), G is the plant
    simulated. None where it does not apply."""
    terms = law_frequency_terms(exp, points)
    if terms is None:
        return None
    w = terms[0]
    value = frequency_value(exp, w, exp.plant.frequency_response(w, exp.engine.h,
                                                                  "true")[:, 0, 0])
    f = w / (2 * np.pi)
    sup, i = float(value.max()), int(value.argmax())
    fails = value >= 1.0
    band = [float(f[fails].min()), float(f[fails].max())] if fails.any() else None
    summary = (f"frequency test sup|Q(1 - LG)| = {against_one(sup)} at {f[i]:.4g} Hz: "
               + (f"fails on {band[0]:.4g}..{band[1]:.4g} Hz" if band else "< 1 everywhere "
                  "(monotone in the frequency domain)"))
    return {"sup": sup, "at_hz": float(f[i]), "band_hz": band, "holds": band is None,
            "summary": summary, "curve": {"hz": f.tolist(), "value": value.tolist()}}


def robust_frequency(exp, variants: dict, points: int = 1024) -> dict | None:
    """The frequency test over a set of plausible plants: the law's Q and L as designed (on
    exp's model), G each variant's simulated plant, together with the model and the
    nominal plant: sup_w |Q (1 - L G_i)| < 1 for every i (IterativeLearningControl2.jl's
    ``ilc_theorem``: |1 - L G_i| below |Q^-1|). ``variants``: label -> experiment. None where
    the frequency test does not apply (MIMO or nonlinear plants, laws without (Q, L))."""
    plant, h = exp.plant, exp.engine.h
    terms = law_frequency_terms(exp, points)
    if terms is None:
        return None
    w, Q, L = terms
    plants = {"model": plant.frequency_response(w, h, "model")[:, 0, 0],
              "actual": plant.frequency_response(w, h, "true")[:, 0, 0]}
    for label, v in variants.items():
        if not v.plant.linear or v.plant.ny != 1 or v.plant.nu != 1 or v.engine.h != h:
            raise ValueError(f"variant {label}: a SISO linear plant at h = {h:g} is needed")
        plants[label] = v.plant.frequency_response(w, h, "true")[:, 0, 0]
    f = w / (2 * np.pi)
    out = {"hz": f.tolist(), "inverse_q": (1 / np.maximum(np.abs(Q), 1e-300)).tolist(),
           "plants": {}}
    for label, G in plants.items():
        value = np.abs(Q * (1.0 - L * G))
        i = int(value.argmax())
        out["plants"][label] = {"sup": float(value[i]), "at_hz": float(f[i]),
                                "holds": bool(value[i] < 1), "value": value.tolist(),
                                "one_minus_lg": np.abs(1.0 - L * G).tolist()}
    worst = max(out["plants"], key=lambda k: out["plants"][k]["sup"])
    out["worst"], out["holds"] = worst, all(p["holds"] for p in out["plants"].values())
    out["summary"] = (f"robust frequency test over {len(plants)} plants: "
                      + ("holds for every one" if out["holds"] else "fails for "
                         + ", ".join(k for k, p in out["plants"].items() if not p["holds"]))
                      + f" (worst {worst}: sup {against_one(out['plants'][worst]['sup'])})")
    return out


def lifted_law(law, plant, N: int, h: float, t) -> np.ndarray:
    """Q with du(0..N-1) = Q e(1..N) (the K of :func:`lifted_iteration` on samples 0..N-1)."""
    return lifted_iteration(law, plant, N, h, t, with_input=False)[1][:N * plant.nu]
