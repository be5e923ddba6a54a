"""Scenes, overrides, effects, load history, cameras and the kinematic truth."""

from __future__ import annotations

import numpy as np
import pytest

from data_synth.kinematic import kinematic_truth
from data_synth.scenes import EFFECTS, parse_effects, parse_value, scene_from_name
from softscope.errors import InputError


def test_effects_parse_on_off_values_and_none():
    assert parse_effects(["gravity=on", "clamp_slip=0.8"]) == {
        "gravity": EFFECTS["gravity"].default, "clamp_slip": 0.8}
    assert parse_effects(["gravity", "gravity=off"]) == {}
    assert parse_effects(["actuator_error=0"]) == {}
    assert parse_effects(["none"]) == {}
    assert parse_effects(None) == {}
    for bad in (["bogus"], ["gravity=lots"], ["none", "gravity"], ["clamp_slip=nan"]):
        with pytest.raises(InputError):
            parse_effects(bad)
    # the seven concealed effects of the spec, and the out-of-library one the diagnosis
    # must call unexplained (a pin glued off its stated position), each with a default
    assert set(EFFECTS) == {"gravity", "clamp_slip", "viscoelastic", "compressibility",
                            "actuator_error", "actuator_offset", "membrane_offset",
                            "camera_time_offset", "pin_misplaced"}
    from data_synth.truth import effect_parameters

    sc = scene_from_name("experiment-beam", {}, {"actuator_offset": -1.0})
    assert effect_parameters(sc) == {"lift_offset": -1.0}
    assert all(e.default != 0 for e in EFFECTS.values())


def test_scene_overrides_by_dotted_path_with_type_checks():
    sc = scene_from_name("experiment-beam", {"load.amplitude_mm": 20, "fps": 60,
                                             "geometry.length_mm": 120.0,
                                             "cameras.dist_left": [0, 0, 0, 0, 0]})
    assert sc.load.amplitude_mm == 20.0 and sc.fps == 60.0 and sc.geometry.length_mm == 120
    assert sc.cameras.dist_left == (0, 0, 0, 0, 0)
    assert parse_value("1e5") == 1e5 and parse_value("[1, 2]") == [1, 2]
    assert parse_value("linear") == "linear"
    for bad in ({"load.nope": 1}, {"fps": "fast"}, {"geometry.length_mm": -5},
                {"board.n_views": 2.5}, {"stiff_box.x_min_mm": 3}):
        with pytest.raises(InputError):
            scene_from_name("experiment-beam", bad)
    with pytest.raises(InputError):
        scene_from_name("no-such-scene")


def test_the_two_scenes_match_the_spec():
    e = scene_from_name("experiment-beam")
    g = e.geometry
    assert (g.length_mm, g.width_mm, g.thickness_mm) == (100, 25, 3)
    P = e.pins.array()
    assert len(P) == 19
    assert np.allclose(np.diff(P[:, 0]), np.diff(P[:, 0])[0])      # evenly spaced
    assert np.allclose(P[:, 1], P[0, 1]) and P[0, 1] < 5            # along one long edge
    assert np.allclose(P[:, 2], g.thickness_mm)                      # on the top face
    assert e.membrane is not None and (e.membrane.length_mm, e.membrane.width_mm) == (40, 25)
    assert e.materials.E_b_pa == 4e5 and e.materials.E_a_pa == 1.2e8
    assert len(e.rig.clamps) == 2 and all(c.moves == "fixed" for c in e.rig.clamps)
    assert e.rig.pusher.center_x_mm == 50 and e.load.amplitude_mm == 30
    assert scene_from_name("experiment-beam", membrane=False).membrane is None
    p = scene_from_name("paper-beam", stiff_box=True)
    assert (p.geometry.length_mm, p.geometry.width_mm, p.geometry.thickness_mm) == (50, 25, 3)
    assert (p.stiff_box.x_min_mm, p.stiff_box.x_max_mm) == (30, 50)
    assert [c.moves for c in p.rig.clamps] == ["fixed", "lift"]


def test_load_history_lifts_holds_and_returns():
    sc = scene_from_name("experiment-beam", {"load.rest_before_s": 0.5})
    L = sc.load
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5])
    lift = L.lift_mm(t)
    assert np.allclose(lift, [0, 0, 15, 30, 30, 30, 15, 0])        # smoothstep midpoints
    tt = np.linspace(0.5, 1.5, 101)
    assert np.all(np.diff(L.lift_mm(tt)) >= 0)
    assert sc.n_frames == round(3.5 * 30) and np.allclose(np.diff(sc.times), 1 / 30)
    lin = scene_from_name("experiment-beam", {"load.shape": "linear"}).load
    assert np.isclose(lin.lift_mm(0.25), 7.5)


def test_stereo_rig_is_realistic_and_sees_the_whole_motion():
    sc = scene_from_name("experiment-beam")
    left, right = sc.build_cameras()
    target = sc.default_target()
    assert left.size == (1280, 800) and abs(left.K[0, 0] - 1400) < 1
    assert abs(np.linalg.norm((left.center + right.center) / 2 - target) - 350) < 1
    assert abs(np.linalg.norm(left.center - right.center) - 120) < 1
    axes = [c.R[2] for c in (left, right)]
    toe_in = np.degrees(np.arccos(axes[0] @ axes[1]))
    assert 5 < toe_in < 30                       # converging, not parallel
    assert not np.allclose(left.dist, right.dist) and np.abs(left.dist).max() > 0.05
    truth = kinematic_truth(sc)
    for cam in (left, right):
        uv = cam.project(truth.points.reshape(-1, 3))
        assert np.all(uv > 20) and np.all(uv < np.array(cam.size) - 20)


def test_kinematic_truth_respects_the_clamps_and_the_lift():
    sc = scene_from_name("experiment-beam")
    tr = kinematic_truth(sc)
    F = sc.n_frames
    assert tr.points.shape[0] == F and tr.pins.shape == (F, 19, 3)
    held = (tr.X_ref[:, 0] <= 10) | (tr.X_ref[:, 0] >= 90)
    assert np.abs(tr.points[:, held] - tr.X_ref[held]).max() < 1e-12
    peak = int(np.argmax(tr.lift_mm))
    mid = np.argmin(np.abs(tr.X_ref[:, 0] - 50) + np.abs(tr.X_ref[:, 2]))
    assert np.isclose(tr.points[peak, mid, 2] - tr.X_ref[mid, 2], 30.0, atol=1e-9)
    assert np.allclose(np.linalg.norm(tr.pin_normals, axis=-1), 1)
    assert np.all(tr.pin_normals[..., 2] > 0.5)
    # pins are material points: frame 0 (no lift) puts them at their material coordinates
    assert np.allclose(tr.pins[0], sc.pins.array())


def test_kinematic_effects_change_the_truth_by_their_stated_amount():
    base = kinematic_truth(scene_from_name("experiment-beam"))
    same = kinematic_truth(scene_from_name("experiment-beam", effects=parse_effects(["none"])))
    assert np.array_equal(base.pins, same.pins)                      # "none": exactly zero
    act = kinematic_truth(scene_from_name("experiment-beam",
                                          effects={"actuator_error": 0.05}))
    assert np.allclose(act.lift_mm, 1.05 * base.lift_mm)
    assert np.isclose(np.abs(act.pins - base.pins)[..., 2].max(), 0.05 * 30, rtol=0.05)
    slip = kinematic_truth(scene_from_name("experiment-beam", effects={"clamp_slip": 0.8}))
    assert 0.3 < np.abs(slip.pins - base.pins).max() < 3.0
    with pytest.raises(InputError):
        kinematic_truth(scene_from_name("experiment-beam", effects={"gravity": 1.0}))


def test_the_truth_element_can_be_chosen_and_a_bad_one_is_refused():
    """``--set truth_element=hex8i``: the FE truth is solved on hex8 with incompatible
    modes (a truth that converges faster across a wide beam's width)."""
    from data_synth.scenes import apply_overrides
    from data_synth.truth import problem_from_scene

    scene = scene_from_name("experiment-beam")
    assert problem_from_scene(scene).element == "hex8"
    assert problem_from_scene(apply_overrides(scene, {"truth_element": "hex8i"})).element \
        == "hex8i"
    with pytest.raises(InputError, match="element 'hex27': use one of hex8, hex8i"):
        problem_from_scene(apply_overrides(scene, {"truth_element": "hex27"}))
