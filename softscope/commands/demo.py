"""``softscope demo``: the whole product on built-in data, in a few minutes.

It renders a stereo recording of the experiment beam (100 x 25 x 3 mm silicone, both ends
clamped, lifted 30 mm in the middle by a pusher, a stiff membrane under the middle 40 mm)
with data_synth, from an FE truth computed on a finer mesh than the inversion's, with a
physical effect the experiment file does not mention (gravity by default), and runs
``softscope run`` on it: calibration from the rendered board images, pin tracking,
triangulation, the inversion of the moduli, the diagnosis that names the missing physics,
adds it and refits. It prints the answer next to the truth.

Everything lands in ``--out`` (default ``./softscope-demo``): ``data/`` (the recording),
``run/`` (the run folder: ``result.json``, ``report.html``, ``run.rrd``). Both are cached:
a second ``softscope demo`` reuses them (``--redo all`` recomputes the run).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from softscope.errors import InputError

NAME = "demo"
HELP = "render a recording with a concealed effect and run the whole pipeline on it"
EXAMPLES = """
softscope demo                          # gravity concealed; writes ./softscope-demo
softscope demo --effect clamp_slip      # another concealed effect (softscope synth --list-effects)
softscope demo --effect none            # a control: the diagnosis should find nothing
softscope demo --out /tmp/demo --json
"""

#: The demo's recording: shorter and with fewer calibration views than the synth default,
#: so the whole demo stays within a few minutes on two cores.
DEMO_SET = {"fps": 15.0, "board.n_views": 12}
#: the demo's inversion mesh, pinned: the membrane beam's default became 100 x 8 x 3 (the
#: six-parameter membrane case needs the width resolved), and the diagnosis's refinements
#: of that (200 x 8 x 3, 100 x 16 x 6) would triple the demo's time; the demo's story,
#: gravity named and E_b / E_a corrected, was measured on this one (docs/diagnosis.md)
DEMO_MESH = [100, 6, 2]
DEMO_BUDGET = 40


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="softscope-demo", metavar="DIR",
                   help="where the recording and the run go (default ./softscope-demo)")
    p.add_argument("--effect", default="gravity", metavar="NAME[=VALUE]",
                   help="the concealed effect (default gravity; 'none' for a control)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the recording")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="local worker processes for the simulations (default 2)")
    p.add_argument("--budget", type=int, default=DEMO_BUDGET, metavar="N",
                   help=f"simulations of the inversion (default {DEMO_BUDGET})")
    p.add_argument("--redo", action="append", default=[], metavar="STAGE",
                   help="recompute a stage of the run (or all)")
    p.add_argument("--no-rerun", action="store_true", help="do not write run.rrd")


def make_recording(out: str | Path, effect: str = "gravity", seed: int = 0,
                   budget: int = DEMO_BUDGET, progress: Any = None, info: Any = None, *,
                   scene_set: dict[str, Any] | None = None, inversion: dict[str, Any] | None
                   = None, diagnosis: dict[str, Any] | None = None, supersample: int = 3,
                   mp4: bool = True) -> Path:
    """Render the demo recording into ``out`` (reused when it exists with the same
    settings) and return its experiment file.

    ``scene_set`` overrides scene fields (as ``softscope synth --set``; default
    :data:`DEMO_SET`), ``inversion`` adds to the experiment file's ``[inversion]`` table
    (e.g. ``{"mesh": [20, 3, 2], "levels": 8}`` for a quick test run), ``diagnosis`` to
    its ``[diagnosis]`` table."""
    import tomllib

    import tomli_w

    from data_synth.dataset import write_dataset
    from data_synth.scenes import parse_effects, scene_from_name

    out = Path(out)
    effects = parse_effects([effect])
    scene_set = dict(DEMO_SET if scene_set is None else scene_set)
    inv = {"budget": int(budget), "workers": 2, "seed": 0, "mesh": list(DEMO_MESH),
           **(inversion or {})}
    dia = {"enabled": True, "alpha": 0.01, **(diagnosis or {})}
    settings = {"effects": effects, "seed": seed, "set": scene_set, "inversion": inv,
                "diagnosis": dia,
                "supersample": supersample, "mp4": mp4, "format": 2}
    stamp = out / "demo_settings.json"
    exp = out / "experiment.toml"
    if stamp.exists() and exp.exists() and (out / "truth.json").exists():
        try:
            if json.loads(stamp.read_text()) == settings:
                return exp
        except (OSError, json.JSONDecodeError):
            pass
    if info:
        info(f"[synth] rendering the experiment beam, concealed effect: "
             f"{', '.join(f'{k}={v:g}' for k, v in effects.items()) or 'none'} ...")
    t0 = time.time()
    from data_synth.render import RenderSettings

    scene = scene_from_name("experiment-beam", scene_set, effects)
    write_dataset(scene, out, truth_model="fem", seed=seed, mp4=mp4,
                  settings=RenderSettings(supersample=supersample),
                  calib_options={} if supersample >= 3 else {"supersample": supersample},
                  progress=(lambda it: progress(it, total=scene.n_frames, desc="synth",
                                                unit="frame")) if progress else None)
    doc = tomllib.loads(exp.read_text())
    doc["inversion"] = inv
    doc["diagnosis"] = dia
    exp.write_text("# the demo's experiment file (written by softscope demo from data_synth's)\n"
                   + tomli_w.dumps(doc))
    stamp.write_text(json.dumps(settings))
    if info:
        info(f"[synth] done in {time.time() - t0:.1f} s")
    return exp


def main(out: str | Path = "softscope-demo", effect: str = "gravity", seed: int = 0,
         workers: int = 2, budget: int = DEMO_BUDGET, redo: tuple[str, ...] = (),
         rerun: bool = True, info: Any = None, progress: Any = None,
         **recording: Any) -> dict[str, Any]:
    """Run the demo; returns the run's result (``result.json``) with the wall times.

    ``recording``: keyword arguments of :func:`make_recording` (scene_set, inversion,
    diagnosis, supersample, mp4)."""
    from softscope.pipeline import run

    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if budget < 5:
        raise InputError(f"--budget must be >= 5, got {budget}")
    t0 = time.time()
    out = Path(out)
    data = out / "data"
    exp = make_recording(data, effect, seed, budget, progress=progress, info=info,
                         **recording)
    t_synth = time.time() - t0
    res = run(exp, out=out / "run", workers=workers, truth=data / "truth.json", redo=redo,
              rerun=rerun, info=info, progress=progress)
    doc = dict(res.result)
    doc["demo"] = {"synth_s": t_synth, "total_s": time.time() - t0, "out": str(out),
                   "effect": effect, "files": res.files}
    return doc


def run(args: argparse.Namespace, ctx: Any) -> int:
    from softscope.errors import InputError

    if args.seed < 0:      # (before the recording is rendered)
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    ctx.info("softscope demo: a rendered stereo recording of a soft beam with a hidden stiff "
             "membrane and a physical effect its experiment file does not mention")
    doc = main(args.out, args.effect, args.seed, args.workers, args.budget,
               tuple(args.redo), rerun=not args.no_rerun, info=ctx.info,
               progress=ctx.progress)
    d = doc["demo"]
    files = "\n".join(f"  {k}: {v}" for k, v in d["files"].items())
    text = (f"{doc.get('summary', '')}\n\nfinished in {d['total_s']:.0f} s (recording "
            f"{d['synth_s']:.0f} s). Outputs:\n{files}\n"
            f"open the recording of every stage with: softscope view {Path(d['out']) / 'run'}")
    ctx.emit(doc, text)
    return 0
