"""The dataset writer and ``softscope synth``: layout, readability, determinism."""

from __future__ import annotations

import hashlib
import json
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.camera import Camera
from data_synth.dataset import StereoRenderer, write_dataset
from data_synth.kinematic import kinematic_truth
from data_synth.render import RenderSettings
from data_synth.scenes import EFFECTS, scene_from_name
from data_synth.video import read_video
from softscope.cli import main

SMALL = {"cameras.width_px": 640, "cameras.height_px": 400, "cameras.focal_px": 700.0,
         "load.ramp_up_s": 0.1, "load.hold_s": 0.0, "load.ramp_down_s": 0.1,
         "board.n_views": 1}


def _small_scene(**kw):
    return scene_from_name("experiment-beam", dict(SMALL), **kw)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    scene = _small_scene(effects={"camera_time_offset": 0.01})
    out = tmp_path_factory.mktemp("ds")
    summary = write_dataset(scene, out, truth_model="kinematic", seed=3, png_frames=True,
                            calib_options={"supersample": 2})
    return scene, out, summary


def test_dataset_layout_and_every_file_is_readable(dataset):
    scene, out, summary = dataset
    F = scene.n_frames
    assert summary["frames"] == F == 6
    for name in ("left", "right"):
        lossless = read_video(out / f"{name}.avi")
        assert lossless.shape == (F, 400, 640) and lossless.dtype == np.uint8
        mp4 = read_video(out / f"{name}.mp4")
        assert mp4.shape == lossless.shape
        assert np.abs(mp4.astype(float) - lossless).mean() < 3.0     # lossy but close
        pngs = sorted((out / "frames" / name).glob("*.png"))
        assert len(pngs) == F
        assert np.array_equal(cv2.imread(str(pngs[2]), cv2.IMREAD_GRAYSCALE), lossless[2])
        calib = sorted((out / "calib" / name).glob("*.png"))
        assert len(calib) == scene.board.n_views
        img = cv2.imread(str(calib[0]), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (400, 640) and img.std() > 10
    assert json.loads((out / "calib" / "board.json").read_text())["type"] == "charuco"
    calib_truth = json.loads((out / "calib" / "truth.json").read_text())
    assert len(calib_truth["board_poses"]) == scene.board.n_views
    assert np.allclose(calib_truth["cameras"][0]["K"], scene.build_cameras()[0].K)


def test_lossless_video_holds_exactly_the_rendered_frames(dataset):
    scene, out, _ = dataset
    truth = kinematic_truth(scene)
    sr = StereoRenderer(scene, truth, seed=3)
    left = read_video(out / "left.avi")
    right = read_video(out / "right.avi")
    assert np.array_equal(left[4], sr.render(4, 0))
    assert np.array_equal(right[1], sr.render(1, 1))


def test_experiment_file_tells_what_a_user_knows_and_never_the_effects(dataset):
    scene, out, _ = dataset
    text = (out / "experiment.toml").read_text()
    doc = tomllib.loads(text)
    assert doc["specimen"] == {**doc["specimen"], "length_mm": 100.0, "width_mm": 25.0,
                               "thickness_mm": 3.0}
    assert np.allclose(doc["pins"]["material_mm"], scene.pins.array())
    types = [bc["type"] for bc in doc["boundary_conditions"]]
    assert types.count("clamp") == 2 and types.count("pusher") == 1
    assert len(doc["load"]["lift_mm"]) == scene.n_frames
    assert np.allclose(doc["load"]["lift_mm"], scene.load.lift_mm(scene.times))
    assert doc["calibration"]["board"]["squares_x"] == scene.board.squares_x
    assert doc["calibration"]["left_dir"] == "calib/left"
    assert {u["name"] for u in doc["unknowns"]} == {"E_b", "E_a"}
    assert all(u["low"] < u["high"] for u in doc["unknowns"])
    assert doc["membrane"]["length_mm"] == 40.0
    for name in EFFECTS:
        assert name not in text
    assert "effect" not in text.lower()
    assert (out / doc["video"]["left"]).is_file() and (out / doc["video"]["right_mp4"]).is_file()


def test_truth_json_has_cameras_pins_and_effects(dataset):
    scene, out, _ = dataset
    t = json.loads((out / "truth.json").read_text())
    F, P = scene.n_frames, 19
    cams = [Camera.from_dict(c) for c in t["cameras"]]
    ref = scene.build_cameras()
    assert all(np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.dist, b.dist)
               for a, b in zip(cams, ref))
    pins = np.array(t["pins_mm"])
    assert pins.shape == (F, P, 3)
    assert np.allclose(np.array(t["pins_px"]["left"]), cams[0].project(pins))
    assert t["effects"] == {"camera_time_offset": 0.01}
    assert "gravity" in t["effects_off"]
    # the right camera looked 10 ms later: its pins are the truth interpolated there
    right = np.array(t["pins_right_camera_mm"])
    assert right.shape == pins.shape and np.abs(right - pins).max() > 0.1
    assert np.allclose(np.array(t["pins_px"]["right"]), cams[1].project(right))
    assert t["truth_model"] == "kinematic" and t["seed"] == 3
    vis = np.array(t["pins_visible"]["left"])
    assert vis.shape == (F, P) and vis.all()        # nothing hides the pins in this rig
    assert len(t["times_s"]) == F and np.isclose(t["times_s"][1], 1 / scene.fps)


def test_render_state_draws_any_surface_state():
    from data_synth.dataset import render_state

    scene = _small_scene()
    truth = kinematic_truth(scene)
    left, right = render_state(scene, truth.points[3], truth.triangles, truth.X_ref,
                               truth.pins[3], truth.pin_normals[3], truth.lift_mm[3], seed=3,
                               settings=RenderSettings(noise=False))
    sr = StereoRenderer(scene, truth, seed=3, settings=RenderSettings(noise=False))
    assert left.shape == (400, 640) and right.shape == (400, 640)
    assert np.array_equal(left, sr.render(3, 0)) and np.array_equal(right, sr.render(3, 1))


def test_same_seed_same_bytes_other_seed_other_noise(tmp_path):
    scene = _small_scene()
    opts = dict(truth_model="kinematic", mp4=True, calibration=False,
                settings=RenderSettings(supersample=2))
    write_dataset(scene, tmp_path / "a", seed=5, **opts)
    write_dataset(scene, tmp_path / "b", seed=5, **opts)
    write_dataset(scene, tmp_path / "c", seed=6, **opts)
    for f in ("left.avi", "right.avi", "left.mp4", "experiment.toml", "truth.json"):
        assert _digest(tmp_path / "a" / f) == _digest(tmp_path / "b" / f), f
    assert _digest(tmp_path / "a" / "left.avi") != _digest(tmp_path / "c" / "left.avi")


def test_cli_writes_a_dataset_and_reports_user_mistakes(tmp_path, capsys):
    args = ["synth", "--scene", "experiment-beam", "--truth", "kinematic", "--no-calib",
            "--no-mp4", "--supersample", "1", "--seed", "2", "--json",
            "--effect", "actuator_error=0.1", "--save-surface"]
    for k, v in SMALL.items():
        args += ["--set", f"{k}={v}"]
    rc = main(args + ["--out", str(tmp_path / "ds")])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 6 and summary["effects"] == {"actuator_error": 0.1}
    assert (tmp_path / "ds" / "left.avi").is_file() and not (tmp_path / "ds" / "left.mp4").exists()
    t = json.loads((tmp_path / "ds" / "truth.json").read_text())
    assert np.allclose(t["lift_mm"], 1.1 * np.array(t["lift_reported_mm"]))
    surf = np.load(tmp_path / "ds" / "truth_surface.npz")
    assert surf["points_mm"].shape[0] == 6 and surf["triangles"].shape[1] == 3
    assert t["files"]["surface"] == "truth_surface.npz"
    assert main(["synth", "--out", str(tmp_path / "x"), "--effect", "bogus"]) == 2
    assert main(["synth", "--out", str(tmp_path / "x"), "--set", "fps=fast"]) == 2
    assert main(["synth", "--scene", "paper-beam", "--truth", "kinematic", "--out",
                 str(tmp_path / "x"), "--effect", "gravity"]) == 2
    assert main(["synth"]) == 2                                  # --out missing
    err = capsys.readouterr().err
    assert "bogus" in err and "fps" in err and "gravity" in err


def test_any_object_with_the_truth_attributes_plugs_in():
    from types import SimpleNamespace

    from data_synth.state import as_truth
    from softscope.errors import InputError

    scene = _small_scene()
    k = kinematic_truth(scene)
    duck = SimpleNamespace(times=k.times, points=k.points, triangles=k.triangles,
                           X_ref=k.X_ref, pins=k.pins, pin_normals=k.pin_normals,
                           lift_mm=k.lift_mm)
    a = StereoRenderer(scene, duck, seed=1).render(2, 1)
    b = StereoRenderer(scene, k, seed=1).render(2, 1)
    assert np.array_equal(a, b)
    with pytest.raises(InputError, match="lacks"):
        as_truth(SimpleNamespace(times=k.times))
    with pytest.raises(InputError, match="pins"):
        as_truth(SimpleNamespace(times=k.times, points=k.points, triangles=k.triangles,
                                 X_ref=k.X_ref, pins=k.pins[:2], pin_normals=k.pin_normals))
