"""An independent implementation of ENGINE.md for cross-checks: plain Python loops, read
straight from the packaged JSON, sharing no code with kfbank.models or kfbank.sim."""
import json
from importlib import resources

import numpy as np

OUT = ["N1", "N2", "P25", "T25", "Ps3", "T3", "T5", "Fn"]
COL = {"N1": 0, "N2": 1, "P25": 4, "T25": 5, "Ps3": 6, "T3": 7, "T5": 9, "Fn": 12}


class IndependentEngine:
    def __init__(self):
        data = json.loads(resources.files("kfbank").joinpath("data/ttectra_linear_models.json").read_text())
        ms = sorted((m for m in data["models"] if m["alt_ft"] == 0 and m["mach"] == 0
                     and m["dT_amb_degR"] == 0), key=lambda m: m["nf_corrected_pct"])
        self.pct = np.array([m["nf_corrected_pct"] for m in ms])
        self.A = np.array([m["A"] for m in ms])
        self.B = np.array([m["B"] for m in ms])
        self.xt = np.array([m["x_trim"] for m in ms])
        self.ut = np.array([m["u_trim"] for m in ms])
        self.C = np.array([[m["C"][COL[o]] for o in OUT] for m in ms])
        self.D = np.array([[m["D"][COL[o]] for o in OUT] for m in ms])
        self.yt = np.array([[m["y_trim"][COL[o]] for o in OUT] for m in ms])

        self.tabs = (self.A, self.B, self.xt, self.ut, self.C, self.D, self.yt)

    def sched(self, n1):
        s = min(max(100.0 * n1 / 5222.27, 30.05), 100.0)
        i = 0
        while i < len(self.pct) - 2 and s > self.pct[i + 1]:
            i += 1
        w = (s - self.pct[i]) / (self.pct[i + 1] - self.pct[i])
        A, B, xt, ut, C, D, yt = ((1 - w) * t[i] + w * t[i + 1] for t in self.tabs)
        return A, B, xt, float(ut), C, D, yt

    def deriv(self, z, wf):
        A, B, xt, ut, C, D, yt = self.sched(z[0])
        dn = A @ (z[:2] - xt) + B * (wf - ut)
        y = yt + C @ (z[:2] - xt) + D * (wf - ut)
        dT = (np.array([y[3], y[5], y[6]]) - z[2:]) / 0.7
        return np.concatenate([dn, dT])

    def outputs(self, z, wf):
        A, B, xt, ut, C, D, yt = self.sched(z[0])
        y = yt + C @ (z[:2] - xt) + D * (wf - ut)
        y[3], y[5], y[6] = z[2], z[3], z[4]
        return y

    def run(self, wf_series, dt, z0):
        """Open-loop simulation fed the fuel flow series (held over each step)."""
        z = np.array(z0, float)
        ys = []
        n = 3
        h = dt / n
        for wf in wf_series:
            ys.append(self.outputs(z, wf))
            for _ in range(n):
                k1 = self.deriv(z, wf)
                k2 = self.deriv(z + h / 2 * k1, wf)
                k3 = self.deriv(z + h / 2 * k2, wf)
                k4 = self.deriv(z + h * k3, wf)
                z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return np.array(ys)


# ---- an independent test stand: its own throttle, fuel valve, integrator, noise and writer
SIGMA = {"N1": 2.6, "N2": 7.3, "P25": 0.066, "T25": 1.5, "Ps3": 0.62, "T3": 3.0, "T5": 3.1, "Fn": 55.0}


def _health(name):
    data = json.loads(resources.files("kfbank").joinpath("data/health_influence.json").read_text())
    p = next(q for q in data["parameters"] if q["name"] == name)
    return np.array([p["L"]["N1"], p["L"]["N2"]]), np.array([p["M"].get(o, 0.0) for o in OUT])


# ENGINE.md's control-grade profile: fractions of the take-off (the highest power level's) values
CONTROL_GRADE = {"N1": 0.0025, "N2": 0.0025, "P25": 0.005, "Ps3": 0.005, "T25": 0.0075, "T3": 0.0075, "T5": 0.0075}


def sensor_sigma(noise="test-stand"):
    """1-sigma sensor noise of ENGINE.md's profile; control-grade from this engine's own
    take-off trims (the load cell keeps its test-stand value: ENGINE.md names no fraction for it)."""
    if isinstance(noise, dict):  # a stand's own: these channels' sigmas, the others test-stand
        return {**SIGMA, **noise}
    if noise == "test-stand":
        return dict(SIGMA)
    assert noise == "control-grade", noise
    takeoff = IndependentEngine().yt[-1]
    return {o: CONTROL_GRADE[o] * takeoff[OUT.index(o)] if o in CONTROL_GRADE else SIGMA[o] for o in OUT}


def stand_run(T, dt, seed, change=None, effects=(), profile=None, noise="test-stand"):
    """A stand run of T seconds as another implementation of ENGINE.md would make it:
    dwell levels of fuel flow with a small excitation, the fuel valve (lag 0.1 s, rate
    limit 2.25 lbm/s^2) by Euler, the engine by the explicit midpoint rule on 5 substeps,
    process noise after each sample, sensor and flowmeter noise (ENGINE.md's table).
    change: (kind, target, size, t_on), kind "sensor", "flowmeter" or "health" (size in
    the reading's units, lbm/s, or percent).
    effects: what a model could be missing, each a tuple: ("step", spool, size, t_on) and
    ("ramp", spool, slope, t_on) add to d(N1)/dt (spool 0) or d(N2)/dt (spool 1) in rpm/s;
    ("poly", spool, fn) adds fn(N1, N2, Wf) there; ("inertia", spool, factor): that spool's
    rate from ENGINE.md's equations divided by 1 + factor (its time constants 1 + factor
    times as long: a heavier rotor); ("health_ramp", name, percent per s,
    t_on); ("scale", output, factor, t_on) multiplies the reading by 1 + factor;
    ("drift", output, slope, t_on) adds slope * (t - t_on) to the reading (its units per s);
    ("lag", output, tau) gives a temperature sensor the time constant tau (s), any other
    sensor a first-order lag of tau (s) on its reading; ("lag", "Wf", tau): the engine
    burns the fuel the flowmeter reads through a first-order lag of tau (s);
    ("wander", output, phi, ratio) adds coloured noise to the reading: AR(1) with
    coefficient phi, its standard deviation ratio times the sensor's white noise (its own
    random stream: the other effects' noise is as without it).
    profile: the fuel command as breakpoints [(t s, lbm/s), ...], linear between them
    (a slam: two breakpoints 0.05 s apart), instead of random dwell levels.
    noise: ENGINE.md's sensor noise profile, "test-stand" or "control-grade", or a stand's
    own sigmas {output: sigma} (sensor_sigma).
    Returns (Wf measured (K,), y (K, 8))."""
    rng = np.random.default_rng(seed)
    eng = IndependentEngine()
    K = int(round(T / dt))
    levels, t0 = [], 0.0
    while t0 < T:
        levels.append((t0, rng.uniform(0.4, 1.6)))
        t0 += rng.uniform(12.0, 30.0)
    t = np.arange(K) * dt
    if profile is not None:
        cmd = np.interp(t, [a for a, _ in profile], [b for _, b in profile])
    else:
        cmd = np.array([[w for (ta, w) in levels if ta <= tk][-1] for tk in t])
    cmd += 0.02 * np.sin(2 * np.pi * 0.31 * t) + 0.015 * np.sin(2 * np.pi * 1.7 * t)
    kind, target, size, t_on = change if change else (None, None, 0.0, np.inf)
    L, Mh = _health(target) if kind == "health" else (np.zeros(2), np.zeros(8))
    ramp_dirs = {e[1]: _health(e[1]) for e in effects if e[0] == "health_ramp"}
    taus = np.array([0.7, 0.7, 0.7])  # T25, T3, T5 sensors
    out_lags = {}  # output index -> tau: sensors without a lag in ENGINE.md given one
    for e in effects:
        if e[0] == "lag" and e[1] in ("T25", "T3", "T5"):
            taus[["T25", "T3", "T5"].index(e[1])] = e[2]
        elif e[0] == "lag" and e[1] != "Wf":
            out_lags[OUT.index(e[1])] = e[2]
    in_tau = next((e[2] for e in effects if e[0] == "lag" and e[1] == "Wf"), None)
    z = np.array([2400.0, 9500.0, 500.0, 700.0, 1000.0])
    for _ in range(4000):  # settle at the first fuel flow
        z = z + 0.005 * eng.deriv(z, cmd[0])
    valve, n = cmd[0], 5
    burn = valve  # the fuel the engine burns: the valve's, or lagged behind it (in_tau)
    h = dt / n
    us, ys = np.empty(K), np.empty((K, 8))
    sigma = sensor_sigma(noise)
    sig = np.array([sigma[o] for o in OUT])
    for k in range(K):
        dh = size if (kind == "health" and t[k] >= t_on) else 0.0
        extra = np.zeros(2)
        for e in effects:
            if e[0] == "step" and t[k] >= e[3]:
                extra[e[1]] += e[2]
            elif e[0] == "ramp" and t[k] >= e[3]:
                extra[e[1]] += e[2] * (t[k] - e[3])
            elif e[0] == "health_ramp" and t[k] >= e[3]:
                L, Mh = ramp_dirs[e[1]]
                dh = e[2] * (t[k] - e[3])
        polys = [e for e in effects if e[0] == "poly"]
        inertia = [e for e in effects if e[0] == "inertia"]

        def deriv(zz, wf):
            d = eng.deriv(zz, wf)
            for e in inertia:
                d[e[1]] /= 1.0 + e[2]
            # the sensors lag the true temperature with their own time constants
            d[2:] = d[2:] * 0.7 / taus
            if dh:
                d[:2] += L * dh
                d[2:] += np.array([Mh[3], Mh[5], Mh[6]]) * dh / taus
            d[:2] += extra
            for e in polys:
                d[e[1]] += e[2](zz[0], zz[1], wf)
            return d

        y = eng.outputs(z, burn) + Mh * dh
        y[3], y[5], y[6] = z[2], z[3], z[4]
        if k == 0:
            lagged = {j: y[j] for j in out_lags}
        for j in out_lags:
            y[j] = lagged[j]
        if kind == "sensor" and t[k] >= t_on:
            y[OUT.index(target)] += size
        for e in effects:
            if e[0] == "scale" and t[k] >= e[3]:
                y[OUT.index(e[1])] *= 1.0 + e[2]
            elif e[0] == "drift" and t[k] >= e[3]:
                y[OUT.index(e[1])] += e[2] * (t[k] - e[3])
        ys[k] = y + rng.normal(0.0, sig)
        us[k] = valve + rng.normal(0.0, 0.0029) + (size if kind == "flowmeter" and t[k] >= t_on else 0.0)
        for _ in range(n):
            v0, w0 = valve, burn
            valve += h * max(-2.25, min(2.25, (cmd[k] - valve) / 0.1))
            if in_tau:  # the lag of the burned fuel, exact for the valve linear over the substep
                a = np.exp(-h / in_tau)
                c = in_tau * (1.0 - a) / h
                burn = a * burn + (1.0 - c) * valve + (c - a) * v0
            else:
                burn = valve
            k1 = deriv(z, w0)
            y0 = eng.outputs(z, w0) + Mh * dh if out_lags else None
            z = z + h * deriv(z + 0.5 * h * k1, 0.5 * (w0 + burn))
            if out_lags:  # the lagged readings, exact for an output linear over the substep
                y1 = eng.outputs(z, burn) + Mh * dh
                for j, tau in out_lags.items():
                    a = np.exp(-h / tau)
                    c = tau * (1.0 - a) / h
                    lagged[j] = a * lagged[j] + (1.0 - c) * y1[j] + (c - a) * y0[j]
        z[:2] += rng.normal(0.0, [np.sqrt(16.0 * dt), np.sqrt(64.0 * dt)])
    for e in effects:
        if e[0] == "wander":
            phi, ratio = e[2], e[3]
            r = np.random.default_rng([seed, OUT.index(e[1])]).normal(0.0, 1.0, K)
            w = np.empty(K)
            w[0] = r[0] / np.sqrt(1.0 - phi ** 2)  # started stationary
            for k in range(1, K):
                w[k] = phi * w[k - 1] + r[k]
            ys[:, OUT.index(e[1])] += w * ratio * sigma[e[1]] * np.sqrt(1.0 - phi ** 2)
    return us, ys


def write_mcap(path, us, ys, dt, stand="other-stand"):
    """/samples only, written with the mcap library alone (no kfbank code)."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="independent-stand")
        sid = w.register_schema(name="sample", encoding="jsonschema", data=b'{"type": "object"}')
        cid = w.register_channel(topic="/samples", message_encoding="json", schema_id=sid)
        for k in range(len(us)):
            t = round(k * dt, 6)
            msg = {"stand": stand, "seq": k, "t": t, "u": {"Wf": round(float(us[k]), 5)},
                   "y": {o: round(float(ys[k, j]), 4) for j, o in enumerate(OUT)}}
            ns = int(round(t * 1e9))
            w.add_message(cid, log_time=ns, publish_time=ns, data=json.dumps(msg).encode())
        w.finish()
