"""A stiff layer of finite thickness meshed as cells of its own (``inclusion = "layer"``):
node planes on its faces that follow C_z -+ W_z, its own cells through it, and the
experiment file's choice between a membrane and a layer from the stated thickness."""

from __future__ import annotations

import numpy as np
import pytest

from fem.forward import BeamProblem, ForwardModel, Support, _layer_planes
from softscope.errors import InputError
from softscope.experiment import LAYER_BENDING_SHARE, own_bending_share, parse_experiment


def test_layer_planes_put_its_own_cells_between_its_faces_and_no_sliver():
    zs = np.linspace(0, 3, 4)                       # 0, 1, 2, 3
    out = _layer_planes(zs, 0.9, 1.5, 3, 3.0)
    np.testing.assert_allclose(out, [0, 0.9, 1.1, 1.3, 1.5, 2, 3])
    # a plane within a third of a layer cell of a face is dropped (1.0 next to 0.95)
    out = _layer_planes(zs, 0.95, 1.55, 3, 3.0)
    assert 1.0 not in out and np.all(np.diff(out) > 0.19)
    # a bottom layer starts at the face
    np.testing.assert_allclose(_layer_planes(zs, 0.0, 0.5, 2, 3.0), [0, 0.25, 0.5, 1, 2, 3])


def test_own_bending_share_of_a_homogeneous_section_is_its_third_power():
    # ratio 1: the "layer" is the bottom t of a homogeneous section about its centre
    H, t = 3.0, 0.5
    share = own_bending_share(H, t, 1.0)
    assert share == pytest.approx(t ** 3 / H ** 3, rel=1e-12)
    assert own_bending_share(3.0, 0.1, 316.0) < LAYER_BENDING_SHARE < \
        own_bending_share(3.0, 0.5, 316.0)


def _problem(**kw):
    t = np.linspace(0.25, 1.0, 4)
    return BeamProblem(length=40.0, width=10.0, thickness=3.0, mesh=(16, 2, 2),
                       supports=(Support("clamp", 0, 0, "end"),
                                 Support("lift", 40, 40, "end", True)),
                       lift_times=(0.0, 1.0), lift_mm=(0.0, 8.0), frame_times=tuple(t),
                       pins=((20.0, 0.0, 3.0), (30.0, 0.0, 3.0)), inclusion="layer",
                       defaults={"E_b": 1e4, "E_a": 1e6, "C_x": 20.0, "W_x": 8.0,
                                 "C_z": 0.25, "W_z": 0.25}, levels=4, **kw)


def test_the_layers_planes_follow_its_faces_and_the_response_is_smooth_in_them():
    fm = ForwardModel(_problem())
    z = np.unique(fm.mesh().points[:, 2].round(9))
    np.testing.assert_allclose(z, [0, 0.25, 0.5, 1.5, 3])
    z2 = np.unique(fm.mesh({"C_z": 0.4, "W_z": 0.3}).points[:, 2].round(9))
    np.testing.assert_allclose(z2, [0, 0.1, 0.4, 0.7, 1.5, 3])
    # the pins' response to W_z by central differences at two steps agrees (smooth: no
    # cell partly inside the layer)
    def pins(w):
        return fm({"W_z": w, "C_z": w})["pins"][-1, :, 2]
    d1 = (pins(0.26) - pins(0.24)) / 0.02
    d2 = (pins(0.27) - pins(0.23)) / 0.04
    assert np.all(np.abs(d1) > 0) and np.allclose(d1, d2, rtol=0.02)
    # the layer is stiffer than no layer and the lift moves the pins
    soft = ForwardModel(_problem())({"E_a": 1e4})["pins"]
    stiff = fm({})["pins"]
    assert not np.allclose(soft, stiff)
    with pytest.raises(InputError, match="inside the specimen's thickness"):
        fm({"C_z": 2.9, "W_z": 0.3})
    with pytest.raises(InputError, match="layer_cells"):
        _problem(layer_cells=0)


def _exp(thickness, model="auto"):
    return parse_experiment({
        "specimen": {"length_mm": 100.0, "width_mm": 25.0, "thickness_mm": 3.0},
        "pins": {"count": 3, "first_x_mm": 30.0, "spacing_mm": 20.0, "y_mm": 0.0,
                 "z_mm": 1.5},
        "boundary_conditions": [{"type": "clamp", "x_min_mm": 0.0, "x_max_mm": 10.0},
                                {"type": "clamp", "x_min_mm": 90.0, "x_max_mm": 100.0},
                                {"type": "grip", "x_mm": 50.0}],
        "load": {"times_s": [0.0, 1.0], "lift_mm": [0.0, 30.0]},
        "membrane": {"length_mm": 40.0, "width_mm": 25.0, "thickness_mm": thickness,
                     "center_x_mm": 50.0, "model": model},
        "unknowns": [{"name": "E_b", "unit": "Pa", "low": 1e5, "high": 1e6, "scale": "log"},
                     {"name": "E_a", "unit": "Pa", "low": 1e7, "high": 1e9, "scale": "log"}]})


def test_the_experiment_file_chooses_the_model_from_the_stated_thickness_and_says_why():
    kind, why = _exp(0.5).inclusion_model()
    assert kind == "layer" and "33 %" in why and "bending" in why
    assert _exp(0.5).to_problem(mesh=(20, 2, 2)).inclusion == "layer"
    kind, why = _exp(0.1).inclusion_model()
    assert kind == "membrane" and "0.33 %" in why
    assert _exp(0.5, "membrane").inclusion_model()[0] == "membrane"
    assert _exp(0.1, "layer").to_problem(mesh=(20, 2, 2)).inclusion == "layer"
