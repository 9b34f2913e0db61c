"""A linear time-invariant model behind the protocol: ``xdot = A x + B u``,
``y = C x + D u`` (continuous) or the same as a discrete model with ``discrete=True``
(``x+ = A x + B u``). Hypotheses shift it additively: ``state_offset`` adds to a state
equation, ``sensor_bias`` to a measured output, ``input_bias`` to the measured input.

Used for the synthetic benchmark bank, for reference tests against filterpy, and as the
simplest model a user can bring.
"""
from __future__ import annotations

import hashlib

import numpy as np
from numba import njit

from .._errors import HypothesisError, ModelError
from ._discretize import zoh
from ._hypotheses import Hypothesis
from ._protocol import Channel, check_shape, dynamics_classes

__all__ = ["LinearModel"]


@njit(inline="always")
def _affine_into(x, u, p, A, B, G, nu, n, off, out):
    """out[m] = A x[m] + B (u[m] - p[m, :nu]) + G p[m, off:off + G.shape[1]]: the one
    implementation of the linear model's state and output maps (G maps the additive
    parameter block starting at ``off``)."""
    M = x.shape[0]
    r = A.shape[0]
    for m in range(M):
        for i in range(r):
            acc = 0.0
            for j in range(n):
                acc += A[i, j] * x[m, j]
            for j in range(nu):
                acc += B[i, j] * (u[m, j] - p[m, j])
            for j in range(G.shape[1]):
                acc += G[i, j] * p[m, off + j]
            out[m, i] = acc


@njit(cache=True)
def _affine_rows(x, u, p, A, B, G, nu, n, off):
    out = np.empty((x.shape[0], A.shape[0]))
    _affine_into(x, u, p, A, B, G, nu, n, off, out)
    return out


# ---- the model's kernels for the fused pipeline loop (see models._compiled) ----------
@njit(inline="always")
def predict_tb(x, u, p, dt, tb, out):
    _affine_into(x, u, p, tb.Ad, tb.Bd, tb.Gd, tb.nu, tb.n, tb.nu, out)


@njit(inline="always")
def h_pre_tb(x, u, p, tb, out):
    """The output map before the output biases: C x + D (u - input biases), summed as
    ``_affine_into`` sums (reads the parameters the prediction reads, no others)."""
    C, D, nu, n = tb.C, tb.D, tb.nu, tb.n
    for m in range(x.shape[0]):
        for i in range(C.shape[0]):
            acc = 0.0
            for j in range(n):
                acc += C[i, j] * x[m, j]
            for j in range(nu):
                acc += D[i, j] * (u[m, j] - p[m, j])
            out[m, i] = acc


@njit(inline="always")
def h_post_tb(pre, p, tb, out):
    """out = ``h_pre_tb``'s sums continued over the output biases: the bits of
    ``_affine_into``'s output map."""
    G, off = tb.Gy, tb.nu + tb.n
    for m in range(pre.shape[0]):
        for i in range(G.shape[0]):
            acc = pre[m, i]
            for j in range(G.shape[1]):
                acc += G[i, j] * p[m, off + j]
            out[m, i] = acc


class LinearModel:
    scheduled = False  # one operating point: the bank keeps one band

    def __init__(self, A, B, C, D=None, *, Q, R, discrete: bool = False, name: str = "linear",
                 states=None, inputs=None, outputs=None, input_noise=None) -> None:
        A = np.asarray(A, float); B = np.asarray(B, float); C = np.asarray(C, float)
        n, nu, m = A.shape[0], B.shape[1], C.shape[0]
        if A.shape != (n, n) or B.shape != (n, nu) or C.shape != (m, n):
            raise ModelError(f"linear model: A {A.shape}, B {B.shape}, C {C.shape} do not fit together")
        D = np.zeros((m, nu)) if D is None else np.asarray(D, float)
        self.A, self.B, self.C, self.D = A, B, C, D
        self.Q = check_shape("Q", Q, (n, n))
        self.R = check_shape("R", R, (m, m))
        self.Ru = np.zeros((nu, nu)) if input_noise is None else check_shape("input_noise", input_noise, (nu, nu))
        self.discrete = discrete
        self.name = name
        self.states = tuple(Channel(s, "") for s in (states or [f"x{i}" for i in range(n)]))
        self.inputs = tuple(Channel(s, "") for s in (inputs or [f"u{i}" for i in range(nu)]))
        self.outputs = tuple(Channel(s, "") for s in (outputs or [f"y{i}" for i in range(m)]))
        self.param_names = (tuple(f"u_bias_{c.name}" for c in self.inputs)
                            + tuple(f"dx_{c.name}" for c in self.states)
                            + tuple(f"bias_{c.name}" for c in self.outputs))
        self._n, self._nu, self._m = n, nu, m
        self._eye_n, self._eye_m = np.eye(n), np.eye(m)
        self._op: dict[int, np.ndarray] = {}
        self._pred: dict[float, tuple] = {}
        self._zoh: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def f(self, x, u, p):
        if self.discrete:
            raise ModelError(f"{self.name} is a discrete model: use predict()")
        return _affine_rows(x, u, p, self.A, self.B, self._eye_n, self._nu, self._n, self._nu)

    def compiled(self, dt: float):
        """The tables of the compiled kernels (``models._compiled``) at sample time dt."""
        from ._compiled import LinearTables

        self.predict(np.zeros((1, self._n)), np.zeros((1, self._nu)), np.zeros((1, len(self.param_names))), dt)
        Ad, Bd, Gd = self._pred[dt]
        c = np.ascontiguousarray
        return LinearTables(c(Ad), c(Bd), c(Gd), c(self.C), c(self.D), c(self._eye_m), self._nu, self._n)

    def h(self, x, u, p):
        return _affine_rows(x, u, p, self.C, self.D, self._eye_m, self._nu, self._n, self._nu + self._n)

    def jacobians(self, x, u, p):
        M = x.shape[0]
        return tuple(np.broadcast_to(a, (M,) + a.shape).copy() for a in (self.A, self.B, self.C, self.D))

    def transition_jacobians(self, x, u, p, dt: float):
        Ad, Bd = self.discrete_matrices(dt)
        M = x.shape[0]
        return np.broadcast_to(Ad, (M,) + Ad.shape).copy(), np.broadcast_to(Bd, (M,) + Bd.shape).copy()

    def discrete_matrices(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if self.discrete:
            return self.A, self.B
        if dt not in self._zoh:
            self._zoh[dt] = zoh(self.A, self.B, dt)
        return self._zoh[dt]

    def predict(self, x, u, p, dt):
        mats = self._pred.get(dt)
        if mats is None:
            Ad, Bd = self.discrete_matrices(dt)
            # the state offset dx is a constant input: through the same ZOH as B
            Gd = self._eye_n if self.discrete else self.discrete_matrices_offset(dt)[1]
            mats = self._pred[dt] = (Ad, Bd, Gd)
        return _affine_rows(x, u, p, *mats, self._nu, self._n, self._nu)

    def discrete_matrices_offset(self, dt: float):
        key = ("offset", dt)
        if key not in self._zoh:
            self._zoh[key] = zoh(self.A, np.eye(self._n), dt)
        return self._zoh[key]

    def process_noise(self, dt: float) -> np.ndarray:
        """Q is the covariance of the per-step random state change."""
        return self.Q

    def measurement_noise(self) -> np.ndarray:
        return self.R

    def input_noise(self) -> np.ndarray:
        return self.Ru

    def operating_point(self, x, u=None):
        """No schedule: one band. (A cached array; callers do not write to it.)"""
        M = np.asarray(x).shape[0]
        op = self._op.get(M)
        if op is None:
            op = self._op[M] = np.zeros(M)
        return op

    def schedule_point(self, sigma: float):
        return np.zeros(self._n), np.zeros(self._nu)

    def initial_state(self, u, y):
        return np.zeros(self._n)

    def equilibrium(self, u0: float) -> np.ndarray:
        u = np.full(self._nu, u0)
        if self.discrete:
            return np.linalg.solve(np.eye(self._n) - self.A, self.B @ u)
        return -np.linalg.solve(self.A, self.B @ u)

    def parameters(self, hyp: Hypothesis) -> np.ndarray:
        p = np.zeros(len(self.param_names))
        names = {"input_bias": [c.name for c in self.inputs], "state_offset": [c.name for c in self.states],
                 "sensor_bias": [c.name for c in self.outputs]}
        if hyp.kind == "nominal":
            return p
        if hyp.kind not in names:
            raise HypothesisError(f"hypothesis {hyp.name!r}: kind {hyp.kind!r} not supported by {self.name}")
        if hyp.target not in names[hyp.kind]:
            raise HypothesisError(f"hypothesis {hyp.name!r}: unknown target {hyp.target!r}")
        off = {"input_bias": 0, "state_offset": self._nu, "sensor_bias": self._nu + self._n}[hyp.kind]
        p[off + names[hyp.kind].index(hyp.target)] = hyp.size
        return p

    def dynamics_classes(self, p: np.ndarray) -> np.ndarray:
        """Rows whose prediction is the same (see ``_protocol``): input biases and state
        offsets enter it, output biases do not."""
        return dynamics_classes(p, slice(0, self._nu + self._n))

    def digest(self) -> str:
        h = hashlib.sha256()
        for a in (self.A, self.B, self.C, self.D, self.Q, self.R):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]
