"""Benchmark: the diagnosis matrix on rendered recordings of the experiment beam.

Every case goes through the whole pipeline: data_synth renders a stereo recording from an
FE truth on a finer mesh than the inversion's, with one concealed effect (or none), the
experiment file silent about it; then ``softscope.pipeline.run``: tracking, inversion of
(E_b, E_a) with the load cell, diagnosis. One calibration (rendered with the first case,
same rig for all) serves every case.

Cases: each library effect (gravity, clamp_slip, viscoelastic, compressibility,
actuator_error, membrane_offset, camera_time_offset) at its default magnitude, controls
(no effect) over seeds and a noisier sensor, and the out-of-library pin glued 1 mm off
(``pin_misplaced``, with the pin_offset candidate excluded).

For each case: the verdict, the effect named first, its magnitude against the truth,
chi2/dof before and after, and the error of E_a/E_b (and E_b) before and after.

    python3 benchmarks/diagnosis.py                 # the whole matrix, seed 0 (+ controls)
    python3 benchmarks/diagnosis.py --quick         # gravity, one control, the glued pin
    python3 benchmarks/diagnosis.py --seeds 0 1 --keep /tmp/diag-bench
    python3 benchmarks/diagnosis.py --keep /tmp/diag-bench --rediagnose   # diagnosis only

The last line: ``diagnosis: named_first=<k>/<n> false_alarms=<k>/<m>
chi2_after_median=<x>``.
"""

from __future__ import annotations

import os as _os
import sys as _sys

# the project root first: benchmarks/calibration.py, tracking.py and inversion.py would
# otherwise shadow the packages of the same names
_sys.path.insert(0, _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__))))

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from softscope.commands.demo import DEMO_MESH  # noqa: E402

#: how each effect's magnitude reads off the diagnosis (effect -> (parameter, truth value
#: from the scene's magnitude m and the truth's parameters))
MAGNITUDE = {
    "gravity": ("density", lambda m, tp: tp["density"]),
    "clamp_slip": ("clamp_slip", lambda m, tp: m),
    "viscoelastic": ("visco_g", lambda m, tp: m / (1 - m)),
    "compressibility": ("nu", lambda m, tp: m),
    "actuator_error": ("lift_scale", lambda m, tp: 1 + m),
    "membrane_offset": ("membrane_dz", lambda m, tp: m),
    "camera_time_offset": ("camera_dt", lambda m, tp: m),
}

#: cheap but honest settings: fewer frames and calibration views, the inversion on its
#: default mesh, the truth on a finer one
#: the truth on 400 x 10 x 4: the FE solution converges at first order along x here (clamp
#: edges, the membrane's ends): the scene's 100 x 10 x 4 is 0.075 mm rms from it, 200 x 10 x
#: 4 0.026 mm, against 0.02 mm of tracking noise. On the coarser truth every row's E_a/E_b
#: came out 4-6 % high, controls included (the inversion's corrected model aims at the
#: converged answer, which that truth is not); on 400 x 10 x 4 the control's is +1.2 %
TRUTH_MESH = (400, 10, 4)
#: the inversion's mesh, pinned to the one every recorded matrix used: the demo's (the
#: membrane beam's default until session 5, now 100 x 8 x 3, whose refinements would make
#: the matrix about three times slower)
INV_MESH = tuple(DEMO_MESH)
SCENE_SET = {"fps": 10.0, "board.n_views": 10, "truth_mesh": list(TRUTH_MESH)}


def render(out: Path, effects: dict[str, float], seed: int, *, calibration: bool,
           read_noise: float = 0.8, supersample: int = 2,
           scene_set: dict[str, Any] | None = None) -> Path:
    """Render one recording (reused when its settings stamp matches); the experiment file
    gets an ``[inversion]`` / ``[diagnosis]`` table later through the run's arguments."""
    from data_synth.dataset import write_dataset
    from data_synth.render import RenderSettings
    from data_synth.scenes import scene_from_name

    settings = {"effects": effects, "seed": seed, "calibration": calibration,
                "read_noise": read_noise, "supersample": supersample,
                "set": scene_set or SCENE_SET}
    stamp = out / "bench_settings.json"
    if stamp.exists() and (out / "truth.json").exists():
        if json.loads(stamp.read_text()) == settings:
            return out / "experiment.toml"
    scene = scene_from_name("experiment-beam", dict(scene_set or SCENE_SET), effects)
    write_dataset(scene, out, truth_model="fem", seed=seed, calibration=calibration,
                  settings=RenderSettings(supersample=supersample, read_noise_dn=read_noise),
                  calib_options={"supersample": supersample})
    stamp.write_text(json.dumps(settings))
    return out / "experiment.toml"


def run_case(work: Path, name: str, effects: dict[str, float], seed: int, calib: Path | None,
             *, exclude: tuple[str, ...] = (), read_noise: float = 0.8, budget: int = 40,
             workers: int = 2, mesh=INV_MESH, levels: int = 32, say=print,
             rediagnose: bool = False) -> dict[str, Any]:
    """Render (if needed) and run one case; returns its row of the table. ``rediagnose``:
    keep the case's run folder (calibration, tracking, inversion cached) and redo only the
    diagnosis (and what follows it)."""
    from softscope.pipeline import run

    t0 = time.time()
    data = work / name / "data"
    exp = render(data, effects, seed, calibration=calib is None, read_noise=read_noise)
    t_synth = time.time() - t0
    kw: dict[str, Any] = {}
    if calib is None:
        kw = {"calib_left": data / "calib" / "left", "calib_right": data / "calib" / "right",
              "board": data / "calib" / "board.json"}
    else:
        kw = {"calib": calib}
    t1 = time.time()
    # a fresh run folder: the recording is reused, the run is not (a stale inversion
    # journal from other code would be refused)
    if not (rediagnose and (work / name / "run" / "invert" / "result.json").exists()):
        shutil.rmtree(work / name / "run", ignore_errors=True)
    res = run(exp, out=work / name / "run", workers=workers, budget=budget, seed=0,
              mesh=mesh, levels=levels, diagnose=True, exclude=exclude, report=False,
              rerun=False, truth=data / "truth.json",
              redo=("diagnose",) if rediagnose else (), **kw)
    t_run = time.time() - t1
    diag = json.loads((work / name / "run" / "diagnose" / "diagnosis.json").read_text())
    truth = json.loads((data / "truth.json").read_text())
    tp = truth["params"]
    row = row_of(name, effects, diag, tp)
    row.update(synth_s=t_synth, run_s=t_run,
               stages={k: v.get("wall_s") for k, v in res.stages.items()},
               calib=str(res.out / "calibrate" / "calib.json") if calib is None else str(calib))
    return row


def row_of(name: str, effects: dict[str, float], diag: dict[str, Any], tp: dict[str, Any]
           ) -> dict[str, Any]:
    """The table row of a finished case (diagnosis.json against truth.json's parameters)."""
    found = [f["effect"] for f in diag["found"]]
    eff = next(iter(effects), None)
    row: dict[str, Any] = {
        "case": name, "effect": eff, "verdict": diag["verdict"], "found": found,
        "chi2_before": diag["chi2_before"] / max(diag["dof_before"], 1),
        "chi2_after": diag["chi2_after"] / max(diag["dof_after"], 1),
        "fe_solves": diag.get("fe_solves"), "diag_s": diag.get("timing_s", {}).get("total"),
        "message": diag["message"], "pins": diag["location"].get("pins")}
    ratio_t = tp["E_a"] / tp["E_b"]
    for k in ("before", "after"):
        m = diag["moduli"][k]
        row[f"ratio_err_{k}"] = m["E_a"] / m["E_b"] / ratio_t - 1
        row[f"E_b_err_{k}"] = m["E_b"] / tp["E_b"] - 1
    wo = diag["moduli"].get("without_pins")
    if wo:
        row["ratio_err_without_pins"] = wo["E_a"] / wo["E_b"] / ratio_t - 1
    row["named_first"] = bool(found) and eff in MAGNITUDE and found[0] == eff
    if eff in MAGNITUDE and row["named_first"]:
        par, truth_of = MAGNITUDE[eff]
        got = diag["found"][0]["values"][par]
        want = truth_of(effects[eff], tp)
        row["magnitude"] = got
        row["magnitude_truth"] = want
        null = {"nu": 0.5, "lift_scale": 1.0}.get(par, 0.0)
        row["magnitude_err"] = (got - null) / (want - null) - 1
    return row


def matrix(seeds: list[int], quick: bool) -> list[tuple[str, dict[str, float], int, dict]]:
    from data_synth.scenes import EFFECTS

    cases: list[tuple[str, dict[str, float], int, dict]] = []
    for s in seeds:
        # gravity first (its recording carries the calibration), then the controls (a false
        # alarm shows early), then the other effects
        cases.append((f"gravity-s{s}", {"gravity": EFFECTS["gravity"].default}, s, {}))
        cases.append((f"control-s{s}", {}, s, {}))
        if not quick:
            cases.append((f"control-s{s + 100}", {}, s + 100, {}))
            cases.append((f"control-noisy-s{s}", {}, s, {"read_noise": 2.5}))
            for e in ("camera_time_offset", "clamp_slip", "actuator_error",
                      "membrane_offset"):
                cases.append((f"{e}-s{s}", {e: EFFECTS[e].default}, s, {}))
        cases.append((f"pin_misplaced-s{s}", {"pin_misplaced": 1.0}, s,
                      {"exclude": ("pin_offset",)}))
        if not quick:
            # the slow ones last (the viscoelastic truth and model are rate-dependent)
            for e in ("compressibility", "viscoelastic"):
                cases.append((f"{e}-s{s}", {e: EFFECTS[e].default}, s, {}))
    return cases


def table(rows: list[dict[str, Any]]) -> str:
    head = (f"{'case':26s} {'verdict':17s} {'named first':18s} {'magnitude (truth)':22s} "
            f"{'chi2/dof before->after':24s} {'E_a/E_b err before->after':26s} {'s':>5s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        mag = (f"{r['magnitude']:.4g} ({r['magnitude_truth']:.4g})" if "magnitude" in r
               else "-")
        first = r["found"][0] if r["found"] else "-"
        lines.append(
            f"{r['case']:26s} {r['verdict']:17s} {first:18s} {mag:22s} "
            f"{r['chi2_before']:9.3g} -> {r['chi2_after']:<10.3g} "
            f"{100 * r['ratio_err_before']:+7.1f}% -> {100 * r['ratio_err_after']:+7.1f}%"
            f"       {r.get('diag_s') or 0:5.0f}")
    return "\n".join(lines)


def summary_line(rows: list[dict[str, Any]]) -> str:
    eff = [r for r in rows if r["effect"] in MAGNITUDE]
    ctl = [r for r in rows if r["effect"] is None]
    named = sum(r["named_first"] for r in eff)
    false = sum(r["verdict"] != "adequate" for r in ctl)
    med = float(np.median([r["chi2_after"] for r in rows])) if rows else float("nan")
    return (f"diagnosis: named_first={named}/{len(eff)} false_alarms={false}/{len(ctl)} "
            f"chi2_after_median={med:.3g}")


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--quick", action="store_true",
                    help="gravity, one control and the glued pin only")
    ap.add_argument("--keep", metavar="DIR", help="work here and keep the recordings/runs "
                    "(a second run reuses them)")
    ap.add_argument("--only", nargs="*", help="run only the cases whose name starts so")
    ap.add_argument("--budget", type=int, default=40, help="inversion budget per case")
    ap.add_argument("--levels", type=int, default=32, help="inversion lift levels")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    ap.add_argument("--rediagnose", action="store_true",
                    help="with --keep: reuse each case's calibration, tracking and inversion "
                         "and redo only its diagnosis (after a change to the diagnosis)")
    ap.add_argument("--report", nargs="+", metavar="JSON",
                    help="print the table and last line of rows written by --json (several "
                         "files: their rows in order, a later row replacing an earlier one "
                         "of the same case), run nothing")
    args = ap.parse_args(argv)
    if args.report:
        by_case: dict[str, dict[str, Any]] = {}
        for f in args.report:
            for r in json.loads(Path(f).read_text()):
                by_case[r["case"]] = r
        rows = list(by_case.values())
        print(table(rows))
        print(summary_line(rows))
        return rows
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="diag-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    calib = None
    cases = matrix(args.seeds, args.quick)
    if args.only:
        cases = [c for c in cases if any(c[0].startswith(o) for o in args.only)] or cases[:0]
    try:
        for name, effects, seed, extra in cases:
            t0 = time.time()
            try:
                row = run_case(work, name, effects, seed, calib, budget=args.budget,
                               workers=args.workers, levels=args.levels,
                               rediagnose=args.rediagnose, **extra)
            except Exception as exc:  # noqa: BLE001 - a failed case is a row, not the end
                print(f"{name}: FAILED: {type(exc).__name__}: {exc}", flush=True)
                continue
            if calib is None:
                calib = Path(row["calib"])
            rows.append(row)
            if args.json:  # as we go: a long matrix interrupted keeps its rows
                Path(args.json).write_text(json.dumps(rows, indent=2, default=str))
            print(f"{name}: {row['verdict']}, found {row['found']}, chi2/dof "
                  f"{row['chi2_before']:.3g} -> {row['chi2_after']:.3g} "
                  f"({time.time() - t0:.0f} s)", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print()
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2, default=str))
    print(summary_line(rows))
    return rows


if __name__ == "__main__":
    main()
