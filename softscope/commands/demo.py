"""``softscope demo``: solve and summarise the paper's beam (built-in data, no files needed).

Until the end-to-end pipeline lands, the demo shows the forward model that everything else
rests on: the paper beam (50 x 25 x 3 mm, 20 x 6 x 4 hex8, left face clamped, right face
lifted 30 mm in 10 levels), homogeneous and with the hidden stiff box (E_a = 1e6 Pa in
x in [30, 50]), the key points at full lift, the lift force, and the identifiability fact
the inversion must respect (scaling every modulus moves nothing, only the force).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

NAME = "demo"
HELP = "solve and summarise the paper beam with and without its hidden stiff box"
EXAMPLES = """
softscope demo
softscope demo --json
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--levels", type=int, default=10, help="lift levels to 30 mm (default 10)")


def main(levels: int = 10) -> dict[str, Any]:
    """Run the demo and return its figures (used by the CLI and the tests)."""
    from fem.forward import ForwardModel, paper_beam_problem

    if levels < 1:
        from softscope.errors import InputError

        raise InputError(f"--levels must be >= 1, got {levels}")
    X = np.array([[10.0, 0, 3], [20.0, 0, 3], [30.0, 0, 3], [40.0, 0, 3]])
    out: dict[str, Any] = {"keypoints_mm": X.tolist(), "cases": {}}
    for name, E_a in (("homogeneous", None), ("stiff box", 1e6)):
        fm = ForwardModel(paper_beam_problem(n_levels=levels, E_a=E_a, keypoints=X))
        t0 = time.perf_counter()
        pred = fm({"E_b": 1e3})
        wall = time.perf_counter() - t0
        scaled = fm({"E_b": 1e4, **({"E_a": 1e7} if E_a else {})})
        out["cases"][name] = {
            "E_b_pa": 1e3, "E_a_pa": E_a, "wall_s": wall,
            "uz_full_lift_mm": (pred["pins"][-1, :, 2] - X[:, 2]).tolist(),
            "lift_force_N": float(pred["force"][-1]),
            "x10_moduli_max_change_mm": float(np.abs(scaled["pins"] - pred["pins"]).max()),
            "x10_moduli_force_ratio": float(scaled["force"][-1] / pred["force"][-1]),
        }
    return out


def run(args: argparse.Namespace, ctx: Any) -> int:
    ctx.info("softscope demo: the paper beam, solved by softscope's FE core ...")
    res = main(args.levels)
    lines = ["paper beam 50 x 25 x 3 mm, 20 x 6 x 4 hex8, incompressible Neo-Hookean, "
             f"right face lifted 30 mm in {args.levels} levels",
             f"{'case':12s} {'uz at x = 10, 20, 30, 40 mm (mm)':>36s} {'force (N)':>11s} "
             f"{'time (s)':>9s}"]
    for name, c in res["cases"].items():
        uz = " ".join(f"{v:8.3f}" for v in c["uz_full_lift_mm"])
        lines.append(f"{name:12s} {uz:>36s} {c['lift_force_N']:11.4g} {c['wall_s']:9.3f}")
    c = res["cases"]["stiff box"]
    lines.append(f"moduli x10: displacements change by {c['x10_moduli_max_change_mm']:.1e} mm, "
                 f"the force by x{c['x10_moduli_force_ratio']:.3f}: under displacement "
                 "control only E_a/E_b is visible; a load cell (or gravity) fixes E_b.")
    ctx.emit(res, "\n".join(lines))
    return 0
