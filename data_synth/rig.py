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


def decal_sag_mm(points: np.ndarray, triangles: np.ndarray, pins: np.ndarray,
                 pin_normals: np.ndarray, radius_mm: float, n_rim: int = 24) -> float:
    """How far the specimen's own surface rises in front of its flat decals: the largest
    height, over all pins and over ``n_rim`` points of each decal's rim, of the drawn
    surface (the triangles, as rasterised) above the decal's plane (0 on a flat or convex
    surface).

    A flat disc tangent at a pin on a concave surface (a beam bent hard near a stiff
    inclusion's end) has its rim below the drawn surface: the surface's curvature, and
    facets that meet the pin's normal at an angle. A fixed 0.1 mm depth bias then hid part
    of the rim and moved the pin's image centre by 0.1-0.3 px at a grazing view (measured
    on the experiment beam at full lift), which no real decal does.
    """
    P = np.asarray(pins, float).reshape(-1, 3)
    if len(P) == 0:
        return 0.0
    V = np.asarray(points, float).reshape(-1, 3)
    T = np.asarray(triangles, np.int64).reshape(-1, 3)
    Nn = np.asarray(pin_normals, float).reshape(-1, 3)
    Nn = Nn / np.linalg.norm(Nn, axis=1, keepdims=True)
    edge = float(np.max(np.linalg.norm(V[T] - V[np.roll(T, 1, axis=1)], axis=-1)))
    reach = float(radius_mm) + edge
    phi = np.linspace(0.0, 2.0 * np.pi, n_rim, endpoint=False)
    sag = 0.0
    for c, n in zip(P, Nn):
        near = np.einsum("ij,ij->i", V - c, V - c) <= reach * reach
        tri = T[near[T].all(1)]
        if len(tri) == 0:
            continue
        e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        Q = V[tri] - c                                # (M, 3 corners, 3)
        a, b, h = Q @ e1, Q @ e2, Q @ n               # tangent-plane coords, height
        ru, rv = radius_mm * np.cos(phi), radius_mm * np.sin(phi)
        # barycentric coordinates of each rim point in each projected triangle
        d = (b[:, 1] - b[:, 2]) * (a[:, 0] - a[:, 2]) + (a[:, 2] - a[:, 1]) * (b[:, 0] - b[:, 2])
        ok = np.abs(d) > 1e-12
        a, b, h, d = a[ok], b[ok], h[ok], d[ok]
        w0 = ((b[:, 1:2] - b[:, 2:3]) * (ru[None] - a[:, 2:3])
              + (a[:, 2:3] - a[:, 1:2]) * (rv[None] - b[:, 2:3])) / d[:, None]
        w1 = ((b[:, 2:3] - b[:, 0:1]) * (ru[None] - a[:, 2:3])
              + (a[:, 0:1] - a[:, 2:3]) * (rv[None] - b[:, 2:3])) / d[:, None]
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        ht = w0 * h[:, 0:1] + w1 * h[:, 1:2] + w2 * h[:, 2:3]
        # the sheet the pin lies on: facets within a radius of the disc's plane
        inside &= np.abs(ht) < radius_mm
        if inside.any():
            sag = max(sag, float(ht[inside].max()))
    return sag


def frame_meshes(scene: Scene, points: np.ndarray, triangles: np.ndarray, X_ref: np.ndarray,
                 pins: np.ndarray, pin_normals: np.ndarray, lift_mm: float,
                 pin_depth_bias_mm: float | None = None, oriented: bool = False,
                 rig: str = "all") -> list[TriMesh | Discs]:
    """Everything one frame shows, as renderer meshes.

    Parameters
    ----------
    scene : the :class:`Scene` (geometry, pins' look, rig).
    points : (N, 3) deformed surface vertices, mm; triangles : (M, 3);
    X_ref : (N, 3) reference positions; pins : (P, 3) pin centres, mm;
    pin_normals : (P, 3) outward unit normals; lift_mm : the rig's lift (mm).
    pin_depth_bias_mm : pins win the depth test against surfaces this close behind
        (default: 0.1 mm more than the surface's own sag across a decal,
        :func:`decal_sag_mm`, so a decal is never hidden by the surface it lies on).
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
        if pin_depth_bias_mm is None:
            pin_depth_bias_mm = 0.1 + (0.0 if painted or sphere else decal_sag_mm(
                points, T, C, Nrm, scene.pins.radius_mm))
        if sphere and scene.pins.height_mm:
            C = C + scene.pins.height_mm * Nrm / np.linalg.norm(Nrm, axis=-1, keepdims=True)
        meshes.append(Discs(C, Nrm, scene.pins.radius_mm, scene.pins.albedo,
                            depth_bias_mm=pin_depth_bias_mm, painted=painted,
                            material=scene.pins.array() if painted else None,
                            sphere=sphere))
    if rig != "none":
        meshes += rig_meshes(scene, lift_mm, rig)
    return meshes
