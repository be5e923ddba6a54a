"""``softscope init``: write a commented experiment-file template to fill in."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from softscope.errors import InputError

NAME = "init"
HELP = "write a commented experiment-file template (experiment.toml)"
EXAMPLES = """
softscope init                       # writes ./experiment.toml
softscope init --out rig/beam.toml
softscope init --out exp.toml --force   # overwrite
"""

#: The template: every table of the experiment file, with units in the key names. It is
#: a valid experiment file as written (the tests load it), describing a 100 x 25 x 3 mm
#: beam clamped at both ends and lifted in the middle.
TEMPLATE = '''\
# softscope experiment file: what you know about the experiment.
# Units are in the key names (mm, s, Pa, kg_m3, N). Relative paths are relative to this file.
# Check it with:  softscope run --experiment THIS_FILE --out RUN_DIR   (errors name the field)

[experiment]
name = "my-beam"
description = "silicone beam clamped at both ends, lifted in the middle by a pusher"

[specimen]                 # a box: x along the length, y across, z up; origin at a corner
length_mm = 100.0
width_mm = 25.0
thickness_mm = 3.0

[material]
model = "neo-hookean"      # or "saint-venant-kirchhoff"
incompressible = true      # false: give poisson_ratio
# poisson_ratio = 0.45
density_kg_m3 = 1030.0     # used when the diagnosis adds gravity

# The pins: a row along x (or material_mm = [[x, y, z], ...] for any layout)
[pins]
count = 19
first_x_mm = 12.105
spacing_mm = 4.2105
y_mm = 2.5
z_mm = 3.0                 # on the top face
radius_mm = 0.9
height_mm = 0.0            # what the cameras track above the surface: a pin head's centre
# names = ["p0", "p1", ...] # optional, one per pin

# Boundary conditions: clamps ("fixed", or "lift" for a lifted end), pushers, and grips
# (an actuator or fixture holding a whole cross-section, e.g. clamped around the centre):
#   [[boundary_conditions]]
#   type = "grip"
#   x_mm = 50.0            # the gripped cross-section (length_mm = 4.0: a slab instead)
#   motion = "lift"        # or "fixed"
# A clamp with x_min_mm = x_max_mm holds an end face (x = 0 or x = length_mm only).
[[boundary_conditions]]
type = "clamp"
x_min_mm = 0.0
x_max_mm = 10.0
motion = "fixed"

[[boundary_conditions]]
type = "clamp"
x_min_mm = 90.0
x_max_mm = 100.0
motion = "fixed"

[[boundary_conditions]]
type = "pusher"
center_x_mm = 50.0
width_x_mm = 6.0
face = "bottom"
motion = "lift"

# The reported load history at the video frames' times: inline, or csv = "load.csv"
# (columns time_s,lift_mm).
[load]
times_s = [0.0, 0.5, 1.0, 1.5, 2.0]
lift_mm = [0.0, 10.0, 20.0, 10.0, 0.0]
# csv = "load.csv"
# What the lift is measured from: "gripped_rest" (from where the actuator took hold of the
# specimen at rest, after any sag: no rest offset possible), "nominal" (from a position set
# before mounting: a rest offset is possible) or "unstated".
lift_reference = "unstated"

[video]                    # or pass --left/--right to softscope run
fps = 30.0
left = "left.mp4"
right = "right.mp4"

[calibration]              # board images to calibrate from, or file = "calib.json"
left_dir = "calib/left"
right_dir = "calib/right"
# file = "calib.json"      # softscope JSON, OpenCV YAML or aniposelib TOML
# baseline_mm = 200.0      # the cameras' distance as measured: checks the calibration's unit

[calibration.board]
type = "charuco"           # or "chessboard" (squares_x/y count squares)
squares_x = 11
squares_y = 8
square_mm = 15.0
marker_mm = 11.0
dictionary = "DICT_5X5_100"

# A region that may hold a hidden stiff part: [membrane] (thin layer on the bottom face)
# or [stiff_box] (x_min_mm, x_max_mm, full section).
[membrane]
length_mm = 40.0
width_mm = 25.0
thickness_mm = 0.1
center_x_mm = 50.0
face = "bottom"

# What to identify: forward-model parameters with search ranges (scale "log" for moduli).
# The membrane's position and extent can be unknowns too: C_x, W_x, C_z, W_z (mm).
[[unknowns]]
name = "E_b"
unit = "Pa"
low = 1.0e4
high = 1.0e7
scale = "log"

[[unknowns]]
name = "E_a"
unit = "Pa"
low = 1.0e6
high = 1.0e10
scale = "log"

# Parameters you know: [[known]] name = "E_b", value = 4e5, unit = "Pa"

# Optional extra observations: a load cell (columns frame,time_s,force_N[,sigma_N]).
# [observations]
# force_csv = "force.csv"
# force_sigma_n = 0.01

[inversion]
budget = 150               # simulations
batch = 10                 # simulations proposed at once
workers = 2                # local processes (a Dask cluster: --scheduler ADDRESS on the
                           # command line; an experiment file cannot name one)
seed = 0
# mesh = [40, 6, 4]        # FE cells (default: about 2.5 mm along x)

[diagnosis]
enabled = true
alpha = 0.01               # false-alarm rate of the "is it only noise?" test
exclude = []               # candidate effects to leave out, e.g. ["compressibility"]
'''


LIFT_REFERENCES = ("gripped_rest", "nominal", "unstated")
QUESTION = ("Is the lift measured from where the actuator took hold of the specimen at rest "
            "(after any sag)? [y = gripped_rest / n = nominal / ? = unstated]: ")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="experiment.toml", metavar="FILE",
                   help="where to write the template (default ./experiment.toml)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    p.add_argument("--lift-reference", choices=LIFT_REFERENCES, metavar="REF",
                   help="what the lift is measured from: gripped_rest (where the actuator "
                        "took hold of the specimen at rest), nominal (a position set before "
                        "mounting) or unstated; asked when omitted on a terminal")


def ask_lift_reference(read=input) -> str:
    """The lift reference from a yes/no question (``read`` is :func:`input`)."""
    for _ in range(3):
        a = read(QUESTION).strip().lower()
        if a in ("y", "yes", "gripped_rest"):
            return "gripped_rest"
        if a in ("n", "no", "nominal"):
            return "nominal"
        if a in ("?", "", "unstated"):
            return "unstated"
    return "unstated"


def write_template(out: str | Path = "experiment.toml", force: bool = False,
                   lift_reference: str = "unstated") -> Path:
    """Write :data:`TEMPLATE` to ``out`` (refuses to overwrite unless ``force``) with the
    load's ``lift_reference``."""
    out = Path(out)
    if lift_reference not in LIFT_REFERENCES:
        raise InputError(f"lift reference must be one of {', '.join(LIFT_REFERENCES)}, got "
                         f"{lift_reference!r}")
    if out.exists() and not force:
        raise InputError(f"{out} exists: pass --force to overwrite it")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(TEMPLATE.replace('lift_reference = "unstated"',
                                        f'lift_reference = "{lift_reference}"'),
                       encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({exc.strerror or exc})") from None
    return out


def run(args: argparse.Namespace, ctx: Any) -> int:
    import sys

    ref = args.lift_reference
    if ref is None:
        ref = ask_lift_reference() if sys.stdin.isatty() else "unstated"
    out = write_template(args.out, args.force, ref)
    ctx.emit({"written": str(out)}, f"wrote {out}: fill it in, then "
             f"softscope run --experiment {out} --out RUN_DIR")
    return 0
