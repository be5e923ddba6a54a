"""Thin stiff film: the embedded membrane against a layer of hex8 cells (mesh convergence).

Two problems:

1. A film-coated cantilever (60 x 2 x 3 mm, 0.1 mm film 300 x stiffer on its bottom, a
   small tip load) against composite beam theory (transformed section plus Timoshenko
   shear), on 20 ... 160 cells along x.
2. The experiment beam (data_synth's default scene: 100 x 25 x 3 mm, both ends clamped,
   30 mm lift by a pusher, film E_a = 1.2e8 Pa 0.1 mm thick under x in [30, 70]) at the
   truth's parameters, 45 frames: the pins' rms distance (mm, over frames and pins) of
   each mesh from the finest membrane mesh.

    python benchmarks/membrane.py [--quick]     # --quick: up to 400 cells along x

Last line: ``membrane: cantilever_err_membrane_pct=<at 0.75 mm cells>
cantilever_err_layer_pct=<same> beam_rms_mm_membrane_100=<d> beam_rms_mm_layer_100=<d>``.
"""

from __future__ import annotations

import os as _os
import sys as _sys

_sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def beam_pins(kind: str, mesh: tuple[int, int, int]) -> tuple[np.ndarray, float]:
    from data_synth.scenes import experiment_beam
    from data_synth.truth import problem_from_scene
    from fem.forward import ForwardModel

    prob = problem_from_scene(experiment_beam(), mesh=mesh, levels=16)
    if kind == "layer":  # the film as its own 0.1 mm layer of cells, Voigt-mixed
        prob = dataclasses.replace(prob, inclusion="box", z_breaks=(0.1,), blend="voigt")
    t0 = time.process_time()
    pins = ForwardModel(prob)({})["pins"]
    return np.asarray(pins), time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="beam meshes up to 400 cells in x")
    a = ap.parse_args()
    from fem.membrane import film_cantilever_theory, film_cantilever_tip

    th = film_cantilever_theory()
    err = {}
    print(f"cantilever: composite beam theory tip deflection {th:.5f} mm")
    for kind in ("membrane", "layer"):
        for nx in (20, 40, 80, 160):
            e = 100 * (film_cantilever_tip(kind, nx) / th - 1)
            err[kind, nx] = e
            print(f"  {kind:8s} {nx:4d} cells ({60 / nx:.3g} mm): {e:+.2f} % from theory")
    nxs = (100, 200, 400) if a.quick else (100, 200, 400, 800)
    ref_n = nxs[-1]
    ref, _ = beam_pins("membrane", (ref_n, 10, 4))
    rms = {}
    print(f"experiment beam: pins' rms distance from the membrane model on {ref_n} x 10 x 4")
    for kind in ("membrane", "layer"):
        for nx in nxs:
            if kind == "membrane" and nx == ref_n:
                continue
            p, cpu = beam_pins(kind, (nx, 10, 4))
            rms[kind, nx] = float(np.sqrt(((p - ref) ** 2).sum(-1).mean()))
            print(f"  {kind:8s} {nx:4d} x 10 x 4: rms {rms[kind, nx]:.4f} mm "
                  f"(max {np.sqrt(((p - ref) ** 2).sum(-1)).max():.4f}), {cpu:.1f} s CPU",
                  flush=True)
    print(f"membrane: cantilever_err_membrane_pct={err['membrane', 80]:+.2f} "
          f"cantilever_err_layer_pct={err['layer', 80]:+.2f} "
          f"beam_rms_mm_membrane_100={rms['membrane', 100]:.4f} "
          f"beam_rms_mm_layer_100={rms['layer', 100]:.4f}")


if __name__ == "__main__":
    main()
