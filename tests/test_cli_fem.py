"""The CLI's shared style on the FE commands: JSON output, files written, exit codes."""

from __future__ import annotations

import json

from softscope.cli import main


def test_solve_writes_pins_mesh_and_summary(tmp_path, capsys):
    rc = main(["solve", "--scene", "paper-beam", "--stiff-box", "--mesh", "10,3,2",
               "--set", "fps=4", "--param", "E_b=1e3", "--param", "E_a=1e6",
               "--out", str(tmp_path), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["parameters"]["E_a"] == 1e6 and res["lift_force_N_at_peak"] > 0
    assert (tmp_path / "mesh.vtu").stat().st_size > 0
    rows = (tmp_path / "pins.csv").read_text().splitlines()
    assert rows[0] == "frame,time_s,pin,x_mm,y_mm,z_mm"
    assert len(rows) == 1 + res["frames"] * 18  # paper beam: 18 pins


def test_user_mistakes_exit_2_with_one_line(capsys):
    assert main(["solve", "--param", "Eb=3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown forward-model parameter 'Eb'" in err[0]
    assert main(["solve", "--mesh", "3,x,2"]) == 2
    assert "NX,NY,NZ" in capsys.readouterr().err
    assert main(["demo", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_list_params_json(capsys):
    assert main(["solve", "--list-params", "--json"]) == 0
    params = json.loads(capsys.readouterr().out)
    assert params["E_b"] == "Pa" and "density" in params and "clamp_slip" in params
