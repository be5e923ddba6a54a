"""Benchmark of the tracking stage on a data_synth recording of the experiment beam.

Prints: video decoding speed (apart), detection + tracking frames per second per camera at
1280 x 800 (wall and CPU time, one process), sub-pixel accuracy of the pin centres against
the projected truth next to OpenCV's SimpleBlobDetector, triangulation accuracy and time
(next to aniposelib when it is installed), and the end-to-end 3D error against truth with
the registration included (true cameras, and the project's own calibration when the
calibration package can run). Last line:
``tracking: rms_3d_mm=<r> id_correct=<fraction> fps=<f>``.

    python3 benchmarks/tracking.py                 # renders a 90-frame dataset first
    python3 benchmarks/tracking.py --data DIR      # a 'softscope synth' output folder
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracking.experiment import experiment_info  # noqa: E402
from tracking.pipeline import load_cameras, track_stereo  # noqa: E402
from tracking.track2d import MISSED, PinTracker  # noqa: E402
from tracking.triangulate import triangulate  # noqa: E402
from tracking.video import open_frames  # noqa: E402


def make_dataset(out: Path, fps: float, supersample: int, calibration: bool) -> float:
    from data_synth.dataset import write_dataset
    from data_synth.render import RenderSettings
    from data_synth.scenes import scene_from_name

    t = time.perf_counter()
    scene = scene_from_name("experiment-beam", {"fps": fps}, membrane=False)
    write_dataset(scene, out, truth_model="kinematic", calibration=calibration, mp4=True,
                  settings=RenderSettings(supersample=supersample), seed=7)
    return time.perf_counter() - t


def decode_speed(path: Path) -> tuple[float, list[np.ndarray]]:
    src = open_frames(path)
    t = time.perf_counter()
    frames = list(src.frames())
    return len(frames) / (time.perf_counter() - t), frames


def tracking_speed(frames: list[np.ndarray], n_pins: int) -> dict:
    tr = PinTracker(n_pins)
    t0 = time.perf_counter()
    tr.start(frames[0])
    t_start = time.perf_counter() - t0
    for f in range(1, min(4, len(frames))):   # warm-up (numba cache load)
        tr.step(frames[f], f)
    wall, cpu = np.inf, np.inf
    for _ in range(3):   # best of 3: the machine is shared, other load only slows a run
        tr = PinTracker(n_pins)
        tr.start(frames[0])
        w0, c0 = time.perf_counter(), time.process_time()
        for f in range(1, len(frames)):
            tr.step(frames[f], f)
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    n = len(frames) - 1
    return {"start_s": t_start, "fps_wall": n / wall, "fps_cpu": n / cpu}


def blob_detector_accuracy(img: np.ndarray, truth_px: np.ndarray) -> tuple[float, int]:
    import cv2

    det = cv2.SimpleBlobDetector_create()  # default thresholds, as a user would start
    kps = det.detect(np.clip(img, 0, 255).astype(np.uint8))
    pts = np.array([k.pt for k in kps]) if kps else np.zeros((0, 2))
    errs = []
    for p in truth_px:
        if len(pts):
            d = np.linalg.norm(pts - p, axis=1)
            if d.min() < 2.0:
                errs.append(pts[np.argmin(d)] - p)
    e = np.array(errs)
    return (float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")), len(e)


# Run by the aniposelib interpreter (a separate venv: aniposelib pulls the non-headless
# OpenCV wheel, so it never shares an environment with softscope). Reads the cameras as
# aniposelib TOML (written by calibration.group.CameraGroup.to_aniposelib_toml) and the
# 2D points (C, N, 2); writes the 3D points of CameraGroup.triangulate (DLT on
# cv2.undistortPoints) and its time after a warm-up call.
_ANIPOSE_CHILD = r"""
import sys, time, numpy as np
from aniposelib.cameras import CameraGroup
cg = CameraGroup.load(sys.argv[1])
d = np.load(sys.argv[2])
uv = d["uv"]
cg.triangulate(uv[:, :4].copy())                      # warm-up (jax compile)
t = time.perf_counter(); X = cg.triangulate(uv.copy()); dt = time.perf_counter() - t
out = {"X": X, "seconds": dt}
import aniposelib
out["version"] = np.array(getattr(aniposelib, "__version__", "?"))
np.savez(sys.argv[3], **out)
"""


def aniposelib_triangulate(python: str, cams, uv: np.ndarray) -> dict:
    """Triangulate ``uv`` (C, N, 2) with aniposelib in its own interpreter ``python``."""
    import subprocess

    from calibration.group import CameraGroup

    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        CameraGroup(tuple(cams)).to_aniposelib_toml(td / "cams.toml")
        np.savez(td / "in.npz", uv=uv)
        (td / "child.py").write_text(_ANIPOSE_CHILD)
        r = subprocess.run([python, str(td / "child.py"), str(td / "cams.toml"),
                            str(td / "in.npz"), str(td / "out.npz")], capture_output=True,
                           text=True, timeout=1800)
        if r.returncode != 0:
            raise RuntimeError(r.stderr.strip().splitlines()[-1] if r.stderr.strip()
                               else f"exit {r.returncode}")
        z = np.load(td / "out.npz")
        return {k: (z[k] if z[k].ndim else z[k].item()) for k in z.files}


def own_calibration(ds: Path):
    """Calibrate from the dataset's calibration frames with the calibration package."""
    import cv2

    from calibration.boards import BoardSpec, detect_board
    from calibration.calibrate import calibrate_stereo

    board = BoardSpec.read(ds / "calib" / "board.json")
    dets = {}
    for side in ("left", "right"):
        files = sorted((ds / "calib" / side).glob("*.png"))
        dets[side] = [detect_board(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), board)
                      for f in files]
    st = calibrate_stereo(dets["left"], dets["right"], board)
    return (st.left, st.right), st.stereo_rms


def end_to_end(cams, info, left, right, truth: dict) -> dict:
    t = time.perf_counter()
    res = track_stereo(left, right, cams, info)
    dt = time.perf_counter() - t
    T = np.asarray(truth["pins_mm"])
    err = np.linalg.norm(res.X - T, axis=-1)
    out = {"result": res, "rms_3d_mm": float(np.sqrt(np.nanmean(err ** 2))),
           "max_3d_mm": float(np.nanmax(err)),
           "seconds": dt, "frame_defined_by": res.registration.defined_by,
           "registration_residual_mm": res.registration.residual_mm}
    correct, total = 0, 0
    for c, name in enumerate(("left", "right")):
        proj = np.asarray(truth["pins_px"][name])
        d = np.linalg.norm(res.uv[c] - proj, axis=-1)
        vis = np.asarray(truth.get("pins_visible", {}).get(name, np.ones(d.shape, bool)), bool)
        total += int(vis.sum())
        correct += int((vis & (d < 1.0)).sum())
    out["id_correct"] = correct / max(total, 1)
    out["missing_pin_frames"] = int(np.isnan(res.X[..., 0]).sum())
    out["swaps"] = 0
    for c, name in enumerate(("left", "right")):
        proj = np.asarray(truth["pins_px"][name])
        for f in range(proj.shape[0]):
            for p in range(proj.shape[1]):
                if res.flags[f, p] & MISSED or not np.isfinite(res.uv[c, f, p, 0]):
                    continue
                d = np.linalg.norm(proj[f] - res.uv[c, f, p], axis=1)
                if int(np.argmin(d)) != p:
                    out["swaps"] += 1
    rest = np.asarray(truth["lift_mm"]) < 0.1 * max(np.max(truth["lift_mm"]), 1e-9)
    out["rms_3d_rest_mm"] = float(np.sqrt(np.nanmean(err[rest] ** 2))) if rest.any() else None
    return out


def refined(ds: Path, truth: dict, r: dict, mesh=(40, 6, 4)) -> None:
    """The registration refined against a simulated state, as `softscope run` does after
    the fit (tracking.register.refine_registration): here the simulation is the
    experiment's FE model on a coarser mesh than the truth's, at the truth's parameters
    (the pipeline uses its fitted ones)."""
    from fem.forward import ForwardModel
    from softscope.experiment import load_experiment
    from tracking.register import refine_registration

    exp = load_experiment(ds / "experiment.toml")
    names = [u.name for u in exp.unknowns]
    p = {k: float(v) for k, v in truth["params"].items() if k in names}
    t = time.perf_counter()
    S = ForwardModel(exp.to_problem(mesh=mesh, levels=16))(p)["pins"]
    res = r["result"]
    sig = np.sqrt(np.einsum("fpii->fpi", res.cov))
    from tracking.experiment import ExperimentInfo

    act_x = float(ExperimentInfo.from_experiment(exp).actuator_x)
    Z, info = refine_registration(res.X, S, exp.tracked_points_rest, act_x,
                                  np.asarray(exp.load.lift_mm), sig)
    T = np.asarray(truth["pins_mm"])
    e = float(np.sqrt(np.nanmean(np.sum((Z - T) ** 2, -1))))
    print(f"registration refined against the simulated state ({'x'.join(map(str, mesh))} "
          f"mesh at the truth's {', '.join(p)}; roll {info['roll_deg']:+.3f} deg, "
          f"{time.perf_counter() - t:.1f} s): 3D RMS {r['rms_3d_mm']:.4f} -> {e:.4f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="a 'softscope synth' folder (else one is rendered)")
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate of the rendered scene")
    ap.add_argument("--supersample", type=int, default=3)
    ap.add_argument("--no-own-calib", action="store_true",
                    help="skip rendering calibration frames and calibrating")
    ap.add_argument("--aniposelib-python", metavar="PY",
                    help="python of a separate venv with aniposelib (side-by-side "
                         "triangulation); default $SOFTSCOPE_ANIPOSELIB_PYTHON, else skipped")
    args = ap.parse_args()

    tmp = None
    if args.data is None:
        tmp = tempfile.TemporaryDirectory()
        ds = Path(tmp.name)
        t = make_dataset(ds, args.fps, args.supersample, not args.no_own_calib)
        print(f"rendered dataset: {t:.1f} s (experiment-beam, kinematic truth, "
              f"supersample {args.supersample})")
    else:
        ds = args.data
    truth = json.loads((ds / "truth.json").read_text())
    info = experiment_info(ds / "experiment.toml")
    cams_true = tuple(load_cameras(ds / "truth.json"))

    fps_avi, left = decode_speed(ds / "left.avi")
    _, right = decode_speed(ds / "right.avi")
    line = f"decode: lossless AVI {fps_avi:.0f} fps"
    if (ds / "left.mp4").exists():
        fps_mp4, left_mp4 = decode_speed(ds / "left.mp4")
        _, right_mp4 = decode_speed(ds / "right.mp4")
        line += f", MP4 {fps_mp4:.0f} fps"
    print(line + f" ({left[0].shape[1]} x {left[0].shape[0]}, one camera)")

    sp = tracking_speed(left, info.n_pins)
    print(f"detection + tracking, one camera (best of 3): {sp['fps_wall']:.0f} fps wall, "
          f"{sp['fps_cpu']:.0f} fps of CPU time (first frame: {sp['start_s']:.2f} s "
          "to find the pins' scale and IDs, numba cache load included)")

    proj0 = np.asarray(truth["pins_px"]["left"])[0]
    tr = PinTracker(info.n_pins)
    tr.start(left[0])
    ours = tr._first
    e = np.array([ours.uv[np.argmin(np.linalg.norm(ours.uv - p, axis=1))] - p for p in proj0])
    rms_ours = float(np.sqrt(np.mean(e ** 2)))
    rms_blob, n_blob = blob_detector_accuracy(left[0], proj0)
    print(f"sub-pixel accuracy, frame 0, left: disc fit {rms_ours:.4f} px RMS per coordinate "
          f"({len(proj0)} pins); SimpleBlobDetector (defaults) {rms_blob:.4f} px on the "
          f"{n_blob} pins it found")
    # Over the whole lift (pins tilted, foreshortened, next to the rig): every 6th frame.
    projs = np.asarray(truth["pins_px"]["left"])
    frames_sel = range(0, len(left), 6)
    ours_all, blob_all, blob_n = [], [], 0
    trk = PinTracker(info.n_pins)
    trk.start(left[0])
    uv_all = [trk._first.uv]
    for f in range(1, len(left)):
        uv_all.append(trk.step(left[f], f)[0])
    uv_all = np.stack(uv_all)
    for f in frames_sel:
        e_o = uv_all[f] - projs[f]
        ours_all.append(e_o[np.isfinite(e_o).all(1)])
        rb, nb = blob_detector_accuracy(left[f], projs[f])
        if nb:
            blob_all.append((rb, nb))
            blob_n += nb
    eo = np.concatenate(ours_all)
    rb_all = np.sqrt(sum(r * r * n for r, n in blob_all) / max(blob_n, 1))
    print(f"sub-pixel accuracy, every 6th frame over the lift, left: disc fit "
          f"{np.sqrt(np.mean(eo ** 2)):.4f} px ({len(eo)} pin-frames); SimpleBlobDetector "
          f"{rb_all:.4f} px ({blob_n} of {len(eo)} pin-frames found within 2 px)")

    # Triangulation alone: exact projections plus 0.03 px noise, all frames.
    T = np.asarray(truth["pins_mm"]).reshape(-1, 3)
    uv = np.stack([c.project(T) for c in cams_true])
    rng = np.random.default_rng(0)
    uvn = uv + rng.normal(0, 0.03, uv.shape)
    t = time.perf_counter()
    tri = triangulate(cams_true, uvn)
    dt = time.perf_counter() - t
    rms_tri = float(np.sqrt(np.mean(np.sum((tri.X - T) ** 2, -1))))
    pred = float(np.sqrt(np.mean(np.einsum("nii->n", tri.cov))))
    print(f"triangulation ({len(T)} points, 0.03 px noise): {rms_tri:.4f} mm RMS "
          f"(predicted {pred:.4f} mm with sigma 0.05 px), {1e6 * dt / len(T):.1f} us/point")
    anipose_py = args.aniposelib_python or os.environ.get("SOFTSCOPE_ANIPOSELIB_PYTHON")
    if not anipose_py:
        print("aniposelib: skipped (give --aniposelib-python PATH or "
              "$SOFTSCOPE_ANIPOSELIB_PYTHON: an interpreter of a separate venv with "
              "aniposelib, which pulls the non-headless OpenCV and is never a dependency)")
    elif not Path(anipose_py).exists():
        print(f"aniposelib: skipped ({anipose_py} does not exist)")
        anipose_py = None
    else:
        try:
            a = aniposelib_triangulate(anipose_py, cams_true, uvn)
        except Exception as exc:
            print(f"aniposelib: skipped (it failed: {exc})")
            anipose_py = None
        else:
            rms_a = float(np.sqrt(np.nanmean(np.sum((a["X"] - T) ** 2, -1))))
            print(f"aniposelib {a['version']} triangulate (same points, same cameras as "
                  f"aniposelib TOML): {rms_a:.4f} mm RMS, {1e6 * a['seconds'] / len(T):.1f} "
                  "us/point")

    r = end_to_end(cams_true, info, left, right, truth)
    if anipose_py:
        # The same 2D detections (this tracker's, lossless video) triangulated both ways.
        res = r["result"]
        F, P = res.uv.shape[1:3]
        uv2 = res.uv.reshape(2, F * P, 2)
        both = np.isfinite(uv2[..., 0]).all(0)
        Tt = np.asarray(truth["pins_mm"]).reshape(-1, 3)
        t = time.perf_counter()
        ours = triangulate(cams_true, uv2[:, both])
        dt_ours = time.perf_counter() - t
        a = aniposelib_triangulate(anipose_py, cams_true, uv2[:, both])
        e_o = np.sqrt(np.mean(np.sum((ours.X - Tt[both]) ** 2, -1)))
        e_a = np.sqrt(np.nanmean(np.sum((a["X"] - Tt[both]) ** 2, -1)))
        print(f"triangulation of the tracker's own 2D detections ({int(both.sum())} points, "
              f"true cameras): softscope {e_o:.4f} mm RMS {1e6 * dt_ours / both.sum():.1f} "
              f"us/point; aniposelib triangulate {e_a:.4f} mm "
              f"{1e6 * a['seconds'] / both.sum():.1f} us/point")

    print(f"end to end, lossless, true cameras: 3D RMS {r['rms_3d_mm']:.4f} mm (max "
          f"{r['max_3d_mm']:.3f}, near rest {r['rms_3d_rest_mm']:.4f}), ID correct "
          f"{r['id_correct']:.4f}, swaps {r['swaps']}, missing {r['missing_pin_frames']}, "
          f"{r['seconds']:.1f} s; registration residual {r['registration_residual_mm']:.4f} mm")
    best = r
    if (ds / "left.mp4").exists():
        r2 = end_to_end(cams_true, info, left_mp4, right_mp4, truth)
        print(f"end to end, MP4, true cameras: 3D RMS {r2['rms_3d_mm']:.4f} mm, ID correct "
              f"{r2['id_correct']:.4f}, swaps {r2['swaps']}")
    if not args.no_own_calib and (ds / "calib" / "board.json").exists():
        try:
            cams_own, st_rms = own_calibration(ds)
        except Exception as exc:  # the calibration package may not be complete yet
            print(f"own calibration: not available ({type(exc).__name__}: {exc})")
        else:
            r3 = end_to_end(cams_own, info, left, right, truth)
            print(f"end to end, lossless, own calibration (stereo RMS {st_rms:.3f} px, world = "
                  f"left camera): 3D RMS {r3['rms_3d_mm']:.4f} mm, ID correct "
                  f"{r3['id_correct']:.4f}; frame: {r3['frame_defined_by']}")
            best = r3
    if truth.get("truth_model") == "fem" and (ds / "experiment.toml").exists():
        refined(ds, truth, best)
    print(f"tracking: rms_3d_mm={best['rms_3d_mm']:.4f} id_correct={best['id_correct']:.4f} "
          f"fps={sp['fps_cpu']:.0f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
