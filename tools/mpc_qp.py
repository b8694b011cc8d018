"""`mpc-qp`: the predictive controller as a constrained QP solved by OSQP every period, the
host-side yardstick for the clamped explicit DMC law (firmware/dmc.py). Host only (floats, a
solver): it lives here, not in firmware/, implements the firmware's `Controller` protocol and is
registered by name in hil/controllers.py. In a HIL run it runs in its own host node,
`python -m tools.mpc_qp --image DIR ...`: the firmware node's shell and estimators with this
controller, so the firmware process itself never loads scipy or osqp. OSQP is the optional
`mpc` extra (`pip install -e '.[mpc]'`), imported only when an MpcQp is built.

Same model, weights, horizons, preview and offset-free output bias as the DMC (tools/gains.py;
the table's float part), but the constraints are exact over the horizon instead of clamping the
first move:
  voltage model: -V_lim <= V_a,k+i <= V_lim (i < Nc) and omega_k+i >= 0 (i = 1..Np);
  current model: -V_lim <= (Ra I_k+i + Ka omega_k+i)/g <= V_lim (the voltage the current needs,
                 quasi-static as the firmware's bound) and omega_k+i >= 0.
P and the constraint matrix are built once (they do not depend on the state); each period only
q and the bounds change (`update`), and OSQP warm-starts from the previous solution.
"""
from __future__ import annotations

import importlib
import sys
from types import ModuleType

import numpy as np
from scipy import sparse

from firmware import node
from firmware.config import MODE_CURRENT, MODE_VOLTAGE, FirmwareConfig
from firmware.fixedpoint import floor_q, from_q, to_q
from hil.errors import InputError


def _osqp() -> ModuleType:
    """OSQP, loaded on first use: only mpc-qp needs it, and it is an optional extra."""
    try:
        return importlib.import_module("osqp")
    except ImportError:
        raise InputError("mpc-qp needs OSQP: pip install -e '.[mpc]'") from None


class MpcQp:
    """One OSQP problem per motor; `update` has the firmware controller interface.

    Sparse (simultaneous) form: the decision vector z = [x_1 .. x_Np, u_0 .. u_Nc-1] with the
    model as equality rows, so the KKT system is banded and a 400-step horizon solves in a few
    milliseconds; the condensed form (U only) would give the same QP with a dense 400 x 400 P."""

    def __init__(self, config: FirmwareConfig, eps: float = 1e-5, max_iter: int = 20000):
        osqp = _osqp()
        doc = config.gain_table
        if doc is None:
            raise InputError("mpc-qp needs a gain table in FirmwareConfig.gain_table (for its model and weights)")
        self.model = doc["model"]
        self.mode = MODE_VOLTAGE if self.model == "voltage" else MODE_CURRENT
        f = doc["float"]
        self.a, self.b, self.e = (np.array(f[k]) for k in ("a", "b", "e"))
        np_, nc = self.np_, self.nc = doc["np"], doc["nc"]
        nx = 2
        self.w = w = 0 if self.model == "voltage" else 1
        q_y = np.array([doc["weights"][o] for o in doc["outputs"]])
        r = doc["weights"]["u"]
        self.bias_filter = doc["bias_filter"]
        self.gear = doc["gear_ratio"]
        self.vlim = config.voltage_limit
        self.vlim_q = floor_q(config.voltage_limit)
        self.ref = np.zeros(2)
        self.ref[w] = config.speed_ref / config.wheel_radius * self.gear
        self.ends = np.asarray(config.terrain_ends_counts, dtype=float)
        self.taus = np.asarray(config.terrain_torque, dtype=float)
        counts_per_m = config.counts_per_meter
        self.step_counts = (config.dmc_preview_speed or config.speed_ref) * config.ts * counts_per_m
        self.q_y, self.r = q_y, r
        nz = nx * np_ + nc
        self.iu = nx * np_                                   # index of u_0 in z
        p_diag = np.concatenate([np.tile(2.0 * q_y, np_), np.full(nc, 2.0 * r)])
        # Equality rows: x_{i+1} - A x_i - B u_min(i, Nc-1) = E d_i (+ A x_0 for i = 0).
        dyn = sparse.lil_matrix((nx * np_, nz))
        for i in range(np_):
            dyn[nx * i:nx * i + nx, nx * i:nx * i + nx] = np.eye(nx)
            if i > 0:
                dyn[nx * i:nx * i + nx, nx * (i - 1):nx * i] = -self.a
            dyn[nx * i:nx * i + nx, self.iu + min(i, nc - 1)] = -self.b.reshape(nx, 1)
        # Move bounds: voltage model u itself; current model the voltage (Ra I_j + Ka omega_j)/g.
        mv = sparse.lil_matrix((nc, nz))
        if self.model == "voltage":
            for j in range(nc):
                mv[j, self.iu + j] = 1.0
        else:
            self.ra_g, self.ka_g = f["ra_g"], f["ka_g"]
            for j in range(nc):
                mv[j, self.iu + j] = self.ra_g
                if j > 0:
                    mv[j, nx * (j - 1) + w] = self.ka_g
        om = sparse.lil_matrix((np_, nz))                    # omega_{k+i} >= 0 (with the bias)
        for i in range(np_):
            om[i, nx * i + w] = 1.0
        a_c = sparse.vstack([dyn, mv, om]).tocsc()
        self.n_dyn, self.n_mv = nx * np_, nc
        self.probs = []
        for _ in range(2):
            prob = osqp.OSQP()
            prob.setup(sparse.diags(p_diag).tocsc(), np.zeros(nz), a_c,
                       -np.ones(a_c.shape[0]), np.ones(a_c.shape[0]),
                       warm_starting=True, polishing=False, verbose=False, eps_abs=eps, eps_rel=eps,
                       max_iter=max_iter)
            self.probs.append(prob)
        self.x = np.zeros((2, nx))
        self.bias = np.zeros((2, nx))
        self.last_status = None
        self.unsolved = 0
        self.last_iter = 0
        self.solve_time_s = 0.0

    def preview(self, distance_counts: int) -> np.ndarray:
        """Road torque at the horizon's positions distance + i*step, i = 0..Np-1 (as the firmware)."""
        pos = distance_counts + self.step_counts * np.arange(self.np_)
        return self.taus[np.searchsorted(self.ends, pos, side="right")]

    def qp_terms(self, x: np.ndarray, bias: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, l, u) of the QP for internal state x, output bias b and previewed torques d:
        the cost's linear term -2 Q (w - b) on every predicted state, the model's right-hand
        sides, the move range and omega + b_w >= 0."""
        nx, w = 2, self.w
        qv = np.concatenate([np.tile(-2.0 * self.q_y * (self.ref - bias), self.np_), np.zeros(self.nc)])
        rhs = (self.e[None, :] * d[:, None]).reshape(-1)
        rhs[:nx] += self.a @ x
        if self.model == "voltage":
            lo_u, hi_u = np.full(self.nc, -self.vlim), np.full(self.nc, self.vlim)
        else:
            shift = np.full(self.nc, self.ka_g * bias[w])
            shift[0] = self.ka_g * (x[w] + bias[w])            # omega_k is known, not a variable
            lo_u, hi_u = -self.vlim - shift, self.vlim - shift
        lo = np.concatenate([rhs, lo_u, np.full(self.np_, -bias[w])])
        hi = np.concatenate([rhs, hi_u, np.full(self.np_, np.inf)])
        return qv, lo, hi

    def solve(self, motor: int, x: np.ndarray, bias: np.ndarray, d: np.ndarray) -> float:
        qv, lo, hi = self.qp_terms(x, bias, d)
        prob = self.probs[motor]
        prob.update(q=qv, l=lo, u=hi)
        res = prob.solve(raise_error=False)
        self.last_status, self.last_iter = res.info.status, res.info.iter
        self.solve_time_s = res.info.run_time
        if res.x is None or not np.all(np.isfinite(res.x)):
            raise RuntimeError(f"OSQP failed: {res.info.status}")
        if res.info.status not in ("solved", "solved inaccurate"):
            self.unsolved += 1     # e.g. the iteration limit: the iterate is used, and counted
        self.z = res.x
        return float(res.x[self.iu])

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int:
        x, b, w = self.x[motor], self.bias[motor], self.w
        omega = from_q(speed_q) * self.gear
        b[w] += self.bias_filter * (omega - x[w] - b[w])
        if w == 0:
            cur = from_q(current_q)      # signed by the firmware core's estimator
            b[1] += self.bias_filter * (cur - x[1] - b[1])
        d = self.preview(distance_counts)
        u = self.solve(motor, x, b, d)
        if self.model == "voltage":     # solver tolerance and Q16 rounding: never beyond the limit
            u_q = max(-self.vlim_q, min(self.vlim_q, to_q(u)))
            u = from_q(u_q)
        else:
            u_q = to_q(u)
        self.x[motor] = self.a @ x + self.b * u + self.e * d[0]
        return u_q


def main(argv: list[str] | None = None) -> int:
    """The host-side node: the firmware node's process with mpc-qp as its controller."""
    return node.main(argv, controllers={"mpc-qp": MpcQp}, prog="python -m tools.mpc_qp")


if __name__ == "__main__":
    sys.exit(main())
