"""A small but complete softscope run directory, built from a rendered FE-truth recording.

Used by the rerun-recording and report tests. Every stage runs for real on cheap settings:
``data_synth`` renders the experiment beam (FE truth on a 50 x 6 x 3 mesh, gravity
concealed, 15 frames at 960 x 600, 5 calibration views), then calibrate, track, invert
(a 20 x 3 x 2 mesh: never the truth's), diagnose (three candidates), the fit and the FE
surface; ``run.json`` and ``result.json`` follow the pipeline's contract (docs/viewing.md).

:func:`run_dir` builds it once per test session (a module-level cache, so that both test
files share one build) and returns the path; tests copy it before removing stages.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

_CACHE: dict[str, Path] = {}

#: the scene of the fixture: cheap, all pins tracked in every frame
OVERRIDES = {"fps": 5, "load.amplitude_mm": 12.0, "board.n_views": 5,
             "cameras.width_px": 960, "cameras.height_px": 600, "cameras.focal_px": 1050.0,
             "truth_mesh": [50, 6, 3]}
INV_MESH = (20, 3, 2)
LEVELS = 8
SURFACE_FRAMES = 5


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def build(out: Path) -> Path:
    """Render the recording into ``out/data`` and run every stage into ``out/run``."""
    from data_synth.dataset import write_dataset
    from data_synth.render import RenderSettings
    from data_synth.scenes import scene_from_name
    from fem.forward import ForwardModel
    from inversion import ObservationBlock, Observations
    from inversion.diagnose import diagnose, library
    from softscope.commands.calibrate import calibrate_files
    from softscope.commands.invert import invert, read_trajectories
    from softscope.experiment import load_experiment
    from tracking.pipeline import track_files

    out = Path(out)
    data, run = out / "data", out / "run"
    stages: dict[str, dict] = {}

    def stage(name: str, t0: float) -> None:
        stages[name] = {"key": f"fixture-{name}", "wall_s": time.time() - t0, "status": "done"}

    scene = scene_from_name("experiment-beam", OVERRIDES, {"gravity": 1.0})
    if not (data / "truth.json").exists():   # (a hand build may reuse its rendering)
        write_dataset(scene, data, seed=0, settings=RenderSettings(supersample=2), mp4=False,
                      calib_options={"supersample": 2})
    exp_path = data / "experiment.toml"
    left, right = data / "left.avi", data / "right.avi"

    t0 = time.time()
    calibrate_files(data / "calib" / "left", data / "calib" / "right",
                    data / "calib" / "board.json", run / "calibrate" / "calib.json")
    stage("calibrate", t0)

    t0 = time.time()
    res = track_files(left, right, run / "calibrate" / "calib.json", exp_path)
    res.write(run / "track")
    stage("track", t0)

    t0 = time.time()
    inv = invert(exp_path, run / "track" / "trajectories.csv", run / "invert", workers=1,
                 budget=10, batch=5, mesh=INV_MESH, levels=LEVELS)
    stage("invert", t0)

    # diagnosis on the inversion's model, three candidates of the library
    t0 = time.time()
    exp = load_experiment(exp_path)
    y, s = read_trajectories(run / "track" / "trajectories.csv", exp)
    obs = Observations([ObservationBlock("pins", y, np.where(np.isnan(y), 1.0, s))])
    model = ForwardModel(exp.to_problem(mesh=INV_MESH, levels=LEVELS))
    space = exp.space()
    fit = {k: v["value"] for k, v in inv["parameters"].items()}
    cands = [c for c in library() if c.name in ("gravity", "clamp_slip", "actuator_error")]
    lift = np.interp(exp.frame_times, *_lift_table(exp))
    d = diagnose(model, obs, space, fit, candidates=cands, lift=lift, refit_top=1,
                 max_effects=1)
    doc = d.to_dict()
    doc["summary"] = d.summary()
    (run / "diagnose").mkdir(parents=True, exist_ok=True)
    (run / "diagnose" / "diagnosis.json").write_text(json.dumps(doc, indent=2, default=_default))
    stage("diagnose", t0)

    # the fit and the FE surface, before and after the diagnosis
    t0 = time.time()
    base = model.predict(d.params_before, full_field=True)
    final = model.predict(d.params_after, full_field=True)
    sim_b, sim_f = base["pins"], final["pins"]
    (run / "fit").mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        run / "fit" / "fit.npz", times_s=np.asarray(exp.frame_times, float), lift_mm=lift,
        pin_names=np.array(exp.pins.pin_names), observed=y, sigma=s, simulated_base=sim_b,
        simulated_final=sim_f, residual_before=(y - sim_b) / s, residual_after=(y - sim_f) / s)
    mesh = model.mesh()
    F = len(exp.frame_times)
    idx = np.unique(np.linspace(0, F - 1, SURFACE_FRAMES).round().astype(int))
    tri = mesh.boundary_triangles()
    used = np.unique(tri)
    remap = np.full(len(mesh.points), -1)
    remap[used] = np.arange(len(used))
    P0 = mesh.points[used]
    np.savez_compressed(run / "fit" / "surface.npz", faces=remap[tri], frame_index=idx,
                        vertices_base=P0[None] + base["u"][idx][:, used],
                        vertices_final=P0[None] + final["u"][idx][:, used])
    stage("export", t0)

    run_doc = {"format": "softscope-run/1",
               "inputs": {"experiment": str(exp_path), "left": str(left), "right": str(right),
                          "calib_left": str(data / "calib" / "left"),
                          "calib_right": str(data / "calib" / "right")},
               "options": {"seed": 0, "budget": 10, "mesh": list(INV_MESH), "levels": LEVELS},
               "stages": stages}
    (run / "run.json").write_text(json.dumps(run_doc, indent=2))
    # the pipeline's result.json: final parameters (after the diagnosis), the base fit
    final = {k: dict(inv["parameters"].get(k, {}), value=v) for k, v in d.params_after.items()}
    result = {"format": "softscope-result/1", "parameters": final,
              "base_fit": {"parameters": inv["parameters"],
                           "combinations": inv["combinations"],
                           "reduced_chi2": inv["reduced_chi2"]},
              "diagnosis": doc,
              "provenance": {"softscope": "test", "inputs": run_doc["inputs"],
                             "options": run_doc["options"],
                             "input_sha256": {"experiment": _sha(exp_path), "left": _sha(left),
                                              "right": _sha(right)},
                             "stages": stages, "versions": inv["versions"],
                             "wall_time_s": sum(v["wall_s"] for v in stages.values())}}
    (run / "result.json").write_text(json.dumps(result, indent=2, default=_default))
    return run


def _lift_table(exp) -> tuple[np.ndarray, np.ndarray]:
    p = exp.to_problem(mesh=INV_MESH, levels=LEVELS)
    return np.asarray(p.lift_times, float), np.asarray(p.lift_mm, float)


def _default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return str(obj)


def run_dir(tmp_path_factory) -> Path:
    """The fixture's run directory (built on first use in this test session)."""
    if "run" not in _CACHE:
        _CACHE["run"] = build(tmp_path_factory.mktemp("softscope_run"))
    return _CACHE["run"]


if __name__ == "__main__":  # python3 tests/_run_fixture.py OUT: build one by hand
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    t = time.time()
    print(build(Path(sys.argv[1])), f"{time.time() - t:.1f} s")
