"""How far is an inversion mesh from a converged model, and what does that do to the fit?

The experiment beam (data_synth's default scene: 100 x 25 x 3 mm, both ends clamped, a
pusher lifts the centre 30 mm, a 0.1 mm film E_a = 1.2e8 Pa under x in [30, 70]) at the
truth's parameters, 45 frames at 15 fps. For each mesh (``NX,NY,NZ``, with ``:gA`` for
cells graded ``A`` along x, ``fem.forward.BeamProblem.grading``, ``:i`` for the hex8i
element, ``BeamProblem.element``, ``:zB`` for a node plane at height B mm) it prints:

* the pins' rms distance (um, over frames, pins and axes) and the force's largest
  difference (N) from the reference mesh;
* the linearised bias of a fit on that mesh to the reference's pins and force:
  ``(J^T W J)^-1 J^T W (y_ref - y_mesh)`` for (E_b, E_a, C_x, W_x, C_z) with the finite-
  difference Jacobian of the first mesh and the weights of a tracked recording: ``tracker``
  (default), the median sigmas ``softscope track`` reported on the six-parameter
  recording, (0.005, 0.027, 0.022) mm along (x, y, z); ``uniform``, 0.0126 mm on every
  coordinate; 0.02 N the load cell. E_a's bias is E_a*W_z's (the film's W_z is fixed).
  It leaves out the frame registration the inversion profiles: a yardstick of the model
  error, not a forecast of a run. E_a*W_z's share is sensitive to the weights: on 100 x 8 x
  3 graded 3 it is -2.2 % here, and -4.6 % in ``benchmarks/membrane_six.py --linearised``
  (each pin weighted by its own tracked sigma, the registration profiled, the truth of a
  rendered recording; -0.6 % there with this script's per-axis weights, in a one-off run:
  not an option of either script). For a forecast of a run use that script, which fits as
  ``softscope invert`` does.

    python benchmarks/mesh_convergence.py [--reference 400,20,8] [--cache DIR]
        [--weights tracker|uniform] [--meshes 100,8,3 100,8,3:g3 100,8,3:g3:i ...]

Solutions are cached in ``--cache`` (the 400 x 20 x 8 reference takes ~30 min CPU).
Last line: ``mesh_convergence: reference=<mesh> weights=<w> default_rms_um=<100,8,3>
graded_rms_um=<100,8,3:g3> hex8i_rms_um=<100,8,3:g3:i> default_bias_Ea_pct=<..>
graded_bias_Ea_pct=<..> hex8i_bias_Ea_pct=<..>``.
"""

from __future__ import annotations

import os as _os
import sys as _sys

_sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

SIGMA_PIN_MM = {"tracker": (0.005, 0.027, 0.022), "uniform": (0.0126,) * 3}
SIGMA_FORCE_N = 0.02
#: Jacobian columns: parameter, log step or linear step
STEPS = (("E_b", "log", 0.01), ("E_a", "log", 0.05), ("C_x", "lin", 0.1),
         ("W_x", "lin", 0.1), ("C_z", "lin", 0.05))


def parse_mesh(text: str) -> tuple[tuple[int, int, int], float, str, tuple[float, ...]]:
    """``NX,NY,NZ`` with optional suffixes ``:gA`` (grading A), ``:i`` (hex8i) and ``:zB``
    (a node plane at height B mm, e.g. just above the film; a cell layer more if no plane
    is near)."""
    cells, *opts = text.split(":")
    grade, element, zb = 0.0, "hex8", ()
    try:
        mesh = tuple(int(v) for v in cells.split(","))
        for o in opts:
            if o == "i":
                element = "hex8i"
            elif o.startswith("g"):
                grade = float(o[1:])
            elif o.startswith("z"):
                zb = zb + (float(o[1:]),)
            else:
                raise ValueError(o)
    except ValueError:
        mesh = ()
    if len(mesh) != 3 or min(mesh) < 1:
        raise SystemExit(f"mesh {text!r}: expected NX,NY,NZ[:gA][:i][:zB]")
    return mesh, grade, element, zb  # type: ignore[return-value]


def model(text: str):
    from data_synth.scenes import scene_from_name
    from data_synth.truth import problem_from_scene
    from fem.forward import ForwardModel

    mesh, grade, element, zb = parse_mesh(text)
    scene = scene_from_name("experiment-beam", {"fps": 15})
    p = problem_from_scene(scene, mesh)
    return ForwardModel(dataclasses.replace(p, grading=grade, element=element,
                                            z_breaks=tuple(p.z_breaks) + zb))


def solve(text: str, cache: Path, params: dict | None = None, tag: str = "") -> np.ndarray:
    f = cache / f"{text.replace(',', 'x').replace(':', '_')}{tag}.npz"
    if f.exists():
        return np.load(f)["y"]
    t0 = time.process_time()
    out = model(text).predict(params or {})
    y = np.concatenate([np.asarray(out["pins"]).ravel(), np.asarray(out["force"])])
    np.savez(f, y=y)
    print(f"  solved {text}{tag}: {time.process_time() - t0:.1f} s CPU", flush=True)
    return y


def jacobian(text: str, cache: Path) -> np.ndarray:
    fm = model(text)
    base = fm.parameters({})
    y0 = solve(text, cache)
    cols = []
    for name, kind, h in STEPS:
        v = base[name] * np.exp(h) if kind == "log" else base[name] + h
        cols.append((solve(text, cache, {name: v}, f"_d{name}") - y0) / h)
    return np.stack(cols, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", default="400,20,8")
    ap.add_argument("--cache", default="mesh_convergence_cache")
    ap.add_argument("--weights", choices=tuple(SIGMA_PIN_MM), default="tracker")
    ap.add_argument("--meshes", nargs="+", default=[
        "100,8,3", "100,8,3:g3", "100,8,3:g3:i", "100,8,3:i", "200,8,3", "100,16,6:g3",
        "100,16,6:g3:i", "200,16,6"])
    a = ap.parse_args()
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    from fem.linsolve import set_threads

    set_threads(1)
    ref = solve(a.reference, cache)
    J = jacobian(a.meshes[0], cache)
    n_pins = ref.size - 45
    sig = np.asarray(SIGMA_PIN_MM[a.weights])
    w = np.r_[np.tile(1 / sig, n_pins // 3), np.full(ref.size - n_pins, 1 / SIGMA_FORCE_N)]
    print(f"reference {a.reference}; Jacobian on {a.meshes[0]}; weights ({a.weights}) "
          f"{tuple(sig.tolist())} mm, {SIGMA_FORCE_N} N")
    rows = {}
    for text in a.meshes:
        r = ref - solve(text, cache)
        d, *_ = np.linalg.lstsq(J * w[:, None], r * w, rcond=None)
        rms = 1e3 * np.sqrt(np.mean(r[:n_pins] ** 2))
        fmax = np.abs(r[n_pins:]).max()
        rows[text] = (rms, 100 * d[1])
        bias = " ".join(f"{n} {100 * v:+.2f} %" if k == "log" else f"{n} {v:+.3f} mm"
                        for (n, k, _), v in zip(STEPS, d))
        print(f"  {text:>12}: pins {rms:5.1f} um rms, force {fmax:.3f} N | bias {bias}")
    dflt, grad, im = (rows.get(k, (np.nan,) * 2) for k in ("100,8,3", "100,8,3:g3",
                                                           "100,8,3:g3:i"))
    print(f"mesh_convergence: reference={a.reference} weights={a.weights} "
          f"default_rms_um={dflt[0]:.1f} graded_rms_um={grad[0]:.1f} "
          f"hex8i_rms_um={im[0]:.1f} default_bias_Ea_pct={dflt[1]:+.1f} "
          f"graded_bias_Ea_pct={grad[1]:+.1f} hex8i_bias_Ea_pct={im[1]:+.1f}")


if __name__ == "__main__":
    main()
