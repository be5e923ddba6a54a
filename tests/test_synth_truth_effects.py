"""Each concealed effect changes the FE truth's pin trajectories by a stated amount, and
``none`` by exactly zero. Needs the lead's FE truth (data_synth.truth.simulate); skipped
until it exists."""

from __future__ import annotations

import numpy as np
import pytest

from data_synth.scenes import EFFECTS, parse_effects, scene_from_name

truth_mod = pytest.importorskip("data_synth.truth")
pytestmark = pytest.mark.slow

# A light scene: coarse truth mesh, 5 fps (15 frames over the 3 s load history).
LIGHT = {"fps": 5.0, "truth_mesh": [40, 4, 2]}

#: minimum change of some pin coordinate over the trajectory (mm) at the default magnitude,
#: with the reason. The lift is displacement-controlled, so pure modulus changes only act
#: through the membrane's contrast; those bounds are small but far above solver noise.
MIN_CHANGE_MM = {
    "gravity": (0.5, "self-weight sag of a 80 mm PDMS span is ~3.6 mm (q L^4 / 384 EI)"),
    "clamp_slip": (0.1, "0.5 mm of slip moves the pins near the clamps by a good part of it"),
    "viscoelastic": (0.01, "relaxation of the matrix against the elastic membrane"),
    "compressibility": (0.01, "nu = 0.45 instead of 0.5 changes the bending/stretching mix"),
    "actuator_error": (0.5, "5 % of a 30 mm lift is 1.5 mm at the centre"),
    "membrane_offset": (0.01, "the stiff layer moves off the bottom fibre"),
}


def _pins(effects):
    scene = scene_from_name("experiment-beam", dict(LIGHT), effects=effects)
    return np.asarray(truth_mod.simulate(scene).pins, float)


@pytest.fixture(scope="module")
def base():
    return _pins({})


def test_none_changes_nothing(base):
    assert np.array_equal(_pins(parse_effects(["none"])), base)


@pytest.mark.parametrize("name", sorted(MIN_CHANGE_MM))
def test_each_effect_changes_the_trajectories(base, name):
    amount, why = MIN_CHANGE_MM[name]
    pins = _pins({name: EFFECTS[name].default})
    assert pins.shape == base.shape
    change = np.abs(pins - base).max()
    assert change > amount, f"{name}: max change {change:.4g} mm <= {amount} mm ({why})"


def test_camera_time_offset_leaves_the_truth_and_moves_the_right_view(base):
    from data_synth.dataset import StereoRenderer

    scene = scene_from_name("experiment-beam", dict(LIGHT),
                            effects={"camera_time_offset": 0.05})
    truth = truth_mod.simulate(scene)
    # the left camera's frames are the same solve (up to the lift levels' spline, which now
    # also spans the late instants)
    assert np.abs(np.asarray(truth.pins, float) - base).max() < 2e-3
    sr = StereoRenderer(scene, truth)
    moved = max(np.abs(sr.state(f, 1)[1] - truth.pins[f]).max() for f in range(len(base)))
    assert moved > 0.5      # 50 ms of a lift rising at up to 45 mm/s
    # the late view is the truth solved at t + dt (the forward model's own time offset on
    # the same mesh), not a chord between frames: at 5 fps a chord is >= 0.05 mm off
    fm = truth_mod.ForwardModel(truth_mod.problem_from_scene(scene))
    want = fm.predict({"time_offset": 0.05})["pins"]
    late = np.stack([sr.state(f, 1)[1] for f in range(len(base))])
    assert np.abs(late - want).max() < 1e-3, np.abs(late - want).max()
    chord = np.stack([_lerp(truth, truth.times[f] + 0.05) for f in range(len(base))])
    assert np.abs(chord - want).max() > 0.05
    assert truth.exact is not None and len(truth.exact.times) == len(base)


def _lerp(truth, t):
    times = np.asarray(truth.times)
    return np.stack([np.interp(t, times, truth.pins[:, p, a]) for p in
                     range(truth.pins.shape[1]) for a in range(3)]).reshape(-1, 3)
