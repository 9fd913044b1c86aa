"""Analytic ray casting of a :class:`~deepi2p.synth.scene.Scene`, shared by the
camera and the lidar.

A sensor's rays share one origin and sit on a grid (image rows x columns, or
beams x azimuth columns). Each primitive is tested only against the rays of
the grid rectangle its bounds project to (the sensor computes the
rectangles), nearest primitive first, and skipped at the cost of one ``max``
when every ray of its rectangle already hit something nearer. The loop runs
over primitives; each test is vectorised over the rectangle's rays, so the
work is the scene's depth complexity times the ray count, not primitives
times rays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scene import GROUND_ID, Scene

# Ray components this close to zero are nudged so 1 / d stays finite and
# 0 * (1 / d) never makes a NaN.
_TINY = np.float32(1e-12)


@dataclass(frozen=True)
class Rays:
    """Rays from one ``origin (3,)`` (world, float64) with unit ``direction (3, H, W)``
    float32; ``inverse (3, H, W)`` is ``1 / direction`` and ``xy_inverse (H, W)``
    is ``1 / (dx^2 + dy^2)``, both for the intersection tests."""

    origin: np.ndarray
    direction: np.ndarray
    inverse: np.ndarray
    xy_inverse: np.ndarray

    @classmethod
    def from_directions(cls, origin: np.ndarray, direction: np.ndarray) -> Rays:
        d = np.where(np.abs(direction) < _TINY, _TINY, direction).astype(np.float32)
        return cls(np.asarray(origin, np.float64), d, 1.0 / d, 1.0 / np.maximum(d[0] ** 2 + d[1] ** 2, _TINY))


def nearest_distance(origin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Euclidean distance ``(n,)`` from ``origin (3,)`` to the boxes ``lo, hi (n, 3)`` (0 inside)."""
    gap = np.maximum(np.maximum(lo - origin, origin - hi), 0.0)
    return np.sqrt((gap**2).sum(1))


# Face codes of a hit: 0..5 the faces -x, +x, -y, +y, -z, +z of a box, in its
# own axes (and +z for the road and cylinder caps); CURVED: the normal is radial.
CURVED = 6
# (3, 7): the normal of each face code, one column per code (CURVED's is a placeholder).
_FACE_NORMALS = np.ascontiguousarray(
    np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1], [0, 0, 1]], np.float32).T
)


def _box(inverses, lo, hi):
    """Slab test of the box ``lo, hi`` (3 floats each, relative to the origin)
    against rays of ``inverses``, their three inverse components (arrays of
    one shape, in the box's axes): entry distance, hit mask and face code (an
    int when every hit enters through the same face), or None when the origin
    is inside the box."""
    t_near = t_far = face = None
    for axis in range(3):
        a, b = lo[axis], hi[axis]
        inverse = inverses[axis]
        if a > 0.0 or b < 0.0:
            # Origin outside this slab: its near face is the one facing the origin.
            near, far = (a * inverse, b * inverse) if a > 0.0 else (b * inverse, a * inverse)
            code = 2 * axis + (a <= 0.0)
            if t_near is None:
                t_near, face = near, code
            else:
                face = np.where(near > t_near, code, face)
                np.maximum(t_near, near, out=t_near)
        else:
            # Origin between the faces: only the exit distance bounds the hit.
            far = np.maximum(a * inverse, b * inverse)
        t_far = far if t_far is None else np.minimum(t_far, far, out=t_far)
    if t_near is None:
        return None
    # A ray pointing away from an outside slab gets t_far < t_near, so no t > 0 test is needed.
    return t_near, t_near <= t_far, face


def _turned_box(rays: Rays, window, centre, half, yaw: float):
    """:func:`_box` of the window's rays against the box of ``centre`` (relative
    to the origin) and ``half`` extents (3 floats each) turned by ``yaw`` about
    its vertical axis: the rays and the centre turned back into the box's axes."""
    cos, sin = math.cos(yaw), math.sin(yaw)
    dx, dy = rays.direction[0][window], rays.direction[1][window]
    inverses = [1.0 / np.where(np.abs(d) < _TINY, _TINY, d) for d in (cos * dx + sin * dy, cos * dy - sin * dx)]
    x, y = cos * centre[0] + sin * centre[1], cos * centre[1] - sin * centre[0]
    lo = (x - half[0], y - half[1], centre[2] - half[2])
    hi = (x + half[0], y + half[1], centre[2] + half[2])
    return _box((*inverses, rays.inverse[2][window]), lo, hi)


def _cylinder(rays: Rays, window, cx, cy, radius, z0, z1):
    """Vertical cylinder (centre relative to the origin): side wall, plus the top cap when the origin is above it."""
    ox, oy, oz = -cx, -cy, float(rays.origin[2])
    dx, dy = rays.direction[0][window], rays.direction[1][window]
    c = ox * ox + oy * oy - radius * radius
    if c <= 0.0 and oz <= z1:
        return None
    half_b = ox * dx + oy * dy
    disc = half_b * half_b - c / rays.xy_inverse[window]
    t = (-half_b - np.sqrt(np.maximum(disc, 0.0))) * rays.xy_inverse[window]
    z = oz + t * rays.direction[2][window]
    hit = (disc >= 0.0) & (half_b < 0.0) & (z >= z0) & (z <= z1) & (c > 0.0)
    if oz <= z1:
        return t, hit, CURVED
    t_cap = (z1 - oz) * rays.inverse[2][window]
    px, py = ox + t_cap * dx, oy + t_cap * dy
    cap = (px * px + py * py <= radius * radius) & (t_cap > 0.0) & ~hit
    return np.where(cap, t_cap, t), hit | cap, np.where(cap, 5, CURVED)


def _sphere(rays: Rays, window, cx, cy, cz, radius):
    """Sphere (centre relative to the origin)."""
    ox, oy, oz = -cx, -cy, -cz
    c = ox * ox + oy * oy + oz * oz - radius * radius
    if c <= 0.0:
        return None
    half_b = ox * rays.direction[0][window] + oy * rays.direction[1][window] + oz * rays.direction[2][window]
    disc = half_b * half_b - c
    return -half_b - np.sqrt(np.maximum(disc, 0.0)), (disc >= 0.0) & (half_b < 0.0), CURVED


def cast(
    rays: Rays, scene: Scene, object_ids: np.ndarray, rects: np.ndarray, nearest: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of every ray.

    ``object_ids (E,)`` are primitives (ids >= 2) to test, ``rects (E, 4)`` int
    their ray-grid windows ``row0, row1, col0, col1`` (half-open) and
    ``nearest (E,)`` their distances from the origin; the road plane is always
    tested. Returns ``depth (H, W)`` float32 (distance along the ray, inf
    where nothing is hit), ``object (H, W)`` int32 ids (0 = sky) and
    ``face (H, W)`` int8 face codes.
    """
    oz = float(rays.origin[2])
    down = rays.direction[2] < 0.0
    depth = np.where(down, -oz * rays.inverse[2], np.inf).astype(np.float32)
    hit_id = np.where(down, GROUND_ID, 0).astype(np.int32)
    hit_face = np.full(depth.shape, 5, np.int8)
    # Python floats relative to the origin: numpy scalars would cost more than many small windows' tests.
    order = np.argsort(nearest, kind="stable")
    ids = object_ids[order]
    lo, hi = (bound[ids - 2] - rays.origin for bound in scene.bounds())
    first_cylinder, first_sphere = scene.first_cylinder_id, scene.first_sphere_id
    yaw = np.zeros(len(ids))
    if scene.box_yaw.any():
        box = ids < first_cylinder
        yaw[box] = scene.box_yaw[ids[box] - 2]
    entries = zip(
        ids.tolist(),
        rects[order].tolist(),
        nearest[order].tolist(),
        lo.tolist(),
        hi.tolist(),
        ((lo + hi) / 2).tolist(),
        yaw.tolist(),
    )
    for oid, (r0, r1, c0, c1), distance, low, high, centre, turn in entries:
        window = (slice(r0, r1), slice(c0, c1))
        depth_window = depth[window]
        if depth_window.max() < distance:
            continue  # everything this primitive could cover is already nearer
        if turn:
            half = (scene.box_hi[oid - 2].astype(np.float64) - scene.box_lo[oid - 2]) / 2
            result = _turned_box(rays, window, centre, half.tolist(), turn)
        elif oid < first_cylinder:
            result = _box([inverse[window] for inverse in rays.inverse], low, high)
        elif oid < first_sphere:
            radius, z0, z1 = scene.cylinders[oid - first_cylinder, 2:].tolist()
            result = _cylinder(rays, window, centre[0], centre[1], radius, z0, z1)
        else:
            result = _sphere(rays, window, *centre, (high[0] - low[0]) / 2)
        if result is None:
            continue
        t, hit, face = result
        hit &= t < depth_window
        np.copyto(depth_window, t, where=hit)
        np.copyto(hit_id[window], oid, where=hit)
        np.copyto(hit_face[window], face, where=hit, casting="unsafe")
    return depth, hit_id, hit_face


def surface(
    rays: Rays, scene: Scene, depth: np.ndarray, object_id: np.ndarray, face: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points and unit outward normals ``(3, n)`` float32 of the hits of
    all ``n = H * W`` rays, from :func:`cast`'s outputs; rays that hit nothing
    get the origin and an up normal."""
    d = rays.direction.reshape(3, -1)
    t = np.where(object_id.ravel() > 0, depth.ravel(), np.float32(0.0))
    points = rays.origin.astype(np.float32)[:, None] + t * d
    face = face.ravel()
    normals = np.take(_FACE_NORMALS, face, axis=1)
    if scene.box_yaw.any():
        # A turned box's face codes are in its own axes: turn their normals with it.
        ids = object_id.ravel()
        box = np.flatnonzero((ids >= 2) & (ids < scene.first_cylinder_id))
        yaw = scene.box_yaw[ids[box] - 2]
        cos, sin = np.cos(yaw), np.sin(yaw)
        nx, ny = normals[0, box], normals[1, box]
        normals[0, box], normals[1, box] = cos * nx - sin * ny, sin * nx + cos * ny
    curved = np.flatnonzero(face == CURVED)
    if len(curved):
        ids, p = object_id.ravel()[curved], points[:, curved]
        # Spheres point away from their centre, cylinder walls away from their axis.
        centre = p.copy()
        sphere = ids >= scene.first_sphere_id
        centre[:, sphere] = scene.spheres[ids[sphere] - scene.first_sphere_id, :3].T
        centre[:2, ~sphere] = scene.cylinders[ids[~sphere] - scene.first_cylinder_id, :2].T
        radial = p - centre
        normals[:, curved] = radial / np.linalg.norm(radial, axis=0)
    return points, normals
