"""What one frame shows: the specimen's surface, its pins and the rig (clamps, pusher).

The rig is drawn as a real one looks: jaws above and below each clamped interval (or a
block beyond an end face), standing on the table; a pusher rod under the specimen whose
top follows the lift. The fixed parts are features a registration can use, and all of
them occlude.
"""

from __future__ import annotations

import numpy as np

from data_synth.geometry import Discs, TriMesh, box_mesh, orient_outward, surface_mesh
from data_synth.scenes import Scene


def rig_meshes(scene: Scene, lift_mm: float, which: str = "all") -> list[TriMesh]:
    """Clamp and pusher boxes for a lift of ``lift_mm`` (mm), world frame.

    ``which``: ``"all"``, ``"static"`` (the fixed clamps) or ``"moving"`` (lifted clamps,
    the pusher).
    """
    if which not in ("all", "static", "moving"):
        raise ValueError(f"which must be all, static or moving, got {which!r}")
    want_static = which in ("all", "static")
    want_moving = which in ("all", "moving")
    g = scene.geometry
    rig = scene.rig
    L, B, H = g.length_mm, g.width_mm, g.thickness_mm
    ov = rig.jaw_overhang_mm
    jh = rig.jaw_height_mm
    out: list[TriMesh] = []
    for c in scene.rig.clamps:
        if not (want_moving if c.moves == "lift" else want_static):
            continue
        dz = lift_mm if c.moves == "lift" else 0.0
        x0, x1 = c.x_min_mm, c.x_max_mm
        if x1 - x0 <= 1e-9:
            # an end-face clamp: a block beyond the face
            if x0 <= L / 2:
                x0, x1 = x0 - rig.block_length_mm, x0
            else:
                x0, x1 = x1, x1 + rig.block_length_mm
            bottom = rig.table_z_mm if c.moves == "fixed" else -jh
            out.append(box_mesh((x0, -ov, bottom + dz), (x1, B + ov, H + jh + dz),
                                rig.clamp_albedo))
            continue
        if x0 <= 1e-9:
            x0 -= rig.block_length_mm
        if x1 >= L - 1e-9:
            x1 += rig.block_length_mm
        bottom = rig.table_z_mm if c.moves == "fixed" else -jh
        out.append(box_mesh((x0, -ov, bottom + dz), (x1, B + ov, 0.0 + dz), rig.clamp_albedo))
        out.append(box_mesh((x0, -ov, H + dz), (x1, B + ov, H + jh + dz), rig.clamp_albedo))
    p = rig.pusher
    if p is not None and want_moving:
        lo = (p.center_x_mm - p.width_x_mm / 2, -ov, rig.table_z_mm)
        hi = (p.center_x_mm + p.width_x_mm / 2, B + ov, lift_mm)
        if hi[2] > lo[2]:
            out.append(box_mesh(lo, hi, rig.pusher_albedo, specular=0.1))
    return out


def frame_meshes(scene: Scene, points: np.ndarray, triangles: np.ndarray, X_ref: np.ndarray,
                 pins: np.ndarray, pin_normals: np.ndarray, lift_mm: float,
                 pin_depth_bias_mm: float = 0.1, oriented: bool = False,
                 rig: str = "all") -> list[TriMesh | Discs]:
    """Everything one frame shows, as renderer meshes.

    Parameters
    ----------
    scene : the :class:`Scene` (geometry, pins' look, rig).
    points : (N, 3) deformed surface vertices, mm; triangles : (M, 3);
    X_ref : (N, 3) reference positions; pins : (P, 3) pin centres, mm;
    pin_normals : (P, 3) outward unit normals; lift_mm : the rig's lift (mm).
    pin_depth_bias_mm : pins win the depth test against surfaces this close behind.
    oriented : the triangles are already outward-oriented (skip the re-orientation).
    rig : which rig parts to include: ``"all"``, ``"moving"`` (when the fixed ones are the
        renderer's static layer) or ``"none"``.
    """
    g = scene.geometry
    T = np.asarray(triangles, np.int64)
    if not oriented:
        T = orient_outward(T, X_ref, center=np.array([g.length_mm, g.width_mm,
                                                      g.thickness_mm]) / 2)
    meshes: list[TriMesh | Discs] = [surface_mesh(points, T, X_ref, scene.rig.specimen_albedo)]
    if len(pins):
        painted = scene.pins.style == "painted"
        sphere = scene.pins.style == "sphere"
        C = np.asarray(pins, float)
        Nrm = np.asarray(pin_normals, float)
        if sphere and scene.pins.height_mm:
            C = C + scene.pins.height_mm * Nrm / np.linalg.norm(Nrm, axis=-1, keepdims=True)
        meshes.append(Discs(C, Nrm, scene.pins.radius_mm, scene.pins.albedo,
                            depth_bias_mm=pin_depth_bias_mm, painted=painted,
                            material=scene.pins.array() if painted else None,
                            sphere=sphere))
    if rig != "none":
        meshes += rig_meshes(scene, lift_mm, rig)
    return meshes
