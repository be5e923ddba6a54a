"""CameraGroup: projection, triangulation, and the three file formats."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.group import CameraGroup
from data_synth.calib_frames import stereo_rig
from softscope.errors import InputError


@pytest.fixture()
def group():
    return CameraGroup(stereo_rig(), metadata=(("stereo_rms_px", 0.07),))


def test_project_triangulate_round_trip(group):
    X = np.random.default_rng(0).uniform(-60, 60, (200, 3))
    uv = group.project(X)
    assert uv.shape == (2, 200, 2)
    assert np.abs(group.triangulate(uv) - X).max() < 1e-8
    noisy = uv + np.random.default_rng(1).normal(0, 0.1, uv.shape)
    Xn = group.triangulate(noisy)
    lin = group.triangulate(noisy, refine=False)
    # the nonlinear refinement lowers the reprojection error of the linear solution
    assert group.reprojection_error(Xn, noisy, mean=True) <= \
        group.reprojection_error(lin, noisy, mean=True) + 1e-12
    assert np.sqrt(np.mean((Xn - X) ** 2)) < 0.2


def test_missing_view_gives_nan(group):
    X = np.array([[0.0, 0, 0], [10, 5, -3]])
    uv = group.project(X)
    uv[1, 0] = np.nan
    out = group.triangulate(uv)
    assert np.isnan(out[0]).all() and np.abs(out[1] - X[1]).max() < 1e-8
    err = group.reprojection_error(out, uv)
    assert err.shape == (2, 2, 2) and np.isnan(err[:, 0]).all()
    with pytest.raises(InputError, match="shape"):
        group.triangulate(np.zeros((3, 4, 2)))


@pytest.mark.parametrize("fmt", ["json", "yml", "xml", "toml"])
def test_file_round_trips(group, tmp_path, fmt):
    p = tmp_path / f"cams.{fmt}"
    if fmt == "json":
        group.save(p)
    elif fmt == "toml":
        group.to_aniposelib_toml(p)
    else:
        group.to_opencv_yaml(p)
    back = CameraGroup.load(p)
    assert back.names == group.names
    for a, b in zip(group.cameras, back.cameras):
        assert a.size == b.size
        for k in ("K", "dist", "R", "t"):
            assert np.allclose(getattr(a, k), getattr(b, k), atol=1e-9), k


def test_opencv_yaml_has_stereo_calib_keys(group, tmp_path):
    import cv2

    p = group.to_opencv_yaml(tmp_path / "stereo.yml")
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    for k in ("M1", "D1", "M2", "D2", "R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q"):
        assert not fs.getNode(k).empty(), k
    T = fs.getNode("T").mat().ravel()
    fs.release()
    assert abs(np.linalg.norm(T) - 200.0) < 1e-6


def test_reads_stereo_calib_style_split_files(group, tmp_path):
    """stereo_calib.cpp writes intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml (R T ...)."""
    import cv2

    L, R = group.cameras
    Rrel = R.R @ L.R.T
    Trel = R.t - Rrel @ L.t
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in dict(M1=L.K, D1=L.dist[:5].reshape(1, 5), M2=R.K,
                     D2=R.dist[:5].reshape(1, 5)).items():
        fs.write(k, np.array(v))
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", Rrel)
    fs.write("T", Trel.reshape(3, 1))
    fs.release()
    g = CameraGroup.from_opencv_yaml(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml",
                                     size=(1280, 800))
    X = np.array([[1.0, 2, 3]])
    rel = group.with_world(L.R.T, L.center)   # left camera as the world, like OpenCV
    assert np.allclose(g.project(X), rel.project(X), atol=1e-8)
    with pytest.raises(InputError, match="image size"):
        CameraGroup.from_opencv_yaml(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")


def test_aniposelib_toml_layout(group, tmp_path):
    import tomllib

    p = group.to_aniposelib_toml(tmp_path / "calibration.toml")
    d = tomllib.loads(p.read_text())
    assert set(d) == {"cam_0", "cam_1", "metadata"}
    for key in ("name", "size", "matrix", "distortions", "rotation", "translation"):
        assert key in d["cam_0"]
    assert len(d["cam_1"]["rotation"]) == 3


@pytest.mark.parametrize("name, content, words", [
    ("a.json", "{oops", "not valid JSON"),
    ("b.json", '{"cameras": []}', "empty"),
    ("c.json", '{"cameras": [{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}]}', "size"),
    ("d.toml", "x = [", "not valid TOML"),
    ("e.toml", "[cam_0]\nname = 'a'\n", "lacks"),
    ("f.yml", "%YAML:1.0\n---\nM1: 3\n", "lacks the OpenCV stereo key"),
    ("g.yml", "this is not yaml: [", "OpenCV"),
])
def test_bad_files_are_input_errors_naming_the_file(tmp_path, name, content, words):
    p = tmp_path / name
    p.write_text(content)
    with pytest.raises(InputError) as exc:
        CameraGroup.load(p)
    assert str(p) in str(exc.value) and words in str(exc.value), str(exc.value)


def test_missing_file(tmp_path):
    for suffix in ("json", "yml", "toml"):
        with pytest.raises(InputError, match="no such file"):
            CameraGroup.load(tmp_path / f"none.{suffix}")
