"""The experiment beam from rendered video, as the paper's experiment cases (issue #5).

``softscope synth`` (FE truth on 130 x 10 x 4 hex8 plus the 0.1 mm membrane layer: the
100 x 25 x 3 mm PDMS beam, E_b = 4e5 Pa, clamped over 10 mm at both ends, lifted 30 mm by a
pusher at x = 50 mm, a 40 mm polyimide membrane of E_a = 1.2e8 Pa on the bottom face; the
load cell written as force.csv) -> ``softscope calibrate`` -> ``softscope track`` ->
``softscope invert``, all through the command line. Cheap settings: the ramp up only
(15 frames at 15 fps), 8 calibration views, 2 x 2 supersampling, no MP4.

The inversion runs on the default mesh for a membrane beam, 100 x 8 x 3 cells: 1 mm along
x (the truth: 0.77 mm; its x planes meet the inversion's only every 10 mm), 3.1 mm across
(the truth: 2.5) and 1 mm through the thickness (the truth: 0.75): never the truth's
mesh, nor its planes. The 2.5 mm cells of the plain default (40 x 6 x 4)
are far off on this beam (E_a 34 % low on the noise-free truth; docs/fe_inversion.md), and
E_a is sensitive to the tracking's systematic errors, so the 2 % criterion is about the
whole chain, not only the optimiser.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from softscope.cli import main

pytestmark = pytest.mark.slow   # a rendered FE recording: about 1.5 min alone, 5 under load

#: the truth on 130 cells along x: the scene's default 100 shares every x plane with the
#: inversion's 1 mm cells, a partial inverse crime that flattered the fit (on 100 x 10 x 4
#: the FE solution is 0.075 mm rms from a converged one, first order along x)
TRUTH_MESH = "[130,10,4]"
SYNTH = ["--effect", "none", "--set", "fps=15", "--set", "load.hold_s=0",
         "--set", "load.ramp_down_s=0", "--set", "board.n_views=8", "--supersample", "2",
         "--set", f"truth_mesh={TRUTH_MESH}",
         "--calib-supersample", "2", "--no-mp4", "-q"]


@pytest.fixture(scope="session")
def recording(tmp_path_factory) -> Path:
    """A rendered experiment-beam recording, calibrated and tracked (the user's files)."""
    d = tmp_path_factory.mktemp("experiment_beam")
    data = d / "data"
    assert main(["synth", "--out", str(data), *SYNTH]) == 0
    assert main(["calibrate", "--left", str(data / "calib" / "left"), "--right",
                 str(data / "calib" / "right"), "--board", str(data / "calib" / "board.json"),
                 "--out", str(d / "calib" / "calib.json"), "-q"]) == 0
    assert main(["track", "--experiment", str(data / "experiment.toml"), "--calib",
                 str(d / "calib" / "calib.json"), "--left", str(data / "left.avi"),
                 "--right", str(data / "right.avi"), "--out", str(d / "track"), "-q"]) == 0
    return d


def _truth(recording: Path) -> dict:
    return json.loads((recording / "data" / "truth.json").read_text())


def _invert(recording: Path, out: str, experiment: Path | None = None, *extra: str) -> dict:
    exp = experiment or recording / "data" / "experiment.toml"
    rc = main(["invert", "--experiment", str(exp), "--observed",
               str(recording / "track" / "trajectories.csv"), "--out", str(recording / out),
               "--workers", "2", "-q", *extra])
    assert rc == 0
    return json.loads((recording / out / "result.json").read_text())


def test_the_load_cell_file_is_the_truths_force_with_seeded_noise(recording):
    from data_synth.dataset import LOAD_CELL_SIGMA_N, load_cell_reading

    t = _truth(recording)
    exp = tomllib.loads((recording / "data" / "experiment.toml").read_text())
    assert exp["observations"] == {"force_csv": "force.csv", "force_sigma_n": LOAD_CELL_SIGMA_N}
    rows = np.genfromtxt(recording / "data" / "force.csv", delimiter=",", names=True)
    assert rows.dtype.names == ("frame", "time_s", "force_N", "sigma_N")
    np.testing.assert_allclose(rows["time_s"], exp["load"]["times_s"], atol=1e-6)
    true = np.asarray(t["force_N"])
    # the pusher's reaction grows with the lift to ~13 N; the readings scatter about it
    assert true[0] == pytest.approx(0.0, abs=1e-6) and 10.0 < true.max() < 16.0
    assert np.all(np.diff(true) > 0)
    noise = rows["force_N"] - true
    assert 0.3 * LOAD_CELL_SIGMA_N < noise.std() < 2.5 * LOAD_CELL_SIGMA_N
    np.testing.assert_allclose(rows["force_N"], load_cell_reading(true, t["seed"]), atol=1e-6)
    np.testing.assert_allclose(rows["sigma_N"], LOAD_CELL_SIGMA_N)


def test_moduli_with_the_membrane_known_from_rendered_video(recording):
    """The paper's first experiment case: (E_b, E_a) with the membrane's geometry known;
    the load cell comes from the experiment file ([observations])."""
    t = _truth(recording)
    doc = _invert(recording, "inv2", None, "--budget", "30", "--batch", "4", "--levels", "6")
    assert doc["inputs"]["force_source"].endswith("observations.force_csv")
    assert doc["model"]["mesh"] == [100, 8, 3]   # the membrane beam's default
    # the tracker's roll rule is applied to the simulation too (read from trajectories.npz),
    # with the registration's 6 nuisance parameters profiled out. Measured on the 130-cell
    # truth and the 100 x 8 x 3 mesh: E_b -0.97 %, E_a +1.55 %, reduced chi2 1.48, 28
    # simulations. (Before session 5, a 100-cell truth and 100 x 6 x 2: E_b -0.13 %, E_a
    # -1.7 %, reduced chi2 2.1; E_a -2.1 % with 16 lift levels: docs/fe_inversion.md.)
    assert doc["model"]["frame"]["rule"] == "actuator-roll", doc["model"]["frame"]
    assert doc["evaluations"] <= 30
    par = doc["parameters"]
    for n in ("E_b", "E_a"):
        assert par[n]["status"] == "identified", (n, par[n])
        assert abs(par[n]["value"] / t["params"][n] - 1) < 0.02, (n, par[n]["value"])
    assert "E_b" in doc["summary"] and "identified" in doc["summary"]


def _doc(recording: Path) -> dict:
    return tomllib.loads((recording / "data" / "experiment.toml").read_text())


@pytest.mark.parametrize("edit, needles", [
    (lambda d: d["observations"].pop("force_csv"),
     ["observations: force_sigma_n is given but force_csv is not"]),
    (lambda d: d["observations"].update(force_sigma_n=-1.0),
     ["observations.force_sigma_n", "greater than 0"]),
    (lambda d: d["observations"].update(force_file="x.csv"),
     ["observations.force_file: unknown key"]),
    (lambda d: d.update(constraints=["E_a > E_c"]),
     ["constraints[0]", "'E_c' is not a parameter", "E_b, E_a"]),
    (lambda d: d.update(constraints=["E_a * E_b > 1"]), ["constraints[0]", "not linear"]),
    (lambda d: d.update(constraints=["E_a < 0.5 * E_b"]), ["constraints[0]", "exclude"]),
])
def test_observations_and_constraints_in_the_experiment_file_are_validated(recording, edit,
                                                                           needles):
    from softscope.errors import InputError
    from softscope.experiment import parse_experiment

    d = _doc(recording)
    edit(d)
    with pytest.raises(InputError) as e:
        parse_experiment(d, "exp.toml")
    for n in needles:
        assert n in str(e.value), str(e.value)
    d = _doc(recording)
    d["constraints"] = ["E_a > 10 * E_b"]      # the membrane is the stiffer material
    sp = parse_experiment(d, "exp.toml").space()
    assert [c.text for c in sp.constraints] == ["E_a > 10 * E_b"]


def test_invert_names_a_missing_load_cell_file(recording, tmp_path, capsys):
    import tomli_w

    d = _doc(recording)
    d["observations"]["force_csv"] = "no_such_force.csv"
    exp = tmp_path / "exp.toml"
    exp.write_text(tomli_w.dumps(d))
    rc = main(["invert", "--experiment", str(exp), "--observed",
               str(recording / "track" / "trajectories.csv"), "--out", str(tmp_path / "inv")])
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert rc == 2
    assert last.startswith("softscope invert: error: ") and str(exp) in last
    assert "observations.force_csv" in last and "no_such_force.csv not found" in last
