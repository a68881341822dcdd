"""The team's derived geometry (docs/model.md D3, docs/model.md, "Regional constraints"), as
:mod:`mmpt_jax.planner.system` derives it, and the DVB's and the payload's
rotations."""

from __future__ import annotations

import math

import numpy as np


def rot2(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s], [s, c]])


def payload_R(psi, phi):
    """Yaw psi about z, then roll phi about the payload's local x."""
    c, s, cr, sr = math.cos(psi), math.sin(psi), math.cos(phi), math.sin(phi)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Rx


class Geometry:
    """The team's derived geometry (docs/model.md D3, docs/model.md, "Regional constraints")."""

    def __init__(self, p: dict, K_env: int, K_slots: int):
        L, W, T = p["payload_length"], p["payload_width"], p["payload_thickness"]
        self.L, self.W, self.T = L, W, T
        self.K = K_env
        # Layout: 2 rows × ceil(K/2) columns unless one row gives a larger
        # smallest cell side (ties: two rows).
        cols2 = math.ceil(K_env / 2)
        side2, side1 = min(L / cols2, W / 2), min(L / K_env, W)
        self.one_row = side1 > side2
        self.n_rows = 1 if self.one_row else 2
        self.n_cols = K_env if self.one_row else cols2
        self.col = np.zeros(K_slots)
        self.row = np.zeros(K_slots)
        self.outboard = np.zeros(K_slots)
        for k in range(K_slots):
            if self.one_row:
                self.col[k], self.row[k] = k, 0
                self.outboard[k] = 1.0 if k % 2 == 0 else -1.0
            else:
                self.col[k], self.row[k] = k // 2, k % 2
                self.outboard[k] = 1.0 if k % 2 == 0 else -1.0  # row 0 (+y) outwards +y
        self.vertices = np.array(
            [
                [sx * L / 2, sy * W / 2, sz * T / 2]
                for sx in (-1, 1)
                for sy in (-1, 1)
                for sz in (-1, 1)
            ]
        )
        # Grasp points: underside, above the cell centre at full width.
        self.grasp = np.zeros((K_slots, 3))
        for k in range(K_slots):
            self.grasp[k, :2] = self.cell_centre(k, W)
            self.grasp[k, 2] = -T / 2
        w_roll = 2.0 * self.half_extent(p["phi_max"])
        w_cells = self.n_rows * 2.0 * (p["base_radius"] + p["cell_margin"])
        self.l_B, self.w_max = L, W
        self.w_min = min(max(w_roll, w_cells), W)
        self.r_min = 0.5 * math.hypot(L, self.w_min)
        self.r_max = 0.5 * math.hypot(L, W)
        self.d_des = self.r_max + p["target_radius"] + p["delta"] + p["d_des_margin"]

    def cell_centre(self, k, w):
        cx = -0.5 * self.L + (self.col[k] + 0.5) * self.L / self.n_cols
        cy = (0.5 - self.row[k]) * 0.5 * w if self.n_rows == 2 else 0.0
        return np.array([cx, cy])

    def lateral(self, phi):
        """Projected lateral coordinate of every vertex, v_y cos phi − v_z sin phi."""
        return self.vertices[:, 1] * math.cos(phi) - self.vertices[:, 2] * math.sin(phi)

    def half_extent(self, phi):
        return float(np.max(np.abs(self.lateral(phi))))
