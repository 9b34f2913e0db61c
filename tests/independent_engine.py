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
