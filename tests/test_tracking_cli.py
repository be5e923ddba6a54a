"""``softscope track`` on a data_synth recording (lossless AVI, MP4, PNG folders) and on
bad input: every user mistake is one clear line naming the file (exit 2), never a traceback.
"""

from __future__ import annotations

import csv
import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

pytest.importorskip("data_synth.dataset")

from softscope.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from data_synth.dataset import write_dataset
    from data_synth.render import RenderSettings
    from data_synth.scenes import scene_from_name

    out = tmp_path_factory.mktemp("ds")
    scene = scene_from_name("experiment-beam", {"fps": 8.0}, membrane=False)
    write_dataset(scene, out, truth_model="kinematic", calibration=False, mp4=True,
                  png_frames=True, settings=RenderSettings(supersample=3), seed=1)
    truth = json.loads((out / "truth.json").read_text())
    cams = truth["cameras"]
    (out / "calib.json").write_text(json.dumps({"left": cams[0], "right": cams[1]}))
    return out, truth


def _track(ds: Path, out: Path, left: str, right: str, *extra: str, exp: Path | None = None
           ) -> int:
    return main(["track", "--experiment", str(exp or ds / "experiment.toml"),
                 "--calib", str(ds / "calib.json"), "--left", str(ds / left),
                 "--right", str(ds / right), "--out", str(out), "--quiet", *extra])


def _read(out: Path) -> tuple[list[str], list[dict]]:
    with (out / "trajectories.csv").open() as fh:
        r = csv.DictReader(fh)
        return list(r.fieldnames or []), list(r)


def _rms(out: Path, truth: dict) -> float:
    X = np.load(out / "trajectories.npz")["X"]
    T = np.asarray(truth["pins_mm"])
    return float(np.sqrt(np.nanmean(np.sum((X - T) ** 2, -1))))


def test_lossless_video_end_to_end(dataset, tmp_path):
    ds, truth = dataset
    assert _track(ds, tmp_path, "left.avi", "right.avi") == 0
    cols, rows = _read(tmp_path)
    for c in ("frame", "time_s", "pin", "x_mm", "y_mm", "z_mm", "sx_mm", "sy_mm", "sz_mm",
              "reproj_px", "quality"):
        assert c in cols
    T = np.asarray(truth["pins_mm"])
    F, P = T.shape[:2]
    assert len(rows) == F * P
    assert float(rows[P]["time_s"]) == pytest.approx(1 / 8.0)
    rms = _rms(tmp_path, truth)
    # measured 0.027 mm (the goal is 0.03 mm; docs/tracking.md), deterministic input
    assert rms < 0.035, rms
    assert all(r["quality"] == "ok" for r in rows)
    s = json.loads((tmp_path / "tracking_summary.json").read_text())
    assert "clamps" in s["frame_defined_by"] and s["gross_errors"] == 0
    z = np.load(tmp_path / "trajectories.npz")
    assert z["cov"].shape == (F, P, 3, 3) and z["registration_params"].shape == (6,)
    # the 2D covariances that weighted the triangulation are saved, so that a model of the
    # tracker (diagnose's camera delay) triangulates as it did: they reproduce its points
    from tracking.pipeline import load_cameras
    from tracking.triangulate import triangulate

    assert z["cov_uv"].shape == (2, F, P, 2, 2)
    cams = load_cameras(ds / "calib.json")
    again = triangulate(cams, z["uv"].reshape(2, -1, 2), z["cov_uv"].reshape(2, -1, 2, 2))
    ok = np.isfinite(z["Y_camera_frame"][..., 0])
    np.testing.assert_allclose(again.X.reshape(F, P, 3)[ok], z["Y_camera_frame"][ok],
                               atol=1e-6)
    # every pin-frame carries its own pin's ID in both views (no swap anywhere)
    for c, name in enumerate(("left", "right")):
        proj = np.asarray(truth["pins_px"][name])
        d = np.linalg.norm(proj[:, None, :, :] - z["uv"][c][:, :, None, :], axis=-1)
        own = np.einsum("fpp->fp", d)
        assert np.all(own < 1.0) and np.all(np.argmin(d, axis=2) == np.arange(P))


def test_mp4_and_image_folders(dataset, tmp_path):
    ds, truth = dataset
    assert _track(ds, tmp_path / "mp4", "left.mp4", "right.mp4") == 0
    rms_mp4 = _rms(tmp_path / "mp4", truth)
    assert rms_mp4 < 0.05, rms_mp4     # measured 0.035 mm (lossy compression)
    assert _track(ds, tmp_path / "png", "frames/left", "frames/right") == 0
    assert _rms(tmp_path / "png", truth) < 0.035


def test_bad_inputs_give_one_clear_line(dataset, tmp_path, capsys):
    ds, truth = dataset
    (tmp_path / "broken.mp4").write_text("no video here")
    rc = main(["track", "--experiment", str(ds / "experiment.toml"), "--calib",
               str(ds / "calib.json"), "--left", str(tmp_path / "broken.mp4"), "--right",
               str(ds / "right.avi"), "--out", str(tmp_path / "o1")])
    err = capsys.readouterr().err
    assert rc == 2 and "broken.mp4" in err and "Traceback" not in err

    short = tmp_path / "short"
    shutil.copytree(ds / "frames" / "right", short)
    sorted(short.iterdir())[-1].unlink()
    rc = main(["track", "--experiment", str(ds / "experiment.toml"), "--calib",
               str(ds / "calib.json"), "--left", str(ds / "frames" / "left"), "--right",
               str(short), "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 2 and "frames" in err and "short" in err

    # the experiment declares one pin more than the specimen shows (one under a clamp)
    exp = (ds / "experiment.toml").read_text()
    exp = exp.replace("material_mm = [", "material_mm = [\n    [5.0, 2.5, 3.0],", 1)
    (tmp_path / "exp20.toml").write_text(exp)
    rc = _track(ds, tmp_path / "o3", "left.avi", "right.avi", exp=tmp_path / "exp20.toml")
    err = capsys.readouterr().err
    assert rc == 2 and "frame 0" in err and "declares 20" in err and "left.avi" in err

    # --out is a file, or lies under one: refused before any work, naming it
    (tmp_path / "afile").write_text("x")
    for out in (tmp_path / "afile", tmp_path / "afile" / "sub"):
        rc = _track(ds, out, "left.avi", "right.avi")
        err = capsys.readouterr().err
        assert rc == 2 and "afile" in err and "Traceback" not in err


def test_a_pin_lost_for_good_is_named_with_file_and_frame(dataset, tmp_path, capsys):
    import cv2

    ds, truth = dataset
    proj = np.asarray(truth["pins_px"]["left"])          # (F, P, 2)
    left = tmp_path / "left"
    shutil.copytree(ds / "frames" / "left", left)
    files = sorted(left.iterdir())
    pin, start = 4, 10
    for f in range(start, len(files)):
        img = cv2.imread(str(files[f]), cv2.IMREAD_GRAYSCALE)
        u, v = np.round(proj[f, pin]).astype(int)
        ring = np.concatenate([img[v - 7, u - 7:u + 8], img[v + 7, u - 7:u + 8]])
        img[v - 5:v + 6, u - 5:u + 6] = int(np.median(ring))   # the pin fell off
        cv2.imwrite(str(files[f]), img)
    rc = main(["track", "--experiment", str(ds / "experiment.toml"), "--calib",
               str(ds / "calib.json"), "--left", str(left), "--right",
               str(ds / "frames" / "right"), "--out", str(tmp_path / "o"), "--max-gap", "5"])
    err = capsys.readouterr().err
    assert rc == 2 and "lost after frame 9" in err and str(left) in err, err
    rc = main(["track", "--experiment", str(ds / "experiment.toml"), "--calib",
               str(ds / "calib.json"), "--left", str(left), "--right",
               str(ds / "frames" / "right"), "--out", str(tmp_path / "o"), "--max-gap", "5",
               "--allow-lost", "--quiet"])
    assert rc == 0
    _, rows = _read(tmp_path / "o")
    lost = [r for r in rows if r["pin"] == "pin4" and int(r["frame"]) >= start]
    assert lost and all(r["x_mm"] == "" and "missed" in r["quality"] for r in lost)
    assert any("lost" in r["quality"] for r in lost)


def test_a_video_shorter_than_the_load_history_needs_truncate(dataset, tmp_path, capsys):
    """The load history names 3 frames more than the videos hold: refused, naming how many
    are missing; with --truncate the videos' frames are tracked and the others reported."""
    ds, truth = dataset
    doc = tomllib.loads((ds / "experiment.toml").read_text())
    t, z = doc["load"]["times_s"], doc["load"]["lift_mm"]
    dt = t[1] - t[0]
    doc["load"].update(times_s=t + [t[-1] + k * dt for k in (1, 2, 3)],
                       lift_mm=z + [0.0, 0.0, 0.0], shape="")
    doc["video"]["n_frames"] = len(t) + 3
    exp = tmp_path / "longer_history.toml"
    exp.write_text(tomli_w.dumps(doc))
    rc = _track(ds, tmp_path / "o1", "left.avi", "right.avi", exp=exp)
    err = capsys.readouterr().err
    assert rc == 2 and "3 frames missing" in err and "--truncate" in err, err
    assert f"has {len(t) + 3}" in err and "Traceback" not in err
    rc = main(["track", "--experiment", str(exp), "--calib", str(ds / "calib.json"),
               "--left", str(ds / "left.avi"), "--right", str(ds / "right.avi"), "--out",
               str(tmp_path / "o2"), "--truncate"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "warning:" in err and "last 3 frames are missing" in err, err
    _, rows = _read(tmp_path / "o2")
    assert len(rows) == len(t) * len(truth["pins_mm"][0])


@pytest.mark.parametrize("unit, factor", [("cm", 10.0), ("m", 1000.0)])
def test_a_calibration_in_another_unit_is_refused_after_matching(dataset, tmp_path, capsys,
                                                                 unit, factor):
    """A calibration whose translations are in cm (or m) fits the videos to the pixel but
    puts the pins 10 (1000) times closer than the experiment's mm: exit 2 naming the file,
    pins.material_mm and the baseline in mm, not exit 1 with a 'wrong calibration file'
    guess. In cm the factor is common to every spacing and the unit is named; in m the
    triangulation at a 0.1 mm baseline is too coarse for one factor (measured: spacings
    0.004 to 0.036 times the material's), and the baseline says it."""
    ds, _ = dataset
    cams = json.loads((ds / "calib.json").read_text())
    for c in cams.values():
        c["t"] = [v / factor for v in c["t"]]
    calib = tmp_path / f"calib_{unit}.json"
    calib.write_text(json.dumps(cams))
    rc = main(["track", "--experiment", str(ds / "experiment.toml"), "--calib", str(calib),
               "--left", str(ds / "left.avi"), "--right", str(ds / "right.avi"), "--out",
               str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert f"calib_{unit}.json" in err and "pins.material_mm" in err, err
    b = np.linalg.norm(np.subtract(*[-np.array(c["R"]).T @ c["t"] for c in cams.values()]))
    want = f"baseline is {b:.1f} mm" if b >= 1 else f"baseline is {b:.2g} mm"
    assert want in err, (want, err)
    if unit == "cm":
        assert "in cm, not mm" in err and "a factor 10" in err, err
