"""A gripped cross-section (the paper's actuator clamped around the beam's centre) in the
experiment file: it reaches the FE problem as the nodes of one plane, the tracker takes
the actuator from it, and an empty clamp interval inside the specimen is refused instead
of silently becoming an end-face clamp."""

from __future__ import annotations

import numpy as np
import pytest

from fem.forward import ForwardModel, Support
from softscope.errors import InputError
from softscope.experiment import parse_experiment
from tracking.experiment import ExperimentInfo


def _doc(bcs, **load):
    t = np.linspace(0.0, 1.0, 5)
    return {
        "specimen": {"length_mm": 40.0, "width_mm": 10.0, "thickness_mm": 2.0},
        "pins": {"count": 5, "first_x_mm": 10.0, "spacing_mm": 5.0, "y_mm": 0.0,
                 "z_mm": 1.0},
        "boundary_conditions": bcs,
        "load": {"times_s": t.tolist(), "lift_mm": (4.0 * t).tolist(), **load},
        "unknowns": [{"name": "E_b", "unit": "Pa", "low": 1e3, "high": 1e6,
                      "scale": "log"}],
    }


ENDS = [{"type": "clamp", "x_min_mm": 0.0, "x_max_mm": 0.0},
        {"type": "clamp", "x_min_mm": 40.0, "x_max_mm": 40.0}]


def test_an_empty_clamp_interval_inside_the_specimen_is_refused():
    doc = _doc(ENDS[:1] + [{"type": "clamp", "x_min_mm": 20.0, "x_max_mm": 20.0,
                            "motion": "lift"}])
    with pytest.raises(InputError) as e:
        parse_experiment(doc, "exp.toml")
    msg = str(e.value)
    assert "exp.toml: boundary_conditions[1]" in msg and 'type = "grip", x_mm = 20' in msg


def test_a_grip_lifts_every_node_of_its_cross_section():
    exp = parse_experiment(_doc(ENDS + [{"type": "grip", "x_mm": 20.0}]))
    sup, lifted = exp.supports()
    assert sup[lifted] == Support("lift", 20.0, 20.0, "section", hold_xy=True)
    assert exp.actuator_x == 20.0
    info = ExperimentInfo.from_experiment(exp)
    assert info.actuator_x == 20.0 and info.clamp_x == (0.0, 40.0)
    prob = exp.to_problem(mesh=(7, 2, 2), levels=3)   # 7 cells: x = 20 is no plane of it
    fm = ForwardModel(prob)
    nodes = fm._support_nodes(sup[lifted])
    pts = fm.mesh().points
    assert np.allclose(pts[nodes, 0], 20.0)
    # the whole section: every (y, z) node position of the mesh at that plane
    assert len(nodes) == len(np.unique(pts[:, 1:].round(9), axis=0))
    out = fm({"E_b": 1e4})
    # the middle pin sits on the gripped section: it rises with the lift, x and y held
    mid = out["pins"][:, 2]
    np.testing.assert_allclose(mid[:, 2] - 1.0, 4.0 * np.linspace(0, 1, 5), atol=1e-6)
    np.testing.assert_allclose(mid[:, :2], [[20.0, 0.0]] * 5, atol=1e-6)


def test_a_fixed_grip_holds_and_counts_as_a_support_for_the_registration():
    exp = parse_experiment(_doc([{"type": "grip", "x_mm": 2.0, "length_mm": 4.0,
                                  "motion": "fixed"},
                                 {"type": "clamp", "x_min_mm": 30.0, "x_max_mm": 40.0,
                                  "motion": "lift"}]))
    assert exp.fixed_supports_x == (4.0,)
    assert exp.actuator_x == 35.0


def test_one_actuator_only_and_the_lift_reference():
    with pytest.raises(InputError, match="2 supports lift"):
        parse_experiment(_doc(ENDS + [{"type": "grip", "x_mm": 20.0},
                                      {"type": "grip", "x_mm": 10.0}]))
    exp = parse_experiment(_doc(ENDS + [{"type": "grip", "x_mm": 20.0}],
                                lift_reference="gripped_rest"))
    assert exp.load.lift_reference == "gripped_rest"
    assert parse_experiment(_doc(ENDS + [{"type": "grip", "x_mm": 20.0}])
                            ).load.lift_reference == "unstated"
    with pytest.raises(InputError, match="load.lift_reference"):
        parse_experiment(_doc(ENDS + [{"type": "grip", "x_mm": 20.0}],
                              lift_reference="sagged"))


def test_init_asks_for_the_lift_reference_and_writes_a_valid_file(tmp_path):
    from softscope.cli import main
    from softscope.commands.init import ask_lift_reference
    from softscope.experiment import load_experiment

    answers = iter(["maybe", "y"])
    assert ask_lift_reference(lambda q: next(answers)) == "gripped_rest"
    assert ask_lift_reference(lambda q: "n") == "nominal"
    assert ask_lift_reference(lambda q: "") == "unstated"
    out = tmp_path / "exp.toml"
    assert main(["init", "--out", str(out), "--lift-reference", "gripped_rest"]) == 0
    assert load_experiment(out).load.lift_reference == "gripped_rest"
    assert main(["init", "--out", str(out), "--force"]) == 0   # no terminal: unstated
    assert load_experiment(out).load.lift_reference == "unstated"
