"""The paper's own set-up through the whole product: a rendered recording of the membrane
beam with no load cell (video alone), gravity acting and the experiment file silent about
it, the lift measured from the gripped rest state. Without a force the base model is
invariant to the moduli's common scale, so the base fit's E_b is wherever the search
stopped; the diagnosis must find gravity along that valley at the declared density and
then give E_b and E_a themselves, and say that the lift offset was ruled out."""

from __future__ import annotations

import json

import pytest

from _run_fixture import CANDIDATES, INV_MESH, LEVELS, OVERRIDES

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from inversion.diagnose import library
    from softscope.commands.demo import main

    out = tmp_path_factory.mktemp("no_load_cell")
    exclude = [c.name for c in library() if c.name not in CANDIDATES]
    main(out, effect="gravity", seed=0, workers=1, budget=10,
         scene_set=dict(OVERRIDES, load_cell=False, lift_reference="gripped_rest"),
         supersample=2, mp4=False, rerun=False,
         inversion={"mesh": list(INV_MESH), "levels": LEVELS, "batch": 5, "workers": 1},
         diagnosis={"exclude": exclude})
    return out


def test_the_recording_has_no_force_and_says_how_the_lift_is_referenced(run):
    from softscope.experiment import load_experiment

    exp = load_experiment(run / "data" / "experiment.toml")
    assert exp.observations.force_csv is None and not (run / "data" / "force.csv").exists()
    assert exp.load.lift_reference == "gripped_rest"


def test_gravity_at_the_declared_density_fixes_the_moduli(run):
    res = json.loads((run / "run" / "result.json").read_text())
    dia = res["diagnosis"]
    assert dia["tests"]["scale_invariance"]["holds"] is True
    assert dia["found"][0]["effect"] == "gravity", dia["message"]
    assert dia["found"][0]["declared_used"] == {"density": 1030.0}
    assert any("lift_offset ruled out" in n for n in dia["notes"])
    p, truth = res["parameters"], res["truth"]["parameters"]
    for k in ("E_b", "E_a"):
        assert p[k]["status"] == "refitted", p[k]
        assert abs(truth[k]["rel_error"]) < 0.03, (k, truth[k])
        # the refitted model's own sigma, not the base fit's factor or interval
        assert p[k]["sigma"] is not None and "factor" not in p[k] and "interval" not in p[k]
    assert p["density"]["value"] == 1030.0 and "declared" in p["density"]["status"]
