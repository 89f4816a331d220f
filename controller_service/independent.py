"""Independent (non-ensemble) control: the classical baseline the paper compares against.

Each step, bounded least squares for the voltages whose predicted velocities move every wire
straight to its target (dead-beat, v_i = (target_i - p_i) / dt, as far as the bounds allow), using
the observed headings. Without the AC rotation as a resource this can steer at most rows*cols/2
wires independently (3 on a 2 x 3 array); it is cheap, closed loop and a useful yardstick.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import lsq_linear

from controller_service.base import Command, Controller, Diagnostics, Observation
from controller_service.nominal import NominalModel


class IndependentController(Controller):
    name = "independent"

    def reset(self, scenario) -> None:
        self.model = NominalModel(scenario)
        self.regularisation = float(scenario.controller.get("r_voltage", 1e-6)) if scenario.controller.get(
            "name") == self.name else 1e-6  # fmt: skip

    def step(self, observation: Observation) -> Command:
        t0 = time.perf_counter()
        m = self.model
        pos = observation.positions
        a = m.velocity_gains(pos, observation.theta_rad).reshape(-1, m.n_electrodes)  # rows vx_1, vy_1, ...
        v_des = ((m.targets - pos) / m.dt).ravel()
        # scale rows to um/s and voltages to u_bound so the problem is well conditioned
        scale = m.u_bound
        lam = np.sqrt(self.regularisation) * 1e-6 * scale
        a_aug = np.vstack([a * scale * 1e6, lam * np.eye(m.n_electrodes)])
        b_aug = np.concatenate([v_des * 1e6, np.zeros(m.n_electrodes)])
        res = lsq_linear(a_aug, b_aug, bounds=(-1.0, 1.0), method="bvls")
        u = np.clip(res.x * scale, -m.u_bound, m.u_bound)
        cost = float(np.sum((a @ u - v_des) ** 2) * 1e12)
        return Command(u, 1.0, Diagnostics(time.perf_counter() - t0, cost, "ok" if res.success else res.message))
