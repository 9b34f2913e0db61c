"""Truth simulation of a test-stand run, generic over the model protocol.

The truth is the model plus what a filter does not know: an actuator in front of the
measured input (first-order lag and rate limit), changes that switch on (and off) at
given times, extra terms in state or output equations, sensor noise and process noise.

Integration: classical RK4 with substeps of at most ``max_substep`` (5 ms), the input
command held over each sample interval. After each sample interval the state takes its
random process-noise step (covariance ``model.process_noise(dt)``). Measurements at
``t_k = k dt``. Batched over a leading axis of independent runs (R). Same seed, same bytes.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import numpy as np

from .._errors import ScenarioError
from ..models._augmented import bspline3
from ..models._discretize import check_dt
from ..models._hypotheses import Hypothesis

__all__ = ["Actuator", "Change", "SimResult", "Term", "simulate", "measurement_resolution"]

MAX_SUBSTEP = 0.005
TERM_KINDS = ("step", "ramp", "poly", "spline", "scale", "lag")


@dataclass(frozen=True)
class Actuator:
    """First-order lag ``tau`` (s) and rate limit (units/s) between command and input."""

    input: str
    tau: float
    rate_limit: float


@dataclass(frozen=True)
class Change:
    """A hypothesis' change switched on at ``t_on`` (and off at ``t_off``).

    With ``ramp=True`` the change grows linearly: its size at time t is
    ``hypothesis.size * (t - t_on)`` (size read as per second)."""

    hypothesis: Hypothesis
    t_on: float
    t_off: float | None = None
    ramp: bool = False

    def factor(self, t: float) -> float:
        if t < self.t_on or (self.t_off is not None and t >= self.t_off):
            return 0.0
        return (t - self.t_on) if self.ramp else 1.0


@dataclass(frozen=True)
class Term:
    """An extra term in a state equation (``"d(N2)/dt"``) or an output equation (``"T5"``).

    kinds: ``step`` (coefficient from t_on on), ``ramp`` (coefficient * (t - t_on) from
    t_on on), ``poly`` (coefficient * prod(((v - center[v]) / scale[v]) ** powers[v]) over
    states and inputs by name, from t_on on), ``spline`` (state equations: coefficient
    times the cubic B-spline basis function of ``variable`` on its five ``knots``, from
    t_on on), ``scale`` (output equations only: the
    measured value is multiplied by 1 + coefficient from t_on on), ``lag`` (output
    equations of lagged sensors only: the sensor's time constant is the model's
    ``sensor_tau`` + coefficient seconds from t_on on; of any other output: the reading
    lags the model's with time constant coefficient seconds from t_on on, a first-order
    sensor the model does not have; of an input (``"Wf"``): the engine takes the measured
    input through a first-order lag of coefficient seconds from t_on on, a time constant
    the model does not have)."""

    equation: str
    kind: str
    coefficient: float
    t_on: float = 0.0
    powers: dict = field(default_factory=dict)
    center: dict = field(default_factory=dict)
    scale: dict = field(default_factory=dict)
    label: str = ""
    variable: str = ""  # spline
    knots: tuple = ()  # spline

    def __post_init__(self) -> None:
        if self.kind not in TERM_KINDS:
            raise ScenarioError(f"term kind must be one of {', '.join(TERM_KINDS)}, got {self.kind!r}")

    @property
    def is_state(self) -> bool:
        return self.equation.startswith("d(") and self.equation.endswith(")/dt")

    @property
    def target(self) -> str:
        return self.equation[2:-4] if self.is_state else self.equation

    def canonical(self) -> str:
        if self.kind == "step":
            return f"step(t-{self.t_on:g})"
        if self.kind == "ramp":
            return f"ramp(t-{self.t_on:g})"
        if self.kind == "scale":
            return f"{self.equation}"
        if self.kind == "lag":
            return f"lag({self.equation})"
        if self.kind == "spline":
            return f"bspline3({self.variable}; {self.knots[0]:g}, {self.knots[-1]:g})"
        return "*".join(f"{v}^{k}" if k != 1 else v for v, k in self.powers.items())


def measurement_resolution(sigma: float) -> float:
    """Recording resolution of a channel with noise ``sigma``: the power of ten at or
    below sigma / 100 (quantization noise below 0.3 % of the sensor noise)."""
    return 10.0 ** math.floor(math.log10(sigma / 100.0))


@dataclass
class SimResult:
    """A simulated run: times (K,), measured inputs (R, K, nu), measured outputs
    (R, K, m), true states (R, K, n), true actuator output (R, K), truth events."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    x: np.ndarray
    actuator: np.ndarray
    truth: list[dict]
    dt: float
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    u_resolution: tuple[float, ...]
    y_resolution: tuple[float, ...]


def _engine_input(u: np.ndarray, z: np.ndarray, t: float, in_lags) -> np.ndarray:
    """The inputs (R, nu) as the engine takes them: u, with each lagged input's column its
    lag state from the term's t_on on."""
    on = [(col, j) for col, j, term in in_lags if t >= term.t_on]
    if not on:
        return u
    u = u.copy()
    for col, j in on:
        u[:, j] = z[:, col]
    return u


def _term_value(term: Term, t: float, x: np.ndarray, u: np.ndarray, names: dict[str, tuple[str, int]]) -> np.ndarray | float:
    if t < term.t_on:
        return 0.0
    if term.kind == "step":
        return term.coefficient
    if term.kind == "ramp":
        return term.coefficient * (t - term.t_on)
    if term.kind == "poly":
        val = np.full(x.shape[0], term.coefficient)
        for v, k in term.powers.items():
            where, j = names[v]
            col = x[:, j] if where == "x" else u[:, j]
            val = val * ((col - term.center.get(v, 0.0)) / term.scale.get(v, 1.0)) ** k
        return val
    if term.kind == "spline":
        where, j = names[term.variable]
        return term.coefficient * bspline3(term.knots)[0](x[:, j] if where == "x" else u[:, j])
    return 0.0


def simulate(
    model,
    command: np.ndarray,
    dt: float,
    *,
    changes: Sequence[Change] = (),
    terms: Sequence[Term] = (),
    actuator: Actuator | None = None,
    runs: int = 1,
    seed: int = 0,
    x0: np.ndarray | None = None,
    noise: bool = True,
    max_substep: float = MAX_SUBSTEP,
    progress: Callable[[int, int], None] | None = None,
) -> SimResult:
    """Simulate ``runs`` independent runs of ``model`` under the input ``command`` (K, nu).

    Returns measured (noisy, quantized) inputs and outputs at t_k = k dt."""
    dt = check_dt(dt)
    command = np.asarray(command, float)
    if command.ndim != 2 or command.shape[1] != len(model.inputs):
        raise ScenarioError(f"command: expected shape (K, {len(model.inputs)}), got {command.shape}")
    K = command.shape[0]
    R = int(runs)
    n, nu, m = len(model.states), len(model.inputs), len(model.outputs)
    in_names = tuple(c.name for c in model.inputs)
    out_names = tuple(c.name for c in model.outputs)
    names = {c.name: ("x", i) for i, c in enumerate(model.states)}
    names.update({c.name: ("u", i) for i, c in enumerate(model.inputs)})
    for term in terms:
        if term.is_state and term.target not in names:
            raise ScenarioError(f"term {term.equation!r}: no state {term.target!r} in {model.name}")
        if term.kind == "lag" and term.target in in_names:
            if not term.coefficient > 0:
                raise ScenarioError(f"term {term.equation!r}: the time constant between the measured input and "
                                    f"the engine's must be > 0 s, got {term.coefficient!r}")
            continue
        if not term.is_state and term.target not in out_names:
            raise ScenarioError(f"term {term.equation!r}: no output {term.target!r} in {model.name}")
        if term.kind in ("scale", "lag") and term.is_state:
            raise ScenarioError(f"a {term.kind} term applies to an output equation")
        if term.kind == "lag" and f"{term.target}_sensed" not in names and not term.coefficient > 0:
            raise ScenarioError(f"term {term.equation!r}: {model.name} has no sensor lag on {term.target}; "
                                f"its time constant must be > 0 s, got {term.coefficient!r}")
        if term.kind == "lag" and f"{term.target}_sensed" in names and not hasattr(model, "sensor_tau"):
            raise ScenarioError(f"term {term.equation!r}: {model.name} gives no sensor_tau")
        for v in term.powers:
            if v not in names:
                raise ScenarioError(f"term {term.equation!r}: unknown variable {v!r}")
        if term.kind == "spline" and (not term.is_state or term.variable not in names or len(term.knots) != 5):
            raise ScenarioError(f"term {term.equation!r}: a spline is a state-equation term of a state or input "
                                f"'variable' with five 'knots'")
    lagged = [t_.target for t_ in terms if t_.kind == "lag" and f"{t_.target}_sensed" not in names]
    for v in sorted({v for v in lagged if lagged.count(v) > 1}):
        raise ScenarioError(f"{lagged.count(v)} lag terms on {v}, which the model has without a lag: give it one "
                            f"(its time constant)")
    state_terms = [(names[t_.target][1], t_) for t_ in terms if t_.is_state]
    out_terms = [(out_names.index(t_.target), t_) for t_ in terms if not t_.is_state and t_.kind != "lag"]
    # a lag term: the sensor's time constant is sensor_tau + coefficient from t_on on
    lag_terms = [(names[f"{t_.target}_sensed"][1], out_names.index(t_.target), t_) for t_ in terms
                 if t_.kind == "lag" and f"{t_.target}_sensed" in names]
    # a lag of a sensor the model has without one: a state of the truth (after the actuator's)
    # that follows the model's reading with time constant coefficient
    na = n + (1 if actuator else 0)
    new_lags = [(na + q, out_names.index(t_.target), t_) for q, t_ in
                enumerate(t_ for t_ in terms if t_.kind == "lag" and t_.target in out_names
                          and f"{t_.target}_sensed" not in names)]
    # a lag of an input: the engine takes a state of the truth that follows the measured
    # input with time constant coefficient (from t_on on; before, the measured input itself)
    in_lags = [(na + len(new_lags) + q, in_names.index(t_.target), t_) for q, t_ in
               enumerate(t_ for t_ in terms if t_.kind == "lag" and t_.target in in_names)]
    act_idx = in_names.index(actuator.input) if actuator else None

    base = [(c, model.parameters(c.hypothesis)) for c in changes]
    in_bias = [(c, in_names.index(c.hypothesis.target), c.hypothesis.size)
               for c in changes if c.hypothesis.kind == "input_bias"]
    n_p = len(model.param_names)

    cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def params(t: float) -> tuple[np.ndarray, np.ndarray]:
        """(p (R, n_p), input offset (nu,)) at time t; cached while constant."""
        key = tuple(c.factor(t) for c, _ in base)
        hit = cache.get(key)
        if hit is None:
            p = np.zeros(n_p)
            b = np.zeros(nu)
            for fa, (c, pv) in zip(key, base):
                if fa:
                    p += fa * pv
            for c, j, size in in_bias:
                b[j] += c.factor(t) * size
            hit = (np.ascontiguousarray(np.broadcast_to(p, (R, n_p))), b)
            if len(cache) < 4096:
                cache[key] = hit
        return hit

    def deriv(t: float, z: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        x, a = z[:, :n], z[:, n:]
        p, b = params(t)
        u = np.empty((R, nu))
        u[:] = cmd + b  # what the flowmeter would read, noise-free
        if act_idx is not None:
            u[:, act_idx] = a[:, 0] + b[act_idx]
        dz = np.empty_like(z)
        for col, j, term in in_lags:
            dz[:, col] = (u[:, j] - z[:, col]) / term.coefficient
        u = _engine_input(u, z, t, in_lags)
        dz[:, :n] = model.f(x, u, p)
        for i, term in state_terms:
            dz[:, i] += _term_value(term, t, x, u, names)
        if lag_terms:
            yt = model.true_outputs(x, u, p)
            for i, j, term in lag_terms:
                if t >= term.t_on:
                    tau = model.sensor_tau
                    dz[:, i] += (yt[:, j] - x[:, i]) * (1.0 / (tau + term.coefficient) - 1.0 / tau)
        if act_idx is not None:
            rate = (cmd[act_idx] - a[:, 0]) * (1.0 / actuator.tau)
            dz[:, n] = np.minimum(np.maximum(rate, -actuator.rate_limit), actuator.rate_limit)
        if new_lags:
            yl = model.h(x, u, p)
            for col, j, term in new_lags:
                dz[:, col] = (yl[:, j] - z[:, col]) / term.coefficient
        return dz

    # initial condition: model equilibrium at the first command
    if x0 is None:
        if not hasattr(model, "equilibrium"):
            raise ScenarioError(f"model {model.name} has no equilibrium(); pass x0")
        x0 = model.equilibrium(float(command[0, act_idx if act_idx is not None else 0]))
    z = np.zeros((R, na + len(new_lags) + len(in_lags)))
    z[:, :n] = np.asarray(x0, float)
    if act_idx is not None:
        z[:, n] = command[0, act_idx]
    if new_lags or in_lags:  # the lagged sensors and inputs at rest
        u0 = np.empty((R, nu))
        u0[:] = command[0] + params(0.0)[1]
        if act_idx is not None:
            u0[:, act_idx] = z[:, n] + params(0.0)[1][act_idx]
        for col, j, _ in in_lags:
            z[:, col] = u0[:, j]
        y0 = model.h(z[:, :n], u0, params(0.0)[0])
        for col, j, _ in new_lags:
            z[:, col] = y0[:, j]

    rng = np.random.default_rng(seed)
    Qd = model.process_noise(dt)
    Rm = model.measurement_noise()
    Ru = model.input_noise() if hasattr(model, "input_noise") else np.zeros((nu, nu))
    if noise:
        wq, Vq = np.linalg.eigh(Qd)
        Lq = Vq * np.sqrt(np.clip(wq, 0.0, None))  # Lq Lq^T = Qd, also for singular Qd
        Lr = np.sqrt(np.diag(Rm))
        Lu = np.sqrt(np.diag(Ru))
        w_proc = rng.standard_normal((K, R, n)) @ Lq.T
        w_meas = rng.standard_normal((K, R, m)) * Lr
        w_in = rng.standard_normal((K, R, nu)) * Lu
    res_y = np.array([measurement_resolution(s) for s in np.sqrt(np.diag(Rm))])
    res_u = np.array([measurement_resolution(s) if s > 0 else 1e-9 for s in np.sqrt(np.diag(Ru))])

    nsub = max(1, math.ceil(dt / max_substep - 1e-9))
    hs = dt / nsub
    T = np.arange(K) * dt
    U = np.empty((R, K, nu))
    Y = np.empty((R, K, m))
    X = np.empty((R, K, n))
    ACT = np.empty((R, K))
    tick = max(1, K // 100)
    for k in range(K):
        tk = T[k]
        cmd = command[k]
        x = z[:, :n]
        p, b = params(tk)
        u_clean = np.empty((R, nu))
        u_clean[:] = cmd + b
        if act_idx is not None:
            u_clean[:, act_idx] = z[:, n] + b[act_idx]
        ACT[:, k] = z[:, n] if act_idx is not None else cmd[0]
        y = model.h(x, _engine_input(u_clean, z, tk, in_lags), p)
        for col, j, term in new_lags:
            if tk >= term.t_on:
                y[:, j] = z[:, col]
        for j, term in out_terms:
            if term.kind == "scale":
                if tk >= term.t_on:
                    y[:, j] = y[:, j] * (1.0 + term.coefficient)
            else:
                y[:, j] += _term_value(term, tk, x, u_clean, names)
        X[:, k] = x
        if noise:
            Y[:, k] = y + w_meas[k]
            U[:, k] = u_clean + w_in[k]
        else:
            Y[:, k] = y
            U[:, k] = u_clean
        # integrate to t_{k+1}
        for s in range(nsub):
            ts = tk + s * hs
            k1 = deriv(ts, z, cmd)
            k2 = deriv(ts + hs / 2, z + hs / 2 * k1, cmd)
            k3 = deriv(ts + hs / 2, z + hs / 2 * k2, cmd)
            k4 = deriv(ts + hs, z + hs * k3, cmd)
            z = z + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if noise:
            z[:, :n] += w_proc[k]
        if progress is not None and (k % tick == 0 or k == K - 1):
            progress(k + 1, K)
    Y = np.round(Y / res_y) * res_y
    U = np.round(U / res_u) * res_u
    truth: list[dict] = []
    for c in changes:
        truth.append({"t": c.t_on, "kind": "fault_onset", "name": c.hypothesis.name,
                      "detail": {**asdict(c.hypothesis), "ramp": c.ramp}})
        if c.t_off is not None:
            truth.append({"t": c.t_off, "kind": "fault_clear", "name": c.hypothesis.name,
                          "detail": {**asdict(c.hypothesis), "ramp": c.ramp}})
    for term in terms:
        truth.append({"t": term.t_on, "kind": "hidden_effect", "name": f"{term.kind}:{term.equation}",
                      "detail": {**asdict(term), "term": term.canonical()}})
    truth.sort(key=lambda e: e["t"])
    return SimResult(T, U, Y, X, ACT, truth, dt, in_names, out_names,
                     tuple(float(r) for r in res_u), tuple(float(r) for r in res_y))
