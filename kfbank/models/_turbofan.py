"""The reference engine: NASA's TTECTrA turbofan as a piecewise-linear (PWL) model.

Definition (ENGINE.md of the project; data in ``kfbank/data``, sources in docs/data.md):

- 10 NPSS linearizations at sea-level static, standard day (PC21 ... PC50, 30 % to
  100 % corrected fan speed). Scheduling variable ``sigma = 100 N1 / 5222.27``, clamped to
  [30.05, 100]; A, B, C, D and the trims are interpolated linearly in sigma between the
  bracketing power levels.
- Spools: ``d[N1, N2]/dt = A(sigma)([N1, N2] - x_trim) + B(sigma)(Wf - u_trim)``.
- Temperature sensors T25, T3, T5 lag their true value with tau = 0.7 s.
- State ``[N1, N2, T25_sensed, T3_sensed, T5_sensed]``; measured outputs
  ``N1, N2, P25, T25, Ps3, T3, T5, Fn``; input ``Wf`` as measured by the flowmeter.

Change parameters ``p`` (19 per hypothesis), additive:
``[wf_bias, dN1dot, dN2dot, dy_true(8 outputs), dy_meas(8 outputs)]``: the flowmeter
bias (measured minus burned fuel), offsets on the spool accelerations, offsets on the true
outputs (temperatures before their sensor lag) and sensor biases.
"""
from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass, fields
from importlib import resources

import numpy as np

from .._errors import ConfigError, HypothesisError
from ._hypotheses import Hypothesis
from . import _tf_kernels as _k
from ._compiled import TurbofanTables
from ._protocol import Channel, check_shape, dynamics_classes

__all__ = [
    "NOISE_PROFILES",
    "SENSOR_TAU",
    "SIGMA_MAX",
    "SIGMA_MIN",
    "SIGMA_REF_N1",
    "Turbofan",
    "load_engine_data",
    "load_health_data",
]

SIGMA_REF_N1 = 5222.27  # rpm at 100 % corrected fan speed (SLS standard day)
SIGMA_MIN, SIGMA_MAX = 30.05, 100.0
SENSOR_TAU = 0.7  # s, first-order lag of T25, T3, T5 sensors (NASA AGTF30 sensor model)

OUTPUTS = ("N1", "N2", "P25", "T25", "Ps3", "T3", "T5", "Fn")
UNITS = {"N1": "rpm", "N2": "rpm", "P25": "psia", "T25": "degR", "Ps3": "psia",
         "T3": "degR", "T5": "degR", "Fn": "lbf", "Wf": "lbm/s"}
TEMPS = ("T25", "T3", "T5")
HEALTH_SCALERS = ("fan_eta", "fan_flow", "booster_eta", "booster_flow", "hpc_eta",
                  "hpc_flow", "hpt_eta", "hpt_flow", "lpt_eta", "lpt_flow")

# 1-sigma white Gaussian sensor noise (ENGINE.md). "control-grade": speeds 0.25 %,
# pressures 0.5 %, temperatures 0.75 % of the take-off (PC50) trim values; the load cell
# Fn and the flowmeter are stand instruments and keep their test-stand values.
NOISE_PROFILES = ("test-stand", "control-grade")
_TEST_STAND_SIGMA = {"N1": 2.6, "N2": 7.3, "P25": 0.066, "T25": 1.5, "Ps3": 0.62,
                     "T3": 3.0, "T5": 3.1, "Fn": 55.0, "Wf": 0.0029}
_CONTROL_FRACTION = {"N1": 0.0025, "N2": 0.0025, "P25": 0.005, "Ps3": 0.005,
                     "T25": 0.0075, "T3": 0.0075, "T5": 0.0075}


def custom_sigma(noise: dict) -> dict:
    """A stand's own sensor noise, checked: channel (an output or Wf) -> 1-sigma, a positive
    finite number in the channel's unit. Raises ConfigError naming what is wrong."""
    known = (*OUTPUTS, "Wf")
    out = {}
    for ch, v in noise.items():
        if ch not in known:
            raise ConfigError(f"noise: unknown channel {ch!r} (known: {', '.join(known)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            raise ConfigError(f"noise: the sigma of {ch} must be a positive number ({UNITS[ch]}), got {v!r}")
        out[ch] = float(v)
    return out


# process noise: white spool accelerations, spectral density (rpm/s)^2 s
_SPOOL_DENSITY = (4.0**2, 8.0**2)

_DATA_COLUMNS = {"N1": 0, "N2": 1, "P25": 4, "T25": 5, "Ps3": 6, "T3": 7, "T5": 9, "Fn": 12}


def _read_data(name: str) -> tuple[dict, bytes]:
    raw = resources.files("kfbank").joinpath(f"data/{name}").read_bytes()
    return json.loads(raw), raw


def load_engine_data() -> dict:
    """The packaged TTECTrA linear-model file, parsed."""
    return _read_data("ttectra_linear_models.json")[0]


def load_health_data() -> dict:
    """The packaged health-influence file, parsed."""
    return _read_data("health_influence.json")[0]


@dataclass(frozen=True)
class _Tables:
    knots: np.ndarray  # (K,) corrected fan speed, ascending
    A: np.ndarray  # (K, 2, 2)
    B: np.ndarray  # (K, 2)
    C: np.ndarray  # (K, 8, 2)
    D: np.ndarray  # (K, 8)
    xt: np.ndarray  # (K, 2)
    ut: np.ndarray  # (K,)
    yt: np.ndarray  # (K, 8)
    tags: tuple[str, ...]


def _sls_tables(data: dict) -> _Tables:
    sls = [m for m in data["models"]
           if m["alt_ft"] == 0 and m["mach"] == 0 and m["dT_amb_degR"] == 0]
    if len(sls) < 2:
        raise ConfigError("engine data: fewer than two sea-level-static models")
    sls.sort(key=lambda m: m["nf_corrected_pct"])
    cols = [_DATA_COLUMNS[o] for o in OUTPUTS]
    return _Tables(
        knots=np.array([m["nf_corrected_pct"] for m in sls], float),
        A=np.array([m["A"] for m in sls], float),
        B=np.array([m["B"] for m in sls], float),
        C=np.array([[m["C"][c] for c in cols] for m in sls], float),
        D=np.array([[m["D"][c] for c in cols] for m in sls], float),
        xt=np.array([m["x_trim"] for m in sls], float),
        ut=np.array([m["u_trim"] for m in sls], float),
        yt=np.array([[m["y_trim"][c] for c in cols] for m in sls], float),
        tags=tuple(m["tag"] for m in sls),
    )


@functools.lru_cache(maxsize=None)
def _packaged() -> tuple[str, _Tables, dict]:
    """(digest of both files, the sea-level-static tables, the health file), read and
    parsed once per process (a replay builds its model afresh; parsing took 7 ms of it).
    The tables' arrays are read-only: every engine shares them."""
    data, raw = _read_data("ttectra_linear_models.json")
    hdata, hraw = _read_data("health_influence.json")
    tables = _sls_tables(data)
    for f in fields(tables):
        v = getattr(tables, f.name)
        if isinstance(v, np.ndarray):
            v.flags.writeable = False
    return hashlib.sha256(raw + hraw).hexdigest(), tables, hdata


class Turbofan:
    """The reference engine behind the model protocol (see the module docstring).

    Parameters
    ----------
    noise: ``"test-stand"`` (default) or ``"control-grade"`` sensor noise, or a stand's own:
        a mapping of channel (an output or ``Wf``) to its 1-sigma noise in the channel's
        unit, the channels not in it at their test-stand values (``noise`` is then
        ``"custom"``; ``sensor_sigma`` and ``input_sigma`` hold every channel's figure).
    """

    name = "ttectra-sls-pwl"

    def __init__(self, *, noise: str | dict = "test-stand") -> None:
        custom = custom_sigma(noise) if isinstance(noise, dict) else None
        if custom is None and noise not in NOISE_PROFILES:
            raise ConfigError(f"noise profile must be one of {', '.join(NOISE_PROFILES)} or a table of "
                              f"channel sigmas, got {noise!r}")
        self.noise = "custom" if custom is not None else noise
        self._raw_digest, self.tables, hdata = _packaged()
        t = self.tables
        # all scheduled quantities flattened into one row per knot, so interpolation is a
        # single gather: value(s) = flat[i] + w * dflat[i], w in [0, 1]
        parts = [t.A.reshape(len(t.knots), -1), t.B, t.C.reshape(len(t.knots), -1), t.D,
                 t.xt, t.ut[:, None], t.yt]
        self._flat = np.concatenate(parts, axis=1)
        self._dflat = np.diff(self._flat, axis=0)
        edges = np.cumsum([0] + [p.shape[1] for p in parts])
        self._slices = [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]
        self._dk = 1.0 / np.diff(t.knots)
        self._kernel_tables = (SIGMA_REF_N1, SIGMA_MIN, SIGMA_MAX, np.ascontiguousarray(t.knots),
                               np.ascontiguousarray(self._dk), np.ascontiguousarray(self._flat),
                               np.ascontiguousarray(self._dflat))
        self._tables_c = TurbofanTables(float(SENSOR_TAU), *self._kernel_tables)
        self.sensor_tau = SENSOR_TAU  # s, the T25/T3/T5 sensors' first-order lag
        self.sensor_taus = {o: SENSOR_TAU for o in ("T25", "T3", "T5")}  # each lagged sensor's (s)
        self.states = (Channel("N1", "rpm"), Channel("N2", "rpm"),
                       Channel("T25_sensed", "degR"), Channel("T3_sensed", "degR"),
                       Channel("T5_sensed", "degR"))
        self.inputs = (Channel("Wf", "lbm/s"),)
        self.outputs = tuple(Channel(o, UNITS[o]) for o in OUTPUTS)
        self.param_names = (("wf_bias", "dN1dot", "dN2dot")
                            + tuple(f"dtrue_{o}" for o in OUTPUTS)
                            + tuple(f"bias_{o}" for o in OUTPUTS))
        self._temp_out = np.array([OUTPUTS.index(o) for o in TEMPS])
        self._health = {p["name"]: p for p in hdata["parameters"]}
        # sensor noise
        takeoff = t.yt[-1]
        sig = dict(_TEST_STAND_SIGMA)
        if noise == "control-grade":
            for o, frac in _CONTROL_FRACTION.items():
                sig[o] = frac * float(takeoff[OUTPUTS.index(o)])
        sig.update(custom or {})
        self.sensor_sigma = {o: sig[o] for o in OUTPUTS}
        self.input_sigma = {"Wf": sig["Wf"]}

    # ---- sizes -----------------------------------------------------------------
    @property
    def n_x(self) -> int:
        return 5

    @property
    def n_u(self) -> int:
        return 1

    @property
    def n_y(self) -> int:
        return 8

    @property
    def n_p(self) -> int:
        return 19

    @property
    def takeoff_fuel_flow(self) -> float:
        return float(self.tables.ut[-1])

    # ---- schedule --------------------------------------------------------------
    def operating_point(self, x: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """Corrected fan speed sigma in percent, clamped to [30.05, 100]; (M,)."""
        s = (100.0 / SIGMA_REF_N1) * np.asarray(x)[..., 0]
        return np.minimum(np.maximum(s, SIGMA_MIN), SIGMA_MAX)

    def _interp(self, sigma: np.ndarray):
        _, _, _, kn, dk, flat, dflat = self._kernel_tables
        row = _k.sched_rows(np.ascontiguousarray(sigma, dtype=float), kn, dk, flat, dflat)
        sa, sb, sc, sd, sx, su, sy = self._slices
        M = row.shape[0]
        return (row[:, sa].reshape(M, 2, 2), row[:, sb], row[:, sc].reshape(M, 8, 2), row[:, sd],
                row[:, sx], row[:, su.start], row[:, sy])

    def schedule_at(self, sigma: float | np.ndarray):
        """(A, B, C, D, x_trim, u_trim, y_trim) of the spool/output model at ``sigma``."""
        s = np.atleast_1d(np.asarray(sigma, float))
        return self._interp(np.minimum(np.maximum(s, SIGMA_MIN), SIGMA_MAX))

    # ---- dynamics --------------------------------------------------------------
    def _check(self, x, u, p):
        # fast path for well-formed float arrays (the hot loops); full check otherwise
        if (type(x) is np.ndarray and type(u) is np.ndarray and type(p) is np.ndarray
                and x.ndim == 2 and x.shape[1] == 5 and u.shape == (x.shape[0], 1)
                and p.shape == (x.shape[0], 19) and x.dtype == u.dtype == p.dtype == np.float64):
            return x, u, p
        x = check_shape("x", x, (None, 5))
        M = x.shape[0]
        u = check_shape("u", u, (M, 1))
        p = check_shape("p", p, (M, 19))
        return x, u, p

    def true_outputs(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Engine outputs before the sensors (temperatures before their lag); (M, 8)."""
        x, u, p = self._check(x, u, p)
        return _k.ytrue_rows(x, u, p, *self._kernel_tables)

    def f(self, x: np.ndarray, u: np.ndarray, p: np.ndarray, *, tau: float = SENSOR_TAU) -> np.ndarray:
        x, u, p = self._check(x, u, p)
        return _k.f_rows(x, u, p, float(tau), *self._kernel_tables)

    def h(self, x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
        x, u, p = self._check(x, u, p)
        return _k.h_rows(x, u, p, *self._kernel_tables)

    def jacobians(self, x: np.ndarray, u: np.ndarray, p: np.ndarray, *, tau: float = SENSOR_TAU):
        """Frozen-schedule linearization: A(sigma), B(sigma), C(sigma), D(sigma) at the
        current sigma, neglecting the derivative of the schedule itself (NASA PWL)."""
        x, u, p = self._check(x, u, p)
        A, B, C, D, *_ = self._interp(self.operating_point(x))
        M = x.shape[0]
        T = self._temp_out
        Fx = np.zeros((M, 5, 5))
        Fx[:, :2, :2] = A
        Fx[:, 2:, :2] = C[:, T, :] / tau
        Fx[:, 2:, 2:] = -np.eye(3) / tau
        Fu = np.zeros((M, 5, 1))
        Fu[:, :2, 0] = B
        Fu[:, 2:, 0] = D[:, T] / tau
        Hx = np.zeros((M, 8, 5))
        Hx[:, :, :2] = C
        Hx[:, T, :2] = 0.0
        Hx[:, T, 2 + np.arange(3)] = 1.0
        Hu = np.zeros((M, 8, 1))
        Hu[:, :, 0] = D
        Hu[:, T, 0] = 0.0
        return Fx, Fu, Hx, Hu

    # ---- noise -----------------------------------------------------------------
    def process_noise(self, dt: float) -> np.ndarray:
        """Covariance of the per-step random state change: density * dt on the spools."""
        Q = np.zeros((5, 5))
        Q[0, 0], Q[1, 1] = _SPOOL_DENSITY[0] * dt, _SPOOL_DENSITY[1] * dt
        return Q

    def measurement_noise(self) -> np.ndarray:
        return np.diag([self.sensor_sigma[o] ** 2 for o in OUTPUTS])

    def input_noise(self) -> np.ndarray:
        return np.diag([self.input_sigma["Wf"] ** 2])

    # ---- equilibrium -------------------------------------------------------------
    def equilibrium(self, wf: float, p: np.ndarray | None = None, *, iters: int = 50) -> np.ndarray:
        """Steady state (5,) at measured fuel flow ``wf`` (Newton on the frozen Jacobian)."""
        pp = np.zeros((1, 19)) if p is None else np.asarray(p, float).reshape(1, 19)
        u = np.array([[float(wf)]])
        # start on the trim line
        ut = self.tables.ut
        sig0 = float(np.interp(wf - pp[0, 0], ut, self.tables.knots))
        *_, xt, _, _ = self.schedule_at(sig0)
        x = np.zeros((1, 5))
        x[0, :2] = xt[0]
        for _ in range(iters):
            y = self.true_outputs(x, u, pp)
            x[0, 2:] = y[0, self._temp_out]
            fx = self.f(x, u, pp)
            J = self.jacobians(x, u, pp)[0][0][:2, :2]
            step = np.linalg.solve(J, fx[0, :2])
            x[0, :2] -= step
            if np.max(np.abs(step)) < 1e-10:
                break
        y = self.true_outputs(x, u, pp)
        x[0, 2:] = y[0, self._temp_out]
        return x[0].copy()

    # ---- filtering helpers --------------------------------------------------------
    def predict(self, x: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float) -> np.ndarray:
        """State after ``dt`` with the input held: classical RK4, steps of at most 20 ms
        (``_tf_kernels.MAX_STEP``)."""
        x, u, p = self._check(x, u, p)
        out = np.empty_like(x)
        _k.predict_into(x, u, p, float(dt), self._tables_c, out)
        return out

    def compiled(self, dt: float):
        """The tables of the compiled kernels (``models._compiled``); dt is not needed."""
        return self._tables_c

    operating_range = (SIGMA_MIN, SIGMA_MAX)  # where ``operating_point`` goes (it is clipped to it)

    def schedule_point(self, sigma: float) -> tuple[np.ndarray, np.ndarray]:
        """A state (n,) and input (nu,) on the trim line at operating point ``sigma``: the
        linearization point of the gain schedule."""
        _, _, _, _, xt, ut, yt = self.schedule_at(sigma)
        return np.concatenate([xt[0], yt[0, self._temp_out]]), np.array([ut[0]])

    def initial_state(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Steady state at the measured input; speeds and temperatures from the readings
        where present (all present: the readings, no equilibrium to solve)."""
        read = ((0, 0), (1, 1), (2, 3), (3, 5), (4, 6))
        if all(np.isfinite(y[j]) for _, j in read):
            return np.array([float(y[j]) for _, j in read])
        x = self.equilibrium(float(u[0]))
        for i, j in read:
            if np.isfinite(y[j]):
                x[i] = y[j]
        return x

    # ---- hypotheses ------------------------------------------------------------
    def parameters(self, hyp: Hypothesis) -> np.ndarray:
        p = np.zeros(19)
        if hyp.kind == "nominal":
            return p
        if hyp.kind == "sensor_bias":
            if hyp.target not in OUTPUTS:
                raise HypothesisError(f"hypothesis {hyp.name!r}: unknown sensor {hyp.target!r}; "
                                      f"sensors are {', '.join(OUTPUTS)}")
            p[11 + OUTPUTS.index(hyp.target)] = hyp.size
        elif hyp.kind == "input_bias":
            if hyp.target != "Wf":
                raise HypothesisError(f"hypothesis {hyp.name!r}: unknown input {hyp.target!r}; the input is Wf")
            p[0] = hyp.size
        elif hyp.kind == "health":
            if hyp.target not in self._health:
                raise HypothesisError(f"hypothesis {hyp.name!r}: unknown health scaler {hyp.target!r}; "
                                      f"scalers are {', '.join(HEALTH_SCALERS)}")
            L, Mi = self.health_direction(hyp.target)
            p[1:3] = L * hyp.size
            p[3:11] = Mi * hyp.size
        elif hyp.kind == "state_offset":
            if hyp.target not in ("N1", "N2"):
                raise HypothesisError(f"hypothesis {hyp.name!r}: state_offset target must be N1 or N2, got {hyp.target!r}")
            p[1 + ("N1", "N2").index(hyp.target)] = hyp.size
        else:  # pragma: no cover - Hypothesis validates kinds
            raise HypothesisError(f"hypothesis {hyp.name!r}: kind {hyp.kind!r} not supported by {self.name}")
        return p

    def dynamics_classes(self, p: np.ndarray) -> np.ndarray:
        """Rows whose prediction is the same (see ``_protocol``): the prediction reads the
        fuel-flow bias, the spool offsets and the true-output offsets (the temperature
        sensors' states lag the true temperatures), not the sensor biases."""
        return dynamics_classes(p, slice(0, 11))

    def health_direction(self, scaler: str) -> tuple[np.ndarray, np.ndarray]:
        """(L (2,), M (8,)) per +1 % of ``scaler``, used as given at every power level."""
        e = self._health[scaler]
        L = np.array([e["L"]["N1"], e["L"]["N2"]], float)
        Mi = np.array([e["M"].get(o, 0.0) for o in OUTPUTS], float)
        return L, Mi

    def default_hypotheses(self) -> tuple[Hypothesis, ...]:
        """The default bank of ENGINE.md: nominal, 16 sensor biases (+-5 sigma), 2 flowmeter
        biases (+-2 % of take-off fuel flow), 10 health changes (-2 %): 29."""
        hs = [Hypothesis("nominal", "nominal")]
        for o in OUTPUTS:
            s = self.sensor_sigma[o]
            for sign, tag in ((1, "+"), (-1, "-")):
                hs.append(Hypothesis(f"sensor_bias:{o}:{tag}5sigma", "sensor_bias", o, sign * 5 * s, UNITS[o]))
        for sign, tag in ((1, "+"), (-1, "-")):
            hs.append(Hypothesis(f"flowmeter_bias:{tag}2%", "input_bias", "Wf",
                                 sign * 0.02 * self.takeoff_fuel_flow, "lbm/s"))
        for sc in HEALTH_SCALERS:
            hs.append(Hypothesis(f"health:{sc}:-2%", "health", sc, -2.0, "%"))
        return tuple(hs)

    def sentinel_hypotheses(self) -> tuple[Hypothesis, ...]:
        """Changes outside any bank of this engine, each a step in one spool's acceleration
        (a power extraction or a bleed switched on, a rub: what ``kfbank msd`` names later),
        of either sign: the pipeline runs them beside the bank, sized from the data (1 to
        20 times these 50 rpm/s), and declares ``unexplained`` when one fits best (a health
        direction sized down would otherwise absorb them)."""
        return tuple(Hypothesis(f"unexplained:d({s})/dt:{tag}", "state_offset", s, sign * 50.0, "rpm/s")
                     for s in ("N1", "N2") for sign, tag in ((1, "+"), (-1, "-")))

    def digest(self) -> str:
        """Digest of the model definition: data files, noise profile, sensor lag."""
        h = hashlib.sha256(self._raw_digest.encode())
        h.update(f"{self.name}|{self.noise}|{SENSOR_TAU}|{SIGMA_MIN}|{SIGMA_MAX}|{SIGMA_REF_N1}".encode())
        if self.noise == "custom":  # (a profile's digest is as it was before custom noise existed)
            h.update(json.dumps({**self.sensor_sigma, **self.input_sigma}, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def describe(self) -> dict:
        return {"name": self.name, "noise": self.noise, "digest": self.digest(),
                "states": [c.__dict__ for c in self.states],
                "inputs": [c.__dict__ for c in self.inputs],
                "outputs": [c.__dict__ for c in self.outputs],
                "sensor_sigma": self.sensor_sigma, "input_sigma": self.input_sigma}

