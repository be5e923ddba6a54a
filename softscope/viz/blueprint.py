"""The viewer layout of a softscope recording, built in code.

Tabs: **Run** (both cameras' video with pins, tracks and the final fit reprojected; the 3D
specimen with observed and simulated pins, trajectories, residual arrows and the FE surface;
the BO convergence; the diagnosis), **Residuals** (pin x frame maps before and after the
diagnosis, the 3D residual arrows), **Optimisation** (loss and every parameter per
evaluation), **Calibration** (board images with detected corners, camera frusta, the report).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from softscope.viz import paths


def blueprint(cameras: Sequence[str] = ("left", "right"),
              parameters: Sequence[str] = ()) -> Any:
    """The blueprint for a run with these camera and parameter names."""
    import rerun.blueprint as rrb

    cams = list(cameras) or ["left", "right"]
    cam_views = [rrb.Spatial2DView(origin=paths.camera(c), name=f"camera {c}") for c in cams]
    world = rrb.Spatial3DView(origin=paths.WORLD, name="specimen (mm)",
                              contents=[f"{paths.WORLD}/**"])
    bo = rrb.TimeSeriesView(origin=paths.BO, name="BO: log10 chi2 per evaluation",
                            contents=[f"{paths.BO_LOSS}/**", paths.BO_BEST])
    diag = rrb.TextDocumentView(origin=paths.DIAGNOSIS_SUMMARY, name="diagnosis")
    run_tab = rrb.Horizontal(
        rrb.Vertical(*cam_views, name="cameras"),
        world,
        rrb.Vertical(bo, diag, rrb.TextDocumentView(origin=paths.RUN_SUMMARY, name="run"),
                     row_shares=[2, 2, 1]),
        column_shares=[2, 3, 2], name="Run")

    maps = []
    for fit, label in (("base", "before the diagnosis"), ("final", "after")):
        maps.append(rrb.TensorView(origin=paths.residual_norm_map(fit),
                                   name=f"|residual|/sigma per pin x frame, {label}"))
    for fit, label in (("base", "before"), ("final", "after")):
        maps.append(rrb.TensorView(origin=paths.residual_map(fit),
                                   name=f"residual/sigma (pin, frame, axis), {label}"))
    arrows = rrb.Spatial3DView(
        origin=paths.WORLD, name="residual vectors (observed -> simulated)",
        contents=[paths.OBSERVED_PINS, f"{paths.RESIDUAL_ARROWS}/**",
                  f"{paths.TRAJECTORIES}/**"])
    res_tab = rrb.Horizontal(rrb.Grid(*maps, grid_columns=2), arrows,
                             column_shares=[3, 2], name="Residuals")

    par_views = [rrb.TimeSeriesView(origin=paths.bo_parameter(p), name=p) for p in parameters]
    if not par_views:
        par_views = [rrb.TimeSeriesView(origin=paths.BO_PARAMETERS, name="parameters")]
    opt_tab = rrb.Vertical(
        rrb.TimeSeriesView(origin=paths.BO, name="log10 chi2 (by phase) and best so far",
                           contents=[f"{paths.BO_LOSS}/**", paths.BO_BEST]),
        rrb.Grid(*par_views), row_shares=[1, 1], name="Optimisation")

    cal_views = [rrb.Spatial2DView(origin=paths.calibration_camera(c),
                                   name=f"calibration {c}") for c in cams]
    cal_tab = rrb.Horizontal(
        rrb.Vertical(*cal_views),
        rrb.Spatial3DView(origin=paths.WORLD, name="camera frusta",
                          contents=[f"{paths.CAMERAS}/**", paths.OBSERVED_PINS,
                                    f"{paths.SURFACE}/final"]),
        rrb.TextDocumentView(origin=paths.CALIBRATION_REPORT, name="calibration report"),
        name="Calibration")

    return rrb.Blueprint(rrb.Tabs(run_tab, res_tab, opt_tab, cal_tab, active_tab=0),
                         rrb.TimePanel(timeline=paths.FRAME),
                         collapse_panels=False)


def blueprint_for_run(run_dir: str | Path) -> Any:
    """The blueprint for a run directory: camera names from ``calibrate/calib.json``,
    parameter names from ``invert/result.json`` (defaults when they are missing)."""
    import json

    run_dir = Path(run_dir)
    cams: list[str] = []
    params: list[str] = []
    try:
        cams = [c["name"] for c in json.loads((run_dir / "calibrate" / "calib.json")
                                              .read_text())["cameras"]]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        params = list(json.loads((run_dir / "invert" / "result.json").read_text())
                      ["parameters"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return blueprint(cams or ("left", "right"), params)


def blueprint_for(logged: Any) -> Any:
    """The blueprint for what :func:`softscope.viz.record.log_run` logged."""
    return blueprint(logged.cameras or ("left", "right"), logged.parameters)
