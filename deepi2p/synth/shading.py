"""Surface finishes: what a hit point looks like to the camera (colour) and to
the lidar (reflectance, chance of a dropped return).

Both sensors call :func:`finish` on their hits, so a window the image shows
dark is the same window the lidar sees as glass: low reflectance, often no
return.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from .scene import Material, Scene, Streets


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


# Per finish: RGB (NaN: the object's own colour, times _TINT), grain amplitude,
# lidar reflectance and extra drop probability (glass and foliage swallow beams).
_NAN = (np.nan, np.nan, np.nan)
_TABLE = {
    Finish.ASPHALT: ((0.25, 0.25, 0.26), 0.35, 0.12, 0.0),
    Finish.PAINT: ((0.88, 0.88, 0.84), 0.1, 0.55, 0.0),
    Finish.PAVING: (_NAN, 0.3, 0.3, 0.0),
    Finish.GRASS: ((0.24, 0.4, 0.14), 0.6, 0.4, 0.0),
    Finish.KERB: ((0.72, 0.72, 0.7), 0.2, 0.3, 0.0),
    Finish.WALL: (_NAN, 0.15, 0.3, 0.0),
    Finish.BAND: (_NAN, 0.1, 0.25, 0.0),
    Finish.GLASS: ((0.17, 0.21, 0.27), 0.9, 0.05, 0.5),
    Finish.ROOF: ((0.32, 0.31, 0.3), 0.3, 0.2, 0.0),
    Finish.PAINTWORK: (_NAN, 0.05, 0.25, 0.0),
    Finish.CAR_GLASS: ((0.07, 0.08, 0.1), 0.2, 0.05, 0.4),
    Finish.METAL: (_NAN, 0.1, 0.4, 0.0),
    Finish.BARK: (_NAN, 0.4, 0.3, 0.0),
    Finish.LEAVES: (_NAN, 0.7, 0.35, 0.15),
}
_COLOUR = np.array([_TABLE[f][0] for f in Finish], np.float32)
_TINT = np.where(np.arange(len(Finish)) == Finish.BAND, 0.7, 1.0).astype(np.float32)
_GRAIN = np.array([_TABLE[f][1] for f in Finish], np.float32)
REFLECTANCE = np.array([_TABLE[f][2] for f in Finish], np.float32)
DROP = np.array([_TABLE[f][3] for f in Finish], np.float32)

SKY_HORIZON = np.array([0.8, 0.86, 0.93], np.float32)
SKY_ZENITH = np.array([0.33, 0.52, 0.85], np.float32)


def hash01(*cells: np.ndarray) -> np.ndarray:
    """A float32 in [0, 1) per element, a deterministic hash of the integer cells."""
    h = np.full(np.shape(cells[0]), 0x9E3779B9, np.uint32)
    for cell in cells:
        h ^= np.asarray(cell).astype(np.int64).astype(np.uint32)
        h = (h ^ (h >> np.uint32(16))) * np.uint32(0x7FEB352D)
        h = (h ^ (h >> np.uint32(15))) * np.uint32(0x846CA68B)
        h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


def _markings(streets: Streets, across: np.ndarray, along: np.ndarray, cross: Streets, cross_offset: np.ndarray) -> np.ndarray:
    """Paint on the streets of one family: a dashed centre line, the line between
    driving and parking lanes, and zebra crossings before intersections.

    ``across``: offset from the nearest centre line of ``streets``; ``along``:
    the coordinate along them; ``cross_offset``: offset from the nearest
    centre line of the ``cross`` family.
    """
    offset, index = streets.nearest(across)
    cross_off, cross_index = cross.nearest(cross_offset)
    inside = np.abs(offset) < streets.half_width[index]
    beyond = np.abs(cross_off) - cross.half_width[cross_index]
    between = inside & (beyond > 0)
    centre = (np.abs(offset) < 0.08) & (np.mod(along, 6.0) < 3.0) & (beyond > 4.5)
    parking = streets.parking[index] & (np.abs(np.abs(offset) - streets.lane_width[index]) < 0.08)
    zebra = (beyond > 1.0) & (beyond < 4.0) & (np.mod(offset, 1.0) < 0.5)
    return between & (centre | parking | zebra)


def finish(scene: Scene, points: np.ndarray, normals: np.ndarray, object_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The finish ``(n,)`` int8 and a grain value ``(n,)`` float32 in [0, 1] of
    hits at world ``points (n, 3)`` with ``normals (n, 3)`` on ``object_id (n,)``."""
    material = scene.material[object_id]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    top = normals[:, 2] > 0.5
    grain = hash01(np.floor(x * 20), np.floor(y * 20), np.floor(z * 20))
    out = np.full(len(points), Finish.ASPHALT, np.int8)

    road = material == Material.ROAD
    painted = _markings(scene.streets_x, x[road], y[road], scene.streets_y, y[road])
    painted |= _markings(scene.streets_y, y[road], x[road], scene.streets_x, x[road])
    out[road] = np.where(painted, Finish.PAINT, Finish.ASPHALT)
    # Patches of older and newer asphalt, a few metres across.
    grain[road] = 0.6 * grain[road] + 0.4 * hash01(np.floor(x[road] / 3), np.floor(y[road] / 3))

    walk = material == Material.SIDEWALK
    k = object_id[walk] - 2
    lo, hi = scene.box_lo[k], scene.box_hi[k]
    edge = np.minimum.reduce([x[walk] - lo[:, 0], hi[:, 0] - x[walk], y[walk] - lo[:, 1], hi[:, 1] - y[walk]])
    out[walk] = np.where(~top[walk], Finish.KERB, np.where(edge < scene.style[object_id[walk], 0], Finish.PAVING, Finish.GRASS))
    tile_x, tile_y = x[walk] / 0.6, y[walk] / 0.6
    seam = (tile_x - np.floor(tile_x) < 0.05) | (tile_y - np.floor(tile_y) < 0.05)
    paving = out[walk] == Finish.PAVING
    grain[walk] = np.where(paving & seam, 0.0, np.where(paving, hash01(np.floor(tile_x), np.floor(tile_y)), grain[walk]))

    building = material == Material.BUILDING
    p = scene.style[object_id[building]]
    floor_height, pitch, window_w, window_h, style, phase = p.T
    along = np.where(np.abs(normals[building, 0]) > 0.5, y[building], x[building])
    level = z[building] / floor_height
    floor_index = np.floor(level)
    fv = level - floor_index
    column = along / pitch + phase
    column_index = np.floor(column)
    fc = column - column_index
    upper = floor_index >= 1
    punched = (np.abs(fc - 0.5) < window_w / 2) & (np.abs(fv - 0.55) < window_h / 2)
    ribbon = np.abs(fv - 0.55) < window_h / 2
    curtain = (fc > 0.06) & (fv > 0.08)
    shop = ~upper & (np.abs(fc - 0.5) < 0.42) & (fv > 0.1) & (fv < 0.85)
    window = np.select([style == 0, style == 1], [punched & upper, ribbon & upper], curtain) | (shop & (style != 2))
    band = upper & (fv < 0.07) & ~window
    out[building] = np.where(top[building], Finish.ROOF, np.where(window, Finish.GLASS, np.where(band, Finish.BAND, Finish.WALL)))
    # Each pane its own brightness: some reflect the sky, some show a lit room.
    pane = hash01(column_index, floor_index, object_id[building])
    grain[building] = np.where(window & ~top[building], pane, grain[building])

    cabin = material == Material.CAR_CABIN
    out[cabin] = np.where(top[cabin], Finish.PAINTWORK, Finish.CAR_GLASS)
    out[material == Material.CAR_BODY] = Finish.PAINTWORK
    out[material == Material.POLE] = Finish.METAL
    out[material == Material.TRUNK] = Finish.BARK
    crown = material == Material.CROWN
    out[crown] = Finish.LEAVES
    # Leaves: clumps of ~30 cm over the fine grain.
    grain[crown] = 0.5 * grain[crown] + 0.5 * hash01(np.floor(x[crown] * 3), np.floor(y[crown] * 3), np.floor(z[crown] * 3))
    return out, grain


def colour(scene: Scene, object_id: np.ndarray, surface: np.ndarray, grain: np.ndarray) -> np.ndarray:
    """Albedo ``(n, 3)`` float32 of hits with finish ``surface (n,)`` and ``grain (n,)``."""
    own = scene.colour[object_id] * _TINT[surface, None]
    base = np.where(np.isnan(_COLOUR[surface]), own, _COLOUR[surface])
    return base * (1.0 + _GRAIN[surface, None] * (grain[:, None] - 0.5))


def sky(direction_z: np.ndarray) -> np.ndarray:
    """Sky colour ``(*, 3)`` for the z components ``(*)`` of unit view rays (world, z up)."""
    up = np.clip(direction_z, 0.0, 1.0)[..., None] ** 0.6
    return SKY_HORIZON * (1 - up) + SKY_ZENITH * up
