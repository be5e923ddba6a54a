"""Analytic test problems with the identifiability traits of the paper-beam inversion.

:class:`BeamLike` is a cheap stand-in for the FE forward model: a cantilever (length
``L`` mm, clamped at x = 0) bent by prescribed tip displacements, with a stiff box
``[C - W, C + W]`` (modulus ``E_a``) in a base material (``E_b``). Its predictions are
pin positions ``(frames, pins, 3)`` in mm and, optionally, the reaction force
``(frames,)`` in N (frames: the tip displacements, then the same at mid-span). Like
the real experiment:

* the pin trajectories depend on ``E_a / E_b`` only (displacement control), the force is
  proportional to ``E_b``: without the force ``E_b`` is not identifiable;
* once the box reaches the free end (``C + W >= L``) only its inner edge ``C - W`` matters:
  ``C - W`` is identifiable, ``W`` is not;
* a nearly rigid box (``E_a >> E_b``) only bounds ``E_a`` from below.

Box membership enters through per-cell volume fractions (the overlap of the box with each
of ``n_cells`` cells), so the predictions vary continuously with ``C`` and ``W``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .observations import ObservationBlock, Observations
from .space import Real, Space

__all__ = ["BeamLike", "Rosenbrock", "Branin", "beam_space"]


def beam_space() -> Space:
    """E_b, E_a in 1e2-1e10 Pa (log), C in [0, 50] mm, W in [0, 25] mm."""
    return Space([Real("E_b", 1e2, 1e10, log=True, unit="Pa"),
                  Real("E_a", 1e2, 1e10, log=True, unit="Pa"),
                  Real("C", 0.0, 50.0, unit="mm"),
                  Real("W", 0.0, 25.0, unit="mm")])


class BeamLike:
    """Cantilever with a stiff box; see the module docstring.

    Parameters
    ----------
    length : float
        Beam length ``L`` in mm.
    width, height : float
        Cross-section in mm (second moment ``I = width height^3 / 12``).
    tip_displacements : sequence of float
        Prescribed displacement of each frame in mm (applied at the tip, then at mid-span).
    n_pins : int
        Pins per row; two rows (top and bottom edge of the side face), evenly spaced in x.
    with_force : bool
        Also predict the reaction force per frame (N).
    n_cells : int
        Cells of the volume-fraction discretisation.
    """

    def __init__(self, length: float = 50.0, width: float = 10.0, height: float = 5.0,
                 tip_displacements=(2.0, 4.0, 6.0, 8.0, 10.0), n_pins: int = 12,
                 with_force: bool = True, n_cells: int = 333):
        self.length = float(length)
        self.I = width * height**3 / 12.0
        self.height = float(height)
        self.tips = np.asarray(tip_displacements, dtype=float)
        self.x_pins = np.linspace(self.length / n_pins, self.length, n_pins)
        self.with_force = with_force
        self.n_cells = int(n_cells)
        self.nodes = np.linspace(0.0, self.length, self.n_cells + 1)

    # ---------------------------------------------------------------- model
    def volume_fraction(self, C: float, W: float) -> np.ndarray:
        """Fraction of each cell inside ``[C - W, C + W]`` ``(n_cells,)``."""
        a, b = self.nodes[:-1], self.nodes[1:]
        lo, hi = C - W, C + W
        return np.clip(np.minimum(b, hi) - np.maximum(a, lo), 0.0, None) / (b - a)

    def _unit_load(self, params: Mapping[str, float], x_load: float):
        """Rotation and deflection at the nodes under a unit load at ``x_load`` (mm/N)."""
        Eb = float(params["E_b"]) * 1e-6  # Pa -> N/mm^2
        Ea = float(params["E_a"]) * 1e-6
        phi = self.volume_fraction(float(params["C"]), float(params["W"]))
        compliance = phi / Ea + (1.0 - phi) / Eb  # 1/E per cell (Reuss: exact for bending)
        a, b = self.nodes[:-1], self.nodes[1:]
        h = b - a
        c = compliance / self.I
        # moment (x_load - u) on [0, x_load], zero beyond; x_load is a node, so each cell's
        # curvature is c (x_load - u) or 0 and is integrated exactly twice
        on = (b <= x_load + 1e-9).astype(float)
        X = x_load
        dtheta = on * c * (X * h - 0.5 * (b**2 - a**2))
        theta = np.concatenate([[0.0], np.cumsum(dtheta)])
        dw = theta[:-1] * h + on * c * (0.5 * X * h**2 - 0.5 * ((b**3 - a**3) / 3 - a**2 * h))
        w = np.concatenate([[0.0], np.cumsum(dw)])
        return theta, w

    def predict(self, params: Mapping[str, float]) -> dict[str, np.ndarray]:
        """Predictions as blocks: ``pins`` ``(frames, pins, 3)`` mm, ``force`` ``(frames,)`` N.

        Frames are the tip displacements (load at x = L) followed by the same displacements
        prescribed at mid-span (load at x = L/2): two moment distributions weigh the
        stiffness along the beam differently.
        """
        L = self.length
        nf = len(self.tips)
        pins = np.zeros((2 * nf, 2 * len(self.x_pins), 3))
        force = np.zeros(2 * nf)
        for case, x_load in enumerate((L, self.nodes[self.n_cells // 2])):
            theta, w = self._unit_load(params, x_load)
            w_load = np.interp(x_load, self.nodes, w)
            # arc-length shortening from the rotations (the geometric nonlinearity)
            sq = np.concatenate([[0.0], np.cumsum(0.5 * (theta[1:] ** 2 + theta[:-1] ** 2)
                                                   * np.diff(self.nodes))])
            th_p = np.interp(self.x_pins, self.nodes, theta)
            w_p = np.interp(self.x_pins, self.nodes, w)
            sq_p = np.interp(self.x_pins, self.nodes, sq)
            for k, d in enumerate(self.tips):
                f = case * nf + k
                s = d / w_load  # load giving the prescribed displacement
                force[f] = s * (1.0 + 0.5 * (d / L) ** 2)  # mild stiffening, still ~ E_b
                # pins in two rows on the side face (z0 = +-h/2): they follow the section
                # rotation, so the rows also measure the slope
                for row, z0 in enumerate((0.5 * self.height, -0.5 * self.height)):
                    sl = slice(row * len(self.x_pins), (row + 1) * len(self.x_pins))
                    pins[f, sl, 0] = self.x_pins - 0.5 * s**2 * sq_p - z0 * np.sin(s * th_p)
                    pins[f, sl, 2] = s * w_p + z0 * np.cos(s * th_p)
        out = {"pins": pins}
        if self.with_force:
            out["force"] = force
        return out

    def __call__(self, params: Mapping[str, float]) -> np.ndarray:
        """Flattened predictions (pins then force), the forward-model protocol."""
        p = self.predict(params)
        return np.concatenate([v.ravel() for v in p.values()])

    def observations(self, truth: Mapping[str, float], sigma_pins: float = 0.01,
                     sigma_force: float = 1e-4, noise: bool = False,
                     rng: np.random.Generator | None = None) -> Observations:
        """Observations of ``truth`` (optionally with Gaussian noise of the given sigmas)."""
        p = self.predict(truth)
        rng = rng or np.random.default_rng(0)
        blocks = []
        for name, sig in (("pins", sigma_pins), ("force", sigma_force)):
            if name not in p:
                continue
            y = p[name] + (sig * rng.standard_normal(p[name].shape) if noise else 0.0)
            blocks.append(ObservationBlock(name, y, sig))
        return Observations(blocks)


class Rosenbrock:
    """Rosenbrock as residuals: ``m = [10 (x2 - x1^2), 1 - x1]`` against ``y = 0``, sigma 1.

    The chi-square is ``100 (x2 - x1^2)^2 + (1 - x1)^2``, minimum 0 at (1, 1).
    """

    space = Space([Real("x1", -2.0, 2.0), Real("x2", -1.0, 3.0)])

    def __call__(self, params: Mapping[str, float]) -> np.ndarray:
        x1, x2 = float(params["x1"]), float(params["x2"])
        return np.array([10.0 * (x2 - x1**2), 1.0 - x1])

    @staticmethod
    def observations() -> Observations:
        return Observations.single(np.zeros(2), 1.0, name="residual")


class Branin:
    """Branin-Hoo as one residual ``sqrt(f - f_min + 1e-3)``; f_min = 0.397887 (three minima)."""

    space = Space([Real("x1", -5.0, 10.0), Real("x2", 0.0, 15.0)])
    f_min = 0.397887357729739

    @staticmethod
    def f(x1: float, x2: float) -> float:
        a, b, c, r, s, t = 1.0, 5.1 / (4 * np.pi**2), 5 / np.pi, 6.0, 10.0, 1 / (8 * np.pi)
        return a * (x2 - b * x1**2 + c * x1 - r) ** 2 + s * (1 - t) * np.cos(x1) + s

    def __call__(self, params: Mapping[str, float]) -> np.ndarray:
        v = self.f(float(params["x1"]), float(params["x2"])) - self.f_min + 1e-3
        return np.array([np.sqrt(max(v, 0.0))])

    @staticmethod
    def observations() -> Observations:
        return Observations.single(np.zeros(1), 1.0, name="residual")
