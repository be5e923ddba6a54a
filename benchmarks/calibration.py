"""Calibration benchmark: softscope against plain OpenCV, on truth and on real images.

1. Synthetic: the brief's rig (1280 x 800, f ~1400 px, 350 mm, toe-in, 200 mm baseline),
   20 ChArUco views rendered by ``data_synth.calib_frames`` with ~0.08 px corner noise.
   Errors against the renderer's ground truth: focal length, principal point, baseline,
   relative rotation.
2. OpenCV's stereo sample (13 pairs, 9 x 6 chessboard; Debian's opencv-doc, or
   SOFTSCOPE_OPENCV_SAMPLES): stereo RMS of the stereo_calib.cpp sample's recipe (classic
   detector + cornerSubPix 11 x 11, stereoCalibrate with its flags), the same corners
   mono-then-stereo, OpenCV's SB detector mono-then-stereo, and softscope.

Run: ``python3 benchmarks/calibration.py``. The last line is machine-readable:
``calibration: stereo_rms_px=<x> opencv_sample_rms_px=<y> baseline_err_mm=<z>``
(x: softscope's stereo RMS on the synthetic set; y: on the OpenCV sample; z: synthetic
baseline error).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from calibration.boards import BoardSpec, detect_board  # noqa: E402
from calibration.calibrate import calibrate_stereo, calibrate_stereo_opencv  # noqa: E402
from calibration.camera import rotation_to_rvec  # noqa: E402
from data_synth.calib_frames import render_calibration_sequence, stereo_rig  # noqa: E402


def errors(calib, seq) -> dict[str, float]:
    L, R = seq.cameras
    Rt = R.R @ L.R.T
    return {
        "focal_px": max(abs(calib.left.K[0, 0] - L.K[0, 0]), abs(calib.left.K[1, 1] - L.K[1, 1]),
                        abs(calib.right.K[0, 0] - R.K[0, 0]),
                        abs(calib.right.K[1, 1] - R.K[1, 1])),
        "principal_px": max(np.abs(calib.left.K[:2, 2] - L.K[:2, 2]).max(),
                            np.abs(calib.right.K[:2, 2] - R.K[:2, 2]).max()),
        "baseline_mm": abs(calib.baseline_mm - float(np.linalg.norm(R.center - L.center))),
        "rotation_deg": float(np.degrees(np.linalg.norm(rotation_to_rvec(calib.R @ Rt.T)))),
        "stereo_rms_px": calib.stereo_rms,
    }


def synthetic() -> dict[str, dict[str, float]]:
    board = BoardSpec(type="charuco", squares_x=11, squares_y=8, square_mm=15.0, marker_mm=11.0,
                      dictionary="DICT_5X5_100")
    t = time.time()
    seq = render_calibration_sequence(list(stereo_rig()), board, n_views=20, seed=0,
                                      noise_sigma=16.0)
    print(f"synthetic: rendered 2 x 20 views in {time.time() - t:.0f} s")
    ours_d = [[detect_board(im, board) for im in seq.images[c]] for c in range(2)]
    cv_d = [[detect_board(im, board, refine="none") for im in seq.images[c]] for c in range(2)]
    e = np.concatenate([d.corners - seq.corners_image(c)[v][d.ids]
                        for c in range(2) for v, d in enumerate(ours_d[c])])
    n = np.linalg.norm(e, axis=1)
    print(f"synthetic: corner error (softscope detection) median {np.median(n):.3f} px, "
          f"RMS of the inliers {np.sqrt(np.mean(n[n < 1] ** 2)):.3f} px")
    t = time.time()
    ours = errors(calibrate_stereo(ours_d[0], ours_d[1], board), seq)
    t_ours = time.time() - t
    t = time.time()
    plain = errors(calibrate_stereo_opencv(cv_d[0], cv_d[1], board), seq)
    t_plain = time.time() - t
    print(f"\n{'synthetic (vs truth)':<24}{'softscope':>12}{'plain OpenCV':>14}")
    for k in ours:
        print(f"{k:<24}{ours[k]:>12.4f}{plain[k]:>14.4f}")
    print(f"{'calibration time s':<24}{t_ours:>12.2f}{t_plain:>14.2f}")
    return {"ours": ours, "plain": plain}


def _sample_dir() -> Path | None:
    import os

    pairs = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14]
    for c in (os.environ.get("SOFTSCOPE_OPENCV_SAMPLES", ""),
              "/usr/share/doc/opencv-doc/examples/data", "/usr/share/opencv4/samples/data"):
        if c and all((Path(c) / f"{s}{k:02d}.jpg").is_file() for s in ("left", "right")
                     for k in pairs):
            return Path(c)
    return None


def opencv_sample() -> dict[str, float] | None:
    import cv2

    d = _sample_dir()
    if d is None:
        print("\nOpenCV sample: not found (apt-get install opencv-doc or set "
              "SOFTSCOPE_OPENCV_SAMPLES); skipped")
        return None
    pairs = [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14]
    board = BoardSpec.chessboard(9, 6, 25.0)
    imgs = [[cv2.imread(str(d / f"{s}{k:02d}.jpg"), cv2.IMREAD_GRAYSCALE) for k in pairs]
            for s in ("left", "right")]
    # stereo_calib.cpp's recipe
    obj = (np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 25.0).astype(np.float32)
    obj = np.column_stack([obj, np.zeros(54, np.float32)])
    pts = [[], []]
    for c in range(2):
        for img in imgs[c]:
            ok, corners = cv2.findChessboardCorners(
                img, (9, 6), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            corners = cv2.cornerSubPix(img, corners, (11, 11), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30,
                                        0.01)) if ok else None
            pts[c].append(corners)
    keep = [k for k in range(len(pairs)) if pts[0][k] is not None and pts[1][k] is not None]
    objs = [obj] * len(keep)
    P0 = [pts[0][k] for k in keep]
    P1 = [pts[1][k] for k in keep]
    K1 = cv2.initCameraMatrix2D(objs, P0, (640, 480), 0)
    K2 = cv2.initCameraMatrix2D(objs, P1, (640, 480), 0)
    flags = (cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST |
             cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_SAME_FOCAL_LENGTH |
             cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_K4 | cv2.CALIB_FIX_K5)
    sample_rms = cv2.stereoCalibrate(objs, P0, P1, K1, np.zeros(8), K2, np.zeros(8), (640, 480),
                                     flags=flags, criteria=(cv2.TERM_CRITERIA_COUNT +
                                                            cv2.TERM_CRITERIA_EPS, 100, 1e-5))[0]
    # the same classic corners, each camera calibrated alone, then stereoCalibrate (default
    # flags: intrinsics fixed)
    _, Km1, dm1, _, _ = cv2.calibrateCamera(objs, P0, (640, 480), None, None)
    _, Km2, dm2, _, _ = cv2.calibrateCamera(objs, P1, (640, 480), None, None)
    mono_rms = cv2.stereoCalibrate(objs, P0, P1, Km1, dm1, Km2, dm2, (640, 480))[0]
    plain_d = [[detect_board(im, board, refine="none") for im in imgs[c]] for c in range(2)]
    plain = calibrate_stereo_opencv(plain_d[0], plain_d[1], board).stereo_rms
    ours_d = [[detect_board(im, board) for im in imgs[c]] for c in range(2)]
    calib = calibrate_stereo(ours_d[0], ours_d[1], board)
    rational = calibrate_stereo(ours_d[0], ours_d[1], board, rational=True)
    print(f"\n{'OpenCV sample (13 pairs)':<44}{'stereo RMS px':>14}{'pairs':>7}")
    print(f"{'stereo_calib.cpp recipe':<44}{sample_rms:>14.3f}{len(keep):>7}")
    print(f"{'classic corners, mono then stereoCalibrate':<44}{mono_rms:>14.3f}{len(keep):>7}")
    print(f"{'findChessboardCornersSB, mono then stereo':<44}{plain:>14.3f}"
          f"{len(plain_d[0]):>7}")
    print(f"{'softscope (saddle corners, joint LM)':<44}{calib.stereo_rms:>14.3f}"
          f"{calib.n_shared_views:>7}")
    print(f"{'softscope --rational':<44}{rational.stereo_rms:>14.3f}"
          f"{rational.n_shared_views:>7}")
    print(f"softscope baseline {calib.baseline_mm:.2f} mm (25 mm squares assumed), rejected "
          f"{len(calib.rejected)}")
    return {"sample": sample_rms, "plain": plain, "ours": calib.stereo_rms}


def main() -> int:
    syn = synthetic()
    real = opencv_sample()
    y = real["ours"] if real else float("nan")
    print(f"calibration: stereo_rms_px={syn['ours']['stereo_rms_px']:.4f} "
          f"opencv_sample_rms_px={y:.4f} baseline_err_mm={syn['ours']['baseline_mm']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
