"""Surface finishes: what a hit point looks like to the camera (colour) and to
the lidar (reflectance, chance of a dropped return).

Both sensors call :func:`finish` on their hits, so a window the image shows
dark is the same window the lidar sees as glass: low reflectance, often no
return.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from .scene import Material, Road, Scene, Streets


class Finish(IntEnum):
    ASPHALT = 0
    PAINT = 1
    PAVING = 2
    GRASS = 3
    KERB = 4
    WALL = 5
    BAND = 6
    GLASS = 7
    ROOF = 8
    PAINTWORK = 9
    CAR_GLASS = 10
    METAL = 11
    BARK = 12
    LEAVES = 13
    RUBBER = 14


# Per finish: RGB (NaN: the object's own colour, times _TINT), grain amplitude,
# lidar reflectance and extra drop probability (glass and foliage swallow beams).
_NAN = (np.nan, np.nan, np.nan)
_TABLE = {
    Finish.ASPHALT: ((0.25, 0.25, 0.26), 0.35, 0.2, 0.0),
    Finish.PAINT: ((0.88, 0.88, 0.84), 0.1, 0.7, 0.0),
    Finish.PAVING: (_NAN, 0.3, 0.4, 0.0),
    Finish.GRASS: ((0.24, 0.4, 0.14), 0.6, 0.45, 0.0),
    Finish.KERB: ((0.72, 0.72, 0.7), 0.2, 0.45, 0.0),
    Finish.WALL: (_NAN, 0.15, 0.4, 0.0),
    Finish.BAND: (_NAN, 0.1, 0.35, 0.0),
    Finish.GLASS: ((0.17, 0.21, 0.27), 0.9, 0.05, 0.5),
    Finish.ROOF: ((0.32, 0.31, 0.3), 0.3, 0.3, 0.0),
    Finish.PAINTWORK: (_NAN, 0.05, 0.35, 0.0),
    Finish.CAR_GLASS: ((0.07, 0.08, 0.1), 0.2, 0.05, 0.4),
    Finish.METAL: (_NAN, 0.1, 0.5, 0.0),
    Finish.BARK: (_NAN, 0.4, 0.35, 0.0),
    Finish.LEAVES: (_NAN, 0.7, 0.4, 0.15),
    Finish.RUBBER: ((0.06, 0.06, 0.065), 0.2, 0.1, 0.0),
}
_COLOUR = np.array([_TABLE[f][0] for f in Finish], np.float32)
_TINT = np.where(np.arange(len(Finish)) == Finish.BAND, 0.7, 1.0).astype(np.float32)
_GRAIN = np.array([_TABLE[f][1] for f in Finish], np.float32)
REFLECTANCE = np.array([_TABLE[f][2] for f in Finish], np.float32)
DROP = np.array([_TABLE[f][3] for f in Finish], np.float32)

SKY_HORIZON = np.array([0.8, 0.86, 0.93], np.float32)
SKY_ZENITH = np.array([0.33, 0.52, 0.85], np.float32)


def hash01(*cells: np.ndarray) -> np.ndarray:
    """A float32 in [0, 1) per element, a deterministic hash of up to three
    integer-valued cell arrays (each within the int32 range)."""
    h = np.zeros(np.shape(cells[0]), np.uint32)
    for cell, prime in zip(cells, (73856093, 19349663, 83492791)):
        h ^= np.asarray(cell).astype(np.int32).view(np.uint32) * np.uint32(prime)
    # murmur3's 32-bit finaliser spreads the key's bits over the whole word.
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _markings(offset: np.ndarray, index: np.ndarray, along: np.ndarray, streets: Streets, beyond) -> np.ndarray:
    """Paint on the streets of one family: a dashed centre line, the line between
    driving and parking lanes, and zebra crossings before intersections.

    ``offset, index``: offset from the nearest centre line of ``streets`` and
    that street (:meth:`Streets.nearest`), ``along``: the coordinate along it;
    ``beyond``: the distance past the kerb of the nearest cross street
    (negative inside it; ``inf`` where no street crosses).
    """
    inside = np.abs(offset) < streets.half_width[index]
    distance = np.abs(offset)
    dash = along * np.float32(1 / 6.0)  # 3 m dashes every 6 m; frac() by floor, as np.mod is ~20x slower
    centre = (distance < 0.08) & (dash - np.floor(dash) < 0.5) & (beyond > 4.5)
    parking = streets.parking[index] & (np.abs(distance - streets.lane_width[index]) < 0.08) & (beyond > 0.0)
    zebra = (beyond > 1.0) & (beyond < 4.0) & (offset - np.floor(offset) < 0.5)
    return inside & (centre | parking | zebra)


def _box_axes(
    scene: Scene, k: np.ndarray, x: np.ndarray, y: np.ndarray, points: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """``x, y (n,)`` of points on the boxes ``k (n,)`` (rows of the box tables)
    in each box's own axes: turned back about its centre, which leaves an
    axis-aligned box's points as they are. With ``points`` false, ``x, y`` are
    directions (normals), turned back alone."""
    yaw = scene.box_yaw[k]
    turned = np.flatnonzero(yaw)
    if not len(turned):
        return x, y
    cos, sin = np.cos(yaw[turned]), np.sin(yaw[turned])
    cx = cy = np.float32(0.0)
    if points:
        box = k[turned]
        cx, cy = ((scene.box_lo[box, axis] + scene.box_hi[box, axis]) / 2 for axis in (0, 1))
    dx, dy = x[turned] - cx, y[turned] - cy
    x, y = x.copy(), y.copy()
    x[turned], y[turned] = cx + cos * dx + sin * dy, cy + cos * dy - sin * dx
    return x, y


def finish(
    scene: Scene, points: np.ndarray, normals: np.ndarray, object_id: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The finish ``(n,)`` int8 and a grain value ``(n,)`` float32 in [0, 1] of
    hits at world ``points (3, n)`` with ``normals (3, n)`` on ``object_id (n,)``."""
    material = scene.material[object_id]
    x, y, z = points
    top = normals[2] > 0.5
    grain = hash01(np.floor(x * 20), np.floor(y * 20), np.floor(z * 20))
    out = np.full(len(object_id), Finish.ASPHALT, np.int8)

    road = np.flatnonzero(material == Material.ROAD)
    rx, ry = x[road], y[road]
    if isinstance(scene.streets, Road):
        offset, along = scene.streets.nearest(np.stack([rx, ry], 1))
        painted = _markings(offset, np.zeros(len(road), int), along, scene.streets.street, np.inf)
    else:
        sx, sy = scene.streets
        (ox, ix), (oy, iy) = sx.nearest(rx), sy.nearest(ry)
        painted = _markings(ox, ix, ry, sx, np.abs(oy) - sy.half_width[iy])
        painted |= _markings(oy, iy, rx, sy, np.abs(ox) - sx.half_width[ix])
    out[road[painted]] = Finish.PAINT
    # Patches of older and newer asphalt, a few metres across.
    grain[road] = 0.6 * grain[road] + 0.4 * hash01(np.floor(rx / 3), np.floor(ry / 3))

    walk = np.flatnonzero(material == Material.SIDEWALK)
    k = object_id[walk] - 2
    lo, hi = np.take(scene.box_lo, k, axis=0), np.take(scene.box_hi, k, axis=0)
    wx, wy = _box_axes(scene, k, x[walk], y[walk])
    edge = np.minimum(np.minimum(wx - lo[:, 0], hi[:, 0] - wx), np.minimum(wy - lo[:, 1], hi[:, 1] - wy))
    paving = top[walk] & (edge < scene.style[object_id[walk], 0])
    out[walk] = np.where(~top[walk], Finish.KERB, np.where(paving, Finish.PAVING, Finish.GRASS))
    tile_x, tile_y = np.floor(wx / 0.6), np.floor(wy / 0.6)
    seam = (wx / 0.6 - tile_x < 0.05) | (wy / 0.6 - tile_y < 0.05)
    grain[walk] = np.where(paving, np.where(seam, 0.0, hash01(tile_x, tile_y)), grain[walk])

    building = np.flatnonzero(material == Material.BUILDING)
    bid = object_id[building]
    floor_height, pitch, window_w, window_h, style, phase = np.take(scene.style, bid, axis=0).T
    bx, by = _box_axes(scene, bid - 2, x[building], y[building])
    nx, _ = _box_axes(scene, bid - 2, normals[0, building], normals[1, building], points=False)
    along = np.where(np.abs(nx) > 0.5, by, bx)
    level = z[building] / floor_height
    floor_index = np.floor(level)
    fv = level - floor_index
    column = along / pitch + phase
    column_index = np.floor(column)
    fc = column - column_index
    upper = floor_index >= 1
    sill = np.abs(fv - 0.55) < window_h / 2
    # Facade styles: 0 punched windows, 1 ribbon windows, 2 curtain wall; shop fronts on the ground floor.
    window = np.where(
        style == 2,
        (fc > 0.06) & (fv > 0.08),
        np.where(
            upper,
            sill & ((style == 1) | (np.abs(fc - 0.5) < window_w / 2)),
            (np.abs(fc - 0.5) < 0.42) & (fv > 0.1) & (fv < 0.85),
        ),
    )
    band = upper & (fv < 0.07) & ~window
    btop = top[building]
    out[building] = np.where(
        btop, Finish.ROOF, np.where(window, Finish.GLASS, np.where(band, Finish.BAND, Finish.WALL))
    )
    # Each pane its own brightness: some reflect the sky, some show a lit room.
    grain[building] = np.where(window & ~btop, hash01(column_index, floor_index, bid), grain[building])

    cabin = material == Material.CAR_CABIN
    out[cabin] = np.where(top[cabin], Finish.PAINTWORK, Finish.CAR_GLASS)
    out[material == Material.CAR_BODY] = Finish.PAINTWORK
    out[material == Material.WHEELS] = Finish.RUBBER
    out[material == Material.POLE] = Finish.METAL
    out[material == Material.PERSON] = Finish.PAINTWORK
    out[material == Material.TRUNK] = Finish.BARK
    crown = np.flatnonzero(material == Material.CROWN)
    out[crown] = Finish.LEAVES
    # Leaves: clumps of ~30 cm over the fine grain.
    cx, cy, cz = x[crown], y[crown], z[crown]
    grain[crown] = 0.5 * grain[crown] + 0.5 * hash01(np.floor(cx * 3), np.floor(cy * 3), np.floor(cz * 3))
    return out, grain


def palette(scene: Scene) -> np.ndarray:
    """Albedo ``(n_ids * len(Finish), 3)`` float32 of each object in each finish,
    indexed by ``object_id * len(Finish) + finish``."""
    own = scene.colour[:, None, :] * _TINT[None, :, None]
    return np.where(np.isnan(_COLOUR)[None], own, _COLOUR[None]).reshape(-1, 3).astype(np.float32)


def albedo(table: np.ndarray, object_id: np.ndarray, surface: np.ndarray, grain: np.ndarray) -> np.ndarray:
    """Colour ``(n, 3)`` float32 of hits with finish ``surface (n,)`` and ``grain (n,)``,
    from a :func:`palette` ``table``."""
    # np.take: row gathers several times faster than fancy indexing.
    base = np.take(table, object_id * len(Finish) + surface, axis=0)
    return base * (1.0 + _GRAIN[surface] * (grain - 0.5))[:, None]


def sky(direction_z: np.ndarray) -> np.ndarray:
    """Sky colour ``(n, 3)`` for the z components ``(n,)`` of unit view rays (world, z up)."""
    up = np.sqrt(np.clip(direction_z, 0.0, 1.0))[:, None]
    return SKY_HORIZON * (1 - up) + SKY_ZENITH * up
