"""A model plus the structural terms the gap workflow found: a model file, data only.

``kfbank msd`` writes ``model.json``::

    {"base": "ttectra-sls-pwl", "base_digest": "...", "noise": "test-stand",
     "terms": [{"equation": "d(N1)/dt", "kind": "poly", "term": "N1*Wf", "coefficient": 0.12,
                "unit": "...", "monomials": [{"powers": {"N1": 1, "Wf": 1}, "coefficient": 0.12},
                                             {"powers": {"N1": 1}, "coefficient": -0.144}, ...]},
               {"equation": "d(N2)/dt", "kind": "spline", "term": "bspline3(N2; 11800, 13000)",
                "coefficient": -60.0, "unit": "rpm/s", "variable": "N2",
                "knots": [11800, 12100, 12400, 12700, 13000]},
               {"equation": "T5", "kind": "lag", "term": "lag(T5)", "coefficient": 0.3, "unit": "s"},
               {"equation": "d(N1)/dt", "kind": "lag", "term": "lag(N1)", "coefficient": 0.15, "unit": "1"},
               {"equation": "Ps3", "kind": "scale", "term": "Ps3", "coefficient": 0.01, "unit": "1"},
               {"equation": "d(N2)/dt", "kind": "step", "t_change": 47.31, ...}],
     "hypotheses": [...]}

:func:`load_model` reads it as a model: the base model with the terms that are part of
the engine's structure added,

- ``poly`` in a state equation ``d(X)/dt`` or an output equation: the polynomial
  ``sum c * prod(v ** k)`` over the model's states and inputs by name (raw units), added;
- ``spline`` in a state equation: ``coefficient`` times the cubic B-spline basis function
  of one state or input ``variable`` on its five ``knots`` (raw units, increasing; zero
  outside them, 2/3 of the coefficient at the middle knot when they are equally spaced);
- ``lag`` of a lagged sensor: its time constant is the base's plus ``coefficient`` s; of a
  sensor the base has without a lag (a pressure line, a speed pickup's filter): the
  model gains a state ``<output>_sensed`` that lags the true output with time constant
  ``coefficient`` s (the base's is 0), and the reading is that state (plus the sensor's
  bias); of an input (``"equation": "Wf"``: fuel that reaches the burner later than the
  flowmeter reads it, a time constant the spool equations lack): the model gains a state
  ``<input>_lagged`` that lags the measured input with time constant ``coefficient`` s,
  and the engine's equations take it in the input's place; of a state equation
  (``"equation": "d(N1)/dt"``: a spool whose time constants are not the base's, its
  inertia or a lag its equation lacks): the state's rate divided by ``1 + coefficient``
  (its time constants ``1 + coefficient`` times the base's; the factors of several
  multiply);
- ``scale`` of an output: the measured value times ``1 + coefficient``;

Steps and ramps in time (a change at t = 47.31 s of that recording), scale errors from a
time on (a ``scale`` with ``t_change``) and health changes are changes, not structure: the
model ignores them (the steps and health changes are the file's ``hypotheses``, for
``--hypotheses``). The file is data: the terms are parsed, never evaluated as code.
"""
from __future__ import annotations

import hashlib
import json
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline

from .._errors import ConfigError
from ._protocol import Channel, rk4_predict
from ._turbofan import NOISE_PROFILES, Turbofan

__all__ = ["AugmentedModel", "bspline3", "load_model", "model_from_data"]

STRUCTURAL = ("poly", "spline", "lag", "scale")


def bspline3(knots):
    """The cubic B-spline basis function on five increasing knots and its derivative, as
    functions of an array (zero outside the knots). The one place msd's spline candidates
    and the model file's spline terms are evaluated."""
    return _bspline3(tuple(float(k) for k in knots))


@lru_cache(maxsize=512)
def _bspline3(knots):
    b = BSpline.basis_element(np.asarray(knots), extrapolate=False)
    db = b.derivative()

    def value(v):
        return np.nan_to_num(b(np.asarray(v, float)), nan=0.0)

    def slope(v):
        return np.nan_to_num(db(np.asarray(v, float)), nan=0.0)

    return value, slope
MAX_STEP = 0.02  # s, RK4 steps of the prediction (as the base turbofan)
BASES = {"ttectra-sls-pwl": Turbofan}


class AugmentedModel:
    """``base`` with structural ``terms`` (dicts as in the model file). The model protocol
    of the base, evaluated with the terms; hypotheses are the base's (their parameters
    enter the base's equations as before)."""

    def __init__(self, base, terms, *, source: str = "model file") -> None:
        self.base = base
        self.source = source
        self.states, self.inputs, self.outputs = base.states, base.inputs, base.outputs
        self._n0 = len(base.states)
        self._out_lag: list[tuple[int, float]] = []  # (output index, time constant s): an added sensor state each
        self._in_lag: list[tuple[int, float]] = []  # (input index, time constant s): an added input state each
        self.param_names = base.param_names
        self.scheduled = getattr(base, "scheduled", True)
        self.operating_range = getattr(base, "operating_range", None)
        self.sensor_tau = getattr(base, "sensor_tau", None)
        st = [c.name for c in base.states]
        ins = [c.name for c in base.inputs]
        outs = [c.name for c in base.outputs]
        self._poly_x: list[tuple[int, np.ndarray, list]] = []  # (state row, coefficients, [(var kind, index, power)])
        self._poly_y: list[tuple[int, np.ndarray, list]] = []
        self._spline: list[tuple] = []  # (state row, c, "x"|"u", index, (b, db), the five knots)
        self._lag: dict[int, float] = {}  # state row -> the factor of its rate: a sensed state's tau / (tau + dtau), a spool's 1 / (1 + c)
        self._scale = np.ones(len(outs))
        self.terms: list[dict] = []
        seen_poly = set()
        lag_sum: dict[int, float] = {}  # output -> the lag terms' coefficients (s), summed
        in_lag_sum: dict[int, float] = {}  # input -> likewise
        state_lag: dict[int, float] = {}  # state row -> the factor of its time constants (lags of d(X)/dt)
        for i, t in enumerate(terms):
            where = f"{source}: term {i + 1}"
            if not isinstance(t, dict) or t.get("kind") not in STRUCTURAL + ("step", "ramp", "health"):
                raise ConfigError(f"{where}: kind must be one of {', '.join(STRUCTURAL + ('step', 'ramp', 'health'))}")
            if t["kind"] not in STRUCTURAL or (t["kind"] == "scale" and t.get("t_change") is not None):
                continue  # a change (a scale from a time on too): the file's hypotheses hold it, or none
            eq = t.get("equation")
            coef = t.get("coefficient")
            if not isinstance(coef, (int, float)) or isinstance(coef, bool) or not np.isfinite(coef):
                raise ConfigError(f"{where}: 'coefficient' must be a finite number, got {coef!r}")
            if t["kind"] == "poly":
                # one polynomial per equation: msd writes it with each of its highest-order terms
                key = (eq, json.dumps(t.get("monomials"), sort_keys=True))
                if key in seen_poly:
                    continue
                seen_poly.add(key)
                self._add_poly(t, eq, st, ins, outs, where)
            elif t["kind"] == "spline":
                self._add_spline(t, eq, st, ins, where)
            elif t["kind"] == "lag" and eq in ins:
                j = ins.index(eq)
                tau = in_lag_sum.get(j, 0.0)
                if not tau + coef > 0:
                    raise ConfigError(f"{where}: the time constant of {eq}, {tau:g} + {coef:g} s, must be positive")
                in_lag_sum[j] = tau + float(coef)
            elif t["kind"] == "lag" and isinstance(eq, str) and eq.startswith("d(") and eq.endswith(")/dt"):
                x = eq[2:-4]
                if x not in st:
                    raise ConfigError(f"{where}: a state equation's lag needs one of the model's states "
                                      f"({st}), got {eq!r}")
                if not 1.0 + coef > 0:
                    raise ConfigError(f"{where}: the time constants of {x} scaled by 1 + {coef:g} must stay "
                                      "positive (coefficient > -1)")
                row = st.index(x)
                state_lag[row] = state_lag.get(row, 1.0) * (1.0 + float(coef))
            elif t["kind"] == "lag":
                if eq not in outs:
                    raise ConfigError(f"{where}: a lag is a sensor's, an input's or a state equation's, equation "
                                      f"must be an output ({outs}), an input ({ins}) or d(<state>)/dt, got {eq!r}")
                # lags add up: msd on a model file finds a further change of a sensor's time constant
                j = outs.index(eq)
                lagged = f"{eq}_sensed" in st and self.sensor_tau is not None  # the base's lagged sensor
                tau = (float(self.sensor_tau) if lagged else 0.0) + lag_sum.get(j, 0.0)
                if not tau + coef > 0:
                    raise ConfigError(f"{where}: the time constant of {eq}, {tau:g} + {coef:g} s, must be positive")
                lag_sum[j] = lag_sum.get(j, 0.0) + float(coef)
            else:
                if eq not in outs:
                    raise ConfigError(f"{where}: a scale error needs an output, {eq!r} is not one of {outs}")
                self._scale[outs.index(eq)] *= 1.0 + float(coef)
            self.terms.append(t)
        self.name = f"{base.name}+{len(self.terms)}terms"
        # each sensor's time constant (s): the base's lagged sensors' changed by the
        # file's lags (the state's rate scaled by tau / (tau + dtau)), the others' a state
        # of their own (an output the base reads without a lag)
        self.sensor_taus = {o: float(self.sensor_tau) for o in outs
                            if f"{o}_sensed" in st and self.sensor_tau is not None}
        for j, dtau in lag_sum.items():
            if outs[j] in self.sensor_taus:
                tau = self.sensor_taus[outs[j]]
                self._lag[st.index(f"{outs[j]}_sensed")] = tau / (tau + dtau)
                self.sensor_taus[outs[j]] = tau + dtau
            else:
                self._out_lag.append((j, dtau))
                self.sensor_taus[outs[j]] = dtau
        for row, fac in state_lag.items():  # the state's rate (and its slopes) divided by the factor
            self._lag[row] = self._lag.get(row, 1.0) / fac
        self._in_lag = sorted(in_lag_sum.items())
        self.input_taus = {ins[j]: tau for j, tau in self._in_lag}
        self.states = (tuple(base.states)
                       + tuple(Channel(f"{outs[j]}_sensed", base.outputs[j].unit) for j, _ in self._out_lag)
                       + tuple(Channel(f"{ins[j]}_lagged", base.inputs[j].unit) for j, _ in self._in_lag))

    # ---- states of the added lags -----------------------------------------------------------
    def _split(self, x):
        """(the base's states, the added sensor states) of x (M, n)."""
        return np.ascontiguousarray(x[:, :self._n0]), x[:, self._n0:self._n0 + len(self._out_lag)]

    def _engine_input(self, x, u):
        """The inputs as the engine takes them: each lagged input's column its state."""
        if not self._in_lag:
            return u
        u = np.array(u, float)
        k0 = self._n0 + len(self._out_lag)
        for q, (j, _) in enumerate(self._in_lag):
            u[:, j] = x[:, k0 + q]
        return u

    def _extend(self, xb, u, p):
        """xb (M, n0) with each added sensor state at its true output and each added input
        state at its input (at rest)."""
        parts = [xb]
        if self._out_lag:
            parts.append(self.base.true_outputs(xb, u, p)[:, [j for j, _ in self._out_lag]])
        if self._in_lag:
            parts.append(np.asarray(u, float)[:, [j for j, _ in self._in_lag]])
        return np.concatenate(parts, axis=1) if len(parts) > 1 else xb

    def _add_poly(self, t, eq, st, ins, outs, where):
        if eq is None or not ((eq.startswith("d(") and eq.endswith(")/dt") and eq[2:-4] in st) or eq in outs):
            raise ConfigError(f"{where}: equation must be d(<state>)/dt or an output, got {eq!r}")
        monos = t.get("monomials")
        if not isinstance(monos, list) or not monos:
            raise ConfigError(f"{where}: a polynomial needs 'monomials' [{{'powers': {{...}}, 'coefficient': c}}]")
        for mono in monos:
            if (not isinstance(mono, dict) or not isinstance(mono.get("powers"), dict)
                    or not isinstance(mono.get("coefficient"), (int, float)) or isinstance(mono["coefficient"], bool)):
                raise ConfigError(f"{where}: each monomial is {{'powers': {{var: k}}, 'coefficient': c}}, got {mono!r}")
            fac = []
            for v, k in mono["powers"].items():
                if not isinstance(k, int) or isinstance(k, bool) or not 0 < k <= 6:
                    raise ConfigError(f"{where}: power of {v!r} must be an integer 1..6, got {k!r}")
                if v in st:
                    fac.append(("x", st.index(v), k))
                elif v in ins:
                    fac.append(("u", ins.index(v), k))
                else:
                    raise ConfigError(f"{where}: unknown variable {v!r} (states {st}, inputs {ins})")
            row = (st.index(eq[2:-4]), float(mono["coefficient"]), fac) if eq.startswith("d(") else \
                (outs.index(eq), float(mono["coefficient"]), fac)
            (self._poly_x if eq.startswith("d(") else self._poly_y).append(row)

    def _add_spline(self, t, eq, st, ins, where):
        if eq is None or not (eq.startswith("d(") and eq.endswith(")/dt") and eq[2:-4] in st):
            raise ConfigError(f"{where}: a spline's equation must be d(<state>)/dt, got {eq!r}")
        v = t.get("variable")
        if v not in st and v not in ins:
            raise ConfigError(f"{where}: a spline's variable must be a state or an input ({st + ins}), got {v!r}")
        kn = t.get("knots")
        if (not isinstance(kn, list) or len(kn) != 5
                or not all(isinstance(k, (int, float)) and not isinstance(k, bool) and np.isfinite(k) for k in kn)
                or not all(a < b for a, b in zip(kn, kn[1:]))):
            raise ConfigError(f"{where}: a spline needs 'knots': five increasing numbers, got {kn!r}")
        kind, j = ("x", st.index(v)) if v in st else ("u", ins.index(v))
        self._spline.append((st.index(eq[2:-4]), float(t["coefficient"]), kind, j, bspline3(kn),
                             tuple(float(k) for k in kn)))

    # ---- the terms and their derivatives ------------------------------------------------
    @staticmethod
    def _mono(fac, x, u):
        v = np.ones(x.shape[0])
        for kind, i, k in fac:
            v = v * (x[:, i] if kind == "x" else u[:, i]) ** k
        return v

    @staticmethod
    def _mono_grad(fac, x, u):
        """(d/dx (M, n), d/du (M, nu)) of one monomial."""
        gx, gu = np.zeros_like(x), np.zeros_like(u)
        for j, (kind, i, k) in enumerate(fac):
            d = k * (x[:, i] if kind == "x" else u[:, i]) ** (k - 1)
            for j2, (kind2, i2, k2) in enumerate(fac):
                if j2 != j:
                    d = d * (x[:, i2] if kind2 == "x" else u[:, i2]) ** k2
            (gx if kind == "x" else gu)[:, i] += d
        return gx, gu

    # ---- the model protocol -------------------------------------------------------------
    def f(self, x, u, p):
        x, u_meas = np.asarray(x, float), np.asarray(u, float)
        xfull = x
        u = self._engine_input(x, u_meas)
        x, xs = self._split(x)
        out = np.array(self.base.f(x, u, p), float)
        if self._out_lag:  # an added sensor state follows the true output
            yt = self.base.true_outputs(x, u, p)
            out = np.concatenate([out, np.stack([(yt[:, j] - xs[:, q]) / tau for q, (j, tau)
                                                 in enumerate(self._out_lag)], axis=1)], axis=1)
        for row, fac_row in self._lag.items():
            out[:, row] *= fac_row
        for row, c, fac in self._poly_x:
            out[:, row] += c * self._mono(fac, x, u)
        for row, c, kind, j, (b, _), _ in self._spline:
            out[:, row] += c * b((x if kind == "x" else u)[:, j])
        if self._in_lag:  # an added input state follows the measured input
            k0 = self._n0 + len(self._out_lag)
            out = np.concatenate([out, np.stack([(u_meas[:, j] - xfull[:, k0 + q]) / tau for q, (j, tau)
                                                 in enumerate(self._in_lag)], axis=1)], axis=1)
        return out

    def h(self, x, u, p):
        x, u = np.asarray(x, float), np.asarray(u, float)
        u = self._engine_input(x, u)
        x, xs = self._split(x)
        out = np.array(self.base.h(x, u, p), float)
        if self._out_lag:  # the reading of a lagged sensor: its state, plus what the sensor adds (its bias)
            yt = self.base.true_outputs(x, u, p)
            for q, (j, _) in enumerate(self._out_lag):
                out[:, j] += xs[:, q] - yt[:, j]
        for row, c, fac in self._poly_y:
            out[:, row] += c * self._mono(fac, x, u)
        return out * self._scale

    def jacobians(self, x, u, p):
        x, u = np.asarray(x, float), np.asarray(u, float)
        u = self._engine_input(x, u)
        x = x[:, :self._n0 + len(self._out_lag)]
        xfull = x
        x, _ = self._split(x)
        Fx, Fu, Hx, Hu = (np.array(a, float) for a in self.base.jacobians(x, u, p))
        if self._out_lag:
            # the true output's slopes are the reading's (a bias is a constant); the added
            # state s of output j: ds/dt = (y_j - s) / tau, the reading y_j -> s
            M, n0, q = x.shape[0], self._n0, len(self._out_lag)
            Fx = np.concatenate([np.concatenate([Fx, np.zeros((M, n0, q))], axis=2), np.zeros((M, q, n0 + q))], axis=1)
            Fu = np.concatenate([Fu, np.zeros((M, q, Fu.shape[2]))], axis=1)
            Hx = np.concatenate([Hx, np.zeros((M, Hx.shape[1], q))], axis=2)
            for r, (j, tau) in enumerate(self._out_lag):
                Fx[:, n0 + r, :n0] = Hx[:, j, :n0] / tau
                Fx[:, n0 + r, n0 + r] = -1.0 / tau
                Fu[:, n0 + r] = Hu[:, j] / tau
                Hx[:, j, :] = 0.0
                Hx[:, j, n0 + r] = 1.0
                Hu[:, j] = 0.0
        x = xfull
        for row, fac_row in self._lag.items():
            Fx[:, row] *= fac_row
            Fu[:, row] *= fac_row
        for row, c, fac in self._poly_x:
            gx, gu = self._mono_grad(fac, x, u)
            Fx[:, row] += c * gx
            Fu[:, row] += c * gu
        for row, c, kind, j, (_, db), _ in self._spline:
            (Fx if kind == "x" else Fu)[:, row, j] += c * db((x if kind == "x" else u)[:, j])
        for row, c, fac in self._poly_y:
            gx, gu = self._mono_grad(fac, x, u)
            Hx[:, row] += c * gx
            Hu[:, row] += c * gu
        Hx, Hu = Hx * self._scale[:, None], Hu * self._scale[:, None]
        if self._in_lag:
            # the added state v of input j: dv/dt = (u_j - v) / tau, and the engine's
            # equations take v for u_j (their slopes in u_j become slopes in v)
            M, k0, q = x.shape[0], Fx.shape[1], len(self._in_lag)
            cols = [j for j, _ in self._in_lag]
            Fx = np.concatenate([np.concatenate([Fx, Fu[:, :, cols]], axis=2), np.zeros((M, q, k0 + q))], axis=1)
            Hx = np.concatenate([Hx, Hu[:, :, cols]], axis=2)
            Fu = np.concatenate([Fu, np.zeros((M, q, Fu.shape[2]))], axis=1)
            Fu[:, :k0, cols] = 0.0
            Hu[:, :, cols] = 0.0
            for r, (j, tau) in enumerate(self._in_lag):
                Fx[:, k0 + r, k0 + r] = -1.0 / tau
                Fu[:, k0 + r, j] = 1.0 / tau
        return Fx, Fu, Hx, Hu

    def structure(self) -> dict:
        """The terms as the equations take them, for loops that evaluate the base's
        equations and add the terms themselves (msd's compiled filter): the number of
        added states (lags of unlagged sensors and of inputs), each base state's rate
        factor (n0,), the polynomials of the state and of the output equations
        [(row, coefficient, [(on a state, index, power)])], the splines [(row,
        coefficient, on a state, index, knots)] and each output's scale factor (m,). In
        ``f``'s order: the base's rates times the factors, plus the polynomials, plus the
        splines; in ``h``'s: the base's outputs plus the polynomials, times the scale."""
        factors = np.ones(self._n0)
        for row, fac in self._lag.items():
            factors[row] = fac

        def polys(rows):
            return [(row, c, [(kind == "x", i, k) for kind, i, k in fac]) for row, c, fac in rows]
        return {"added_states": len(self._out_lag) + len(self._in_lag), "rate_factors": factors,
                "state_polys": polys(self._poly_x), "output_polys": polys(self._poly_y),
                "splines": [(row, c, kind == "x", j, kn) for row, c, kind, j, _, kn in self._spline],
                "output_scale": self._scale.copy()}

    def predict(self, x, u, p, dt):
        return rk4_predict(self.f, np.asarray(x, float), np.asarray(u, float), p, dt, MAX_STEP)

    def process_noise(self, dt):
        Q = np.asarray(self.base.process_noise(dt), float)
        q = len(self._out_lag) + len(self._in_lag)
        return np.pad(Q, ((0, q), (0, q))) if q else Q  # a lag is exact: no noise of its own

    def measurement_noise(self):
        return self.base.measurement_noise()

    def input_noise(self):
        return self.base.input_noise()

    def parameters(self, hyp):
        return self.base.parameters(hyp)

    def operating_point(self, x, u=None):
        return self.base.operating_point(np.asarray(x, float)[..., :self._n0], u)

    def schedule_point(self, sigma):
        x0, u0 = self.base.schedule_point(sigma)
        return self._extend(x0[None], u0[None], self._p0())[0], u0

    def initial_state(self, u, y):
        xb = np.asarray(self.base.initial_state(u, y), float)
        if not self._out_lag and not self._in_lag:
            return xb
        x = self._extend(xb[None], np.asarray(u, float)[None], self._p0())[0]
        for q, (j, _) in enumerate(self._out_lag):  # from its reading where there is one
            if np.isfinite(y[j]):
                x[self._n0 + q] = y[j]
        return x

    def equilibrium(self, wf, p=None, **kw):
        xb = np.asarray(self.base.equilibrium(wf, p, **kw), float)
        pp = self._p0() if p is None else np.asarray(p, float).reshape(1, -1)
        return self._extend(xb[None], np.array([[float(wf)]]), pp)[0]

    def true_outputs(self, x, u, p):
        x = np.asarray(x, float)
        return self.base.true_outputs(self._split(x)[0], self._engine_input(x, np.asarray(u, float)), p)

    def _p0(self):
        return np.zeros((1, len(self.param_names)))

    def default_hypotheses(self):
        return self.base.default_hypotheses()

    def sentinel_hypotheses(self):
        return tuple(getattr(self.base, "sentinel_hypotheses", tuple)())

    def digest(self) -> str:
        h = hashlib.sha256(self.base.digest().encode())
        h.update(json.dumps(self.terms, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def describe(self) -> dict:
        d = dict(self.base.describe())
        d.update(name=self.name, digest=self.digest(), base=self.base.name, terms=self.terms)
        return d


def model_from_data(data: dict, source: str = "model file", *, noise: str | None = None) -> AugmentedModel:
    """A model file's object as a model. The base runs with the sensor noise ``noise`` if
    given, else the file's ``"noise"`` (what the file was made with: a profile name, or a
    table of channel sigmas; default ``"test-stand"``); ``base_digest`` is checked against
    the base with the file's noise, so a model found on one stand's data can run with
    another's noise."""
    if not isinstance(data, dict) or "base" not in data:
        raise ConfigError(f"{source}: a model file is an object with 'base' (and 'terms')")
    cls = BASES.get(data["base"])
    if cls is None:
        raise ConfigError(f"{source}: unknown base model {data['base']!r} (known: {', '.join(BASES)})")
    made_with = data.get("noise")
    if made_with is not None and not isinstance(made_with, dict) and made_with not in NOISE_PROFILES:
        raise ConfigError(f"{source}: 'noise' must be one of {', '.join(NOISE_PROFILES)} or a table of channel "
                          f"sigmas, got {made_with!r}")
    try:
        base = cls() if made_with is None else cls(noise=made_with)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    want = data.get("base_digest")
    if want is not None and want != base.digest():
        raise ConfigError(f"{source}: made for base model digest {want}, this kfbank's {data['base']} is "
                          f"{base.digest()} (another version of the engine data or noise profile)")
    if noise is not None and noise != noise_spec(base):
        base = cls(noise=noise)
    terms = data.get("terms", [])
    if not isinstance(terms, list):
        raise ConfigError(f"{source}: 'terms' must be a list")
    return AugmentedModel(base, terms, source=source)


def load_model(path: str | Path, **kw) -> AugmentedModel:
    """Read a model file (``kfbank msd``'s ``model.json``); ``noise`` as for :func:`model_from_data`."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read model file {p}: {exc.strerror}") from None
    except ValueError as exc:
        raise ConfigError(f"model file {p} is not JSON: {exc}") from None
    return model_from_data(data, str(p), **kw)


def make_engine(model: str | Path | None = None, *, noise: str | None = None):
    """The engine a command runs: the model file ``model`` (``kfbank msd``'s model.json)
    if given, else the reference turbofan; with the sensor noise profile ``noise`` if
    given, else the file's, else ``"test-stand"``."""
    if model:
        return load_model(model, noise=noise)
    return Turbofan() if noise is None else Turbofan(noise=noise)


def noise_profiles(engine) -> dict:
    """Profile name -> the sensor sigmas of the engine's outputs in that profile (of its
    base, for a model file's: the terms do not change the noise), with ``"custom"``, the
    engine's own, when it runs with a stand's own sigmas; ``{"model": ...}`` for a model
    without profiles."""
    base = getattr(engine, "base", engine)
    own = np.sqrt(np.diag(np.atleast_2d(engine.measurement_noise())))
    if getattr(base, "noise", None) is None:
        return {"model": own}
    out = {p: np.sqrt(np.diag(np.atleast_2d(type(base)(noise=p).measurement_noise()))) for p in NOISE_PROFILES}
    if base.noise not in out:
        out[base.noise] = own
    return out


def noise_spec(engine):
    """What to give a model's ``noise`` to make it again: the profile name, or for a
    stand's own noise the table of every channel's sigma; None for a model without."""
    base = getattr(engine, "base", engine)
    noise = getattr(base, "noise", None)
    if noise is None or noise in NOISE_PROFILES:
        return noise
    return {**base.sensor_sigma, **base.input_sigma}
