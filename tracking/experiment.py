"""What tracking needs to know about the experiment, read through one small function.

The experiment file (TOML) has a schema of its own, owned elsewhere; tracking reads only a
few facts from it, all through :func:`load_experiment`, so that a schema change touches one
function:

* the pins' material (reference) coordinates, mm, in the specimen frame, and their names;
* where the specimen is clamped (x of each clamped end), for the registration;
* where the actuator acts and along which direction (a unit vector, specimen frame);
* the specimen's width (which side of it the pins are on) and the frame rate if known.

:class:`ExperimentInfo` can also be built directly in Python (tests, notebooks).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softscope.errors import InputError


@dataclass(frozen=True)
class ExperimentInfo:
    """The experiment facts tracking uses.

    Parameters
    ----------
    pins_X : (P, 3) pins' material coordinates in the specimen frame, mm, in their order
        along the edge.
    pin_names : P labels (default ``"pin0" ...``).
    clamp_x : x (mm) of each clamped end, e.g. ``(0.0, 100.0)``; empty if none is known.
    actuator_x : x (mm) where the actuator acts (None if unknown).
    actuator_direction : (3,) unit vector, the actuator's direction of motion for a positive
        lift, specimen frame (default +z).
    width_mm : specimen width along y (None if unknown); tells which side the pins are on.
    fps : frame rate from the experiment file, or None.
    source : the file it came from (for messages).
    """

    pins_X: np.ndarray
    pin_names: tuple[str, ...] = ()
    clamp_x: tuple[float, ...] = ()
    actuator_x: float | None = None
    actuator_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    width_mm: float | None = None
    fps: float | None = None
    source: str = "<python>"

    def __post_init__(self) -> None:
        X = np.asarray(self.pins_X, float)
        if X.ndim != 2 or X.shape[1] != 3 or len(X) < 3:
            raise InputError(f"{self.source}: pins must be a list of at least 3 (x, y, z) "
                             f"material coordinates in mm, got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise InputError(f"{self.source}: pin coordinates contain non-finite values")
        names = tuple(self.pin_names) or tuple(f"pin{i}" for i in range(len(X)))
        if len(names) != len(X):
            raise InputError(f"{self.source}: {len(names)} pin names for {len(X)} pins")
        d = np.asarray(self.actuator_direction, float).reshape(3)
        if np.linalg.norm(d) < 1e-12:
            raise InputError(f"{self.source}: actuator direction is the zero vector")
        X.setflags(write=False)
        object.__setattr__(self, "pins_X", X)
        object.__setattr__(self, "pin_names", names)
        object.__setattr__(self, "clamp_x", tuple(float(c) for c in self.clamp_x))
        object.__setattr__(self, "actuator_direction", d / np.linalg.norm(d))

    @property
    def n_pins(self) -> int:
        return len(self.pins_X)


# --------------------------------------------------------------------------- reading
def _find(d: Any, *names: str) -> Any:
    """First value found under any of ``names`` (dotted paths allowed), depth-first."""
    if not isinstance(d, dict):
        return None
    for name in names:
        cur: Any = d
        for part in name.split("."):
            cur = cur.get(part) if isinstance(cur, dict) else None
            if cur is None:
                break
        if cur is not None:
            return cur
    for v in d.values():
        if isinstance(v, dict):
            hit = _find(v, *names)
            if hit is not None:
                return hit
    return None


def _pins_from(doc: dict[str, Any], src: str) -> tuple[np.ndarray, tuple[str, ...]]:
    pins = _find(doc, "pins")
    names: list[str] = []
    if isinstance(pins, dict):  # [pins] material_mm = [[x, y, z], ...], names = [...]
        names = list(pins.get("names", []) or [])
        coords = None
        for key in ("material_mm", "X_mm", "coordinates_mm", "positions_mm", "xyz_mm",
                    "material_coordinates_mm", "X"):
            if key in pins:
                coords = pins[key]
                break
        if coords is None and all(k in pins for k in ("x_mm", "y_mm", "z_mm")):
            coords = np.stack([np.atleast_1d(pins[k]) for k in ("x_mm", "y_mm", "z_mm")], 1)
        if coords is None:
            raise InputError(f"{src}: [pins] needs 'material_mm' = [[x, y, z], ...] (mm)")
        X = np.asarray(coords, float)
    elif isinstance(pins, list) and pins and isinstance(pins[0], dict):  # [[pins]] tables
        rows = []
        for i, p in enumerate(pins):
            if all(k in p for k in ("x_mm", "y_mm", "z_mm")):
                rows.append([p["x_mm"], p["y_mm"], p["z_mm"]])
            elif "X_mm" in p or "material_mm" in p:
                rows.append(list(p.get("X_mm", p.get("material_mm"))))
            else:
                raise InputError(f"{src}: pins[{i}] lacks x_mm/y_mm/z_mm")
            names.append(str(p.get("name", p.get("id", f"pin{i}"))))
        X = np.asarray(rows, float)
    elif isinstance(pins, list) and pins:
        X = np.asarray(pins, float)
    else:
        raise InputError(f"{src}: no pins found (expected a [pins] table with material_mm)")
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"{src}: pin coordinates must be (x, y, z) triples, got shape {X.shape}")
    return X, tuple(str(n) for n in names)


def load_experiment(path: str | Path) -> ExperimentInfo:
    """Read the facts tracking needs from an experiment TOML file.

    Parameters
    ----------
    path : the experiment file.

    Returns
    -------
    ExperimentInfo

    Raises
    ------
    InputError
        The file is missing, not TOML, or has no usable pin coordinates.
    """
    path = Path(path)
    src = str(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{src}: experiment file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{src}: not a valid TOML file: {exc}") from None
    X, names = _pins_from(doc, src)
    length = _find(doc, "specimen.length_mm", "geometry.length_mm", "length_mm")
    width = _find(doc, "specimen.width_mm", "geometry.width_mm", "width_mm")
    clamp_x = _find(doc, "clamps.x_mm", "clamp_x_mm", "boundary.clamp_x_mm")
    act_x = _find(doc, "actuator.x_mm", "pusher.x_mm", "load.x_mm")
    bcs = doc.get("boundary_conditions")
    if clamp_x is None and isinstance(bcs, list):
        # data_synth's layout: [[boundary_conditions]] type = "clamp" | "pusher", with
        # x_min_mm/x_max_mm, motion = "fixed" | "lift"; the span side of a fixed clamp is
        # where the free specimen starts.
        pushers = [b for b in bcs if isinstance(b, dict) and b.get("type") == "pusher"]
        clamps = [b for b in bcs if isinstance(b, dict) and b.get("type") == "clamp"]
        lifted = [c for c in clamps if c.get("motion") == "lift"]
        if act_x is None and pushers:
            act_x = float(pushers[0].get("center_x_mm"))
        if act_x is None and lifted:
            act_x = float(0.5 * (lifted[0]["x_min_mm"] + lifted[0]["x_max_mm"]))
        centre = act_x if act_x is not None else (float(length) / 2 if length else None)
        clamp_x = []
        for c in clamps:
            if c.get("motion", "fixed") != "fixed":
                continue
            try:
                lo, hi = float(c["x_min_mm"]), float(c["x_max_mm"])
            except (KeyError, TypeError, ValueError):
                raise InputError(f"{src}: a clamp in boundary_conditions lacks numeric "
                                 "x_min_mm / x_max_mm") from None
            clamp_x.append(hi if centre is None or hi <= centre else lo)
    if clamp_x is None:
        clamps = _find(doc, "clamps")
        if isinstance(clamps, list):
            clamp_x = [c.get("x_mm") for c in clamps if isinstance(c, dict) and "x_mm" in c]
        elif isinstance(clamps, str) and length is not None:
            clamp_x = {"both_ends": [0.0, length], "left": [0.0], "x0": [0.0],
                       "right": [length]}.get(clamps)
    if clamp_x is None and length is not None:
        bc = str(_find(doc, "boundary.type", "boundary_conditions.type", "support") or "")
        clamp_x = [0.0, float(length)] if ("both" in bc or not bc) else [0.0]
    if act_x is None and length is not None and clamp_x is not None and len(clamp_x) == 2:
        act_x = float(length) / 2
    act_dir = _find(doc, "actuator.direction", "pusher.direction", "load.direction")
    fps = _find(doc, "video.fps", "recording.fps", "camera.fps", "fps")
    try:
        return ExperimentInfo(
            pins_X=X, pin_names=names, clamp_x=tuple(np.atleast_1d(clamp_x or []).tolist()),
            actuator_x=None if act_x is None else float(act_x),
            actuator_direction=np.asarray(act_dir if act_dir is not None else (0, 0, 1), float),
            width_mm=None if width is None else float(width),
            fps=None if fps is None else float(fps), source=src)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{src}: {exc}") from None
