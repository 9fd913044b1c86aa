"""Procedural street scenes: a Manhattan grid of roads with blocks, buildings,
trees, poles and parked cars, and optionally (``Density.clutter``) hedges,
signs, pedestrians and bins on the sidewalks and vehicles standing in the
driving lanes.

World frame: metres, z up, the road surface is the plane z = 0. Every solid is
an axis-aligned box, a vertical cylinder or a sphere, so the ray caster
(:mod:`deepi2p.synth.raycast`) intersects it analytically. Axis-aligned boxes
are why the streets form a grid: buildings and cars line up with the roads.

Every primitive carries an object id (its index in the per-object tables):
``0`` is the sky (no hit), ``1`` the road plane, then boxes, cylinders and
spheres in that order.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

SKY_ID = 0
GROUND_ID = 1


class Material(IntEnum):
    """What an object is made of; picks its texture in :mod:`deepi2p.synth.shading`."""

    SKY = 0
    ROAD = 1
    SIDEWALK = 2
    BUILDING = 3
    CAR_BODY = 4
    CAR_CABIN = 5
    POLE = 6
    TRUNK = 7
    CROWN = 8
    WHEELS = 9
    PERSON = 10


@dataclass(frozen=True)
class Streets:
    """One family of parallel streets of the grid.

    ``position (K,)``: the centre lines, ascending; ``half_width (K,)``: kerb
    to centre; ``lane_width (K,)``: one driving lane; ``parking (K,)`` bool: a
    parking lane along both kerbs.
    """

    position: np.ndarray
    half_width: np.ndarray
    lane_width: np.ndarray
    parking: np.ndarray

    def nearest(self, coordinate: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Offset from the nearest centre line and that street's index, both ``(n,)``."""
        right = np.clip(np.searchsorted(self.position, coordinate), 1, len(self.position) - 1)
        left_is_nearer = coordinate - self.position[right - 1] < self.position[right] - coordinate
        index = right - left_is_nearer
        return coordinate - self.position[index], index


@dataclass(frozen=True)
class Scene:
    """The solids of one sequence's world and their per-object tables.

    Primitives: ``box_lo, box_hi (B, 3)`` corners; ``cylinders (C, 5)`` as
    ``cx, cy, radius, z0, z1``; ``spheres (S, 4)`` as ``cx, cy, cz, radius``.
    Per object id (``n = 2 + B + C + S``): ``material (n,)`` int8,
    ``colour (n, 3)`` float32 RGB in [0, 1], ``reflectance (n,)`` float32 (a
    per-object factor on the material's lidar reflectance) and ``style (n, 6)``
    float32 texture parameters (buildings: floor height, window pitch, window
    width and height fractions, facade style, phase; sidewalks: walk width).
    ``streets_x`` run along y (their centre lines are at fixed x), ``streets_y``
    along x.
    """

    box_lo: np.ndarray
    box_hi: np.ndarray
    cylinders: np.ndarray
    spheres: np.ndarray
    material: np.ndarray
    colour: np.ndarray
    reflectance: np.ndarray
    style: np.ndarray
    streets_x: Streets
    streets_y: Streets

    @property
    def first_cylinder_id(self) -> int:
        return 2 + len(self.box_lo)

    @property
    def first_sphere_id(self) -> int:
        return 2 + len(self.box_lo) + len(self.cylinders)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of every primitive, ``lo, hi (B + C + S, 3)`` float64,
        in object-id order starting at id 2."""
        c, s = self.cylinders, self.spheres
        lo = np.concatenate([self.box_lo, np.stack([c[:, 0] - c[:, 2], c[:, 1] - c[:, 2], c[:, 3]], 1), s[:, :3] - s[:, 3:]])
        hi = np.concatenate([self.box_hi, np.stack([c[:, 0] + c[:, 2], c[:, 1] + c[:, 2], c[:, 4]], 1), s[:, :3] + s[:, 3:]])
        return lo.astype(np.float64), hi.astype(np.float64)


def street_grid(seed: int, sequence: int, extent: float) -> tuple[Streets, Streets]:
    """The two street families covering ``[-extent, extent]`` on both axes.

    Block lengths (55-110 m), lane widths and parking lanes are drawn per
    street from its own seed, so the grid does not depend on ``extent``.
    """
    families = []
    count = int(np.ceil(extent / 55.0)) + 1
    for axis in range(2):
        gap = np.array([55.0 + 55.0 * np.random.default_rng([seed, sequence, 11, axis, m]).random()
                        for m in range(2 * count)])
        # Street `count` (the middle one) passes through the origin.
        position = np.concatenate([[0.0], np.cumsum(gap)]) - gap[:count].sum()
        draws = np.array([np.random.default_rng([seed, sequence, 12, axis, k]).random(2) for k in range(2 * count + 1)])
        lane = 3.0 + 0.7 * draws[:, 0]
        parking = draws[:, 1] < 0.7
        families.append(Streets(position, lane + np.where(parking, 2.3, 0.7), lane, parking))
    return families[0], families[1]


@dataclass(frozen=True)
class Density:
    """How full the streets are, each in [0, 1]: the chance that a building plot,
    a parking slot, a tree spot, a pole spot or a clutter spot (a hedge, a sign,
    a pedestrian or a bin on the sidewalk; every 12 m of a lane, a vehicle standing in
    a driving lane) is occupied."""

    buildings: float = 0.9
    cars: float = 0.5
    trees: float = 0.5
    poles: float = 0.5
    clutter: float = 0.0


class _Builder:
    """Collects primitives and their per-object attributes, then freezes a :class:`Scene`."""

    def __init__(self) -> None:
        self.boxes: list[tuple] = []
        self.cylinders: list[tuple] = []
        self.spheres: list[tuple] = []

    def box(self, lo, hi, material, colour, reflectance=1.0, style=(0.0,) * 6) -> None:
        self.boxes.append((lo, hi, material, colour, reflectance, style))

    def cylinder(self, cx, cy, radius, z0, z1, material, colour, reflectance=1.0) -> None:
        self.cylinders.append(((cx, cy, radius, z0, z1), material, colour, reflectance))

    def sphere(self, centre, radius, material, colour, reflectance=1.0) -> None:
        self.spheres.append(((*centre, radius), material, colour, reflectance))

    def freeze(self, streets_x: Streets, streets_y: Streets) -> Scene:
        def table(rows, width):
            return np.array(rows, dtype=np.float32).reshape(-1, width)

        attributes = [(m, c, r, s) for _, _, m, c, r, s in self.boxes]
        attributes += [(m, c, r, (0.0,) * 6) for _, m, c, r in self.cylinders + self.spheres]
        head = [(Material.SKY, (0.0, 0.0, 0.0), 0.0, (0.0,) * 6), (Material.ROAD, (0.3, 0.3, 0.3), 1.0, (0.0,) * 6)]
        attributes = head + attributes
        return Scene(
            box_lo=table([b[0] for b in self.boxes], 3),
            box_hi=table([b[1] for b in self.boxes], 3),
            cylinders=table([c[0] for c in self.cylinders], 5),
            spheres=table([s[0] for s in self.spheres], 4),
            material=np.array([a[0] for a in attributes], dtype=np.int8),
            colour=table([a[1] for a in attributes], 3),
            reflectance=np.array([a[2] for a in attributes], dtype=np.float32),
            style=table([a[3] for a in attributes], 6),
            streets_x=streets_x,
            streets_y=streets_y,
        )


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    """An RGB triple from hue, saturation, value in [0, 1]."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


def _facade_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    kind = rng.random()
    if kind < 0.25:  # brick
        return _hsv(rng.uniform(0.0, 0.07), rng.uniform(0.35, 0.6), rng.uniform(0.4, 0.7))
    if kind < 0.45:  # painted render
        return _hsv(rng.random(), rng.uniform(0.15, 0.4), rng.uniform(0.6, 0.9))
    return _hsv(rng.uniform(0.05, 0.15), rng.uniform(0.0, 0.15), rng.uniform(0.45, 0.9))  # concrete, stone


_CAR_COLOURS = [(0.92, 0.92, 0.9), (0.08, 0.08, 0.09), (0.6, 0.62, 0.65), (0.35, 0.36, 0.38),
                (0.65, 0.08, 0.07), (0.1, 0.2, 0.5), (0.12, 0.3, 0.18), (0.8, 0.65, 0.2)]


def _building(b: _Builder, rng: np.random.Generator, lo_xy, hi_xy, density: Density) -> None:
    if rng.random() >= density.buildings:
        return
    kind = rng.random()
    height = rng.uniform(5, 15) if kind < 0.6 else rng.uniform(15, 35) if kind < 0.9 else rng.uniform(35, 60)
    style = rng.choice(3, p=[0.55, 0.25, 0.2])
    params = (rng.uniform(2.8, 3.8), rng.uniform(1.8, 4.0), rng.uniform(0.35, 0.75), rng.uniform(0.4, 0.65), style, rng.random())
    b.box((lo_xy[0], lo_xy[1], 0.0), (hi_xy[0], hi_xy[1], height), Material.BUILDING, _facade_colour(rng),
          rng.uniform(0.7, 1.3), params)


def _block(b: _Builder, rng: np.random.Generator, x0, x1, y0, y1, parking, density: Density) -> None:
    """One block between kerbs ``[x0, x1] x [y0, y1]``: a raised sidewalk slab, buildings
    around its edge, trees and poles on the walk, cars parked in the adjacent lanes.

    ``parking``: for the sides -x, +x, -y, +y, whether the adjacent street
    has parking lanes.
    """
    walk = rng.uniform(2.5, 4.5)
    b.box((x0, y0, 0.0), (x1, y1, 0.15), Material.SIDEWALK, (0.62, 0.61, 0.58), 1.0, (walk, 0, 0, 0, 0, 0))
    zx0, zx1, zy0, zy1 = x0 + walk, x1 - walk, y0 + walk, y1 - walk
    # Buildings stay within `deep` of the plot edge, so plots on opposite sides never overlap.
    deep = min(20.0, (zx1 - zx0) / 2 - 1.0, (zy1 - zy0) / 2 - 1.0)
    for cx, sx in ((zx0, 1), (zx1, -1)):
        for cy, sy in ((zy0, 1), (zy1, -1)):
            setback = rng.uniform(0, 2)
            w, d = rng.uniform(8, deep), rng.uniform(8, deep)
            xs = sorted((cx + sx * setback, cx + sx * w))
            ys = sorted((cy + sy * setback, cy + sy * d))
            _building(b, rng, (xs[0], ys[0]), (xs[1], ys[1]), density)
    # The four frontages: (front line, start, end), axis of the front's normal, inward sign.
    sides = [((zx0, zy0, zy1), 0, 1), ((zx1, zy0, zy1), 0, -1), ((zy0, zx0, zx1), 1, 1), ((zy1, zx0, zx1), 1, -1)]
    for (front, start, end), normal_axis, inward in sides:
        s = start + deep + rng.uniform(0.5, 4)
        while s < end - deep - 8:
            width = min(rng.uniform(8, 30), end - deep - s)
            setback = rng.uniform(0, 3)
            depth = rng.uniform(8, deep)
            near, far = sorted((front + inward * setback, front + inward * depth))
            lo, hi = ((near, s), (far, s + width)) if normal_axis == 0 else ((s, near), (s + width, far))
            _building(b, rng, lo, hi, density)
            s += width + rng.uniform(0.5, 6)
    # Street furniture along each kerb: (kerb coordinate, span, axis of the kerb's normal, outward sign, parking).
    kerb_lines = [(x0, (y0, y1), 0, -1, parking[0]), (x1, (y0, y1), 0, 1, parking[1]),
                  (y0, (x0, x1), 1, -1, parking[2]), (y1, (x0, x1), 1, 1, parking[3])]
    for kerb, (a, c), axis, outward, cars in kerb_lines:
        def point(across, along):
            return (kerb + outward * across, along) if axis == 0 else (along, kerb + outward * across)

        for along in np.arange(a + 10, c - 10, 25.0) + rng.uniform(-3, 3):
            if rng.random() < density.poles:
                px, py = point(-0.5, along)
                b.cylinder(px, py, rng.uniform(0.08, 0.16), 0.0, rng.uniform(4.0, 8.0), Material.POLE, (0.45, 0.46, 0.48))
        for along in np.arange(a + 7, c - 7, 11.0) + rng.uniform(-2, 2):
            if rng.random() < density.trees:
                px, py = point(-rng.uniform(1.0, min(2.0, walk - 0.8)), along)
                trunk = rng.uniform(2.2, 4.0)
                radius = rng.uniform(1.4, 2.8)
                green = _hsv(rng.uniform(0.2, 0.33), rng.uniform(0.45, 0.75), rng.uniform(0.25, 0.5))
                b.cylinder(px, py, rng.uniform(0.12, 0.25), 0.0, trunk + 0.3 * radius, Material.TRUNK, (0.33, 0.24, 0.16))
                b.sphere((px, py, trunk + 0.7 * radius), radius, Material.CROWN, green, rng.uniform(0.8, 1.2))
        if not cars:
            continue
        for along in np.arange(a + 8, c - 12, 6.0):
            if rng.random() >= density.cars:
                continue
            length, width = rng.uniform(3.8, 4.8), rng.uniform(1.65, 1.9)
            start = along + rng.uniform(0, 6.0 - length)
            body_top, roof = rng.uniform(0.85, 1.05), rng.uniform(1.35, 1.55)
            across = kerb + outward * 1.15  # the middle of the 2.3 m parking lane
            lat = (across - width / 2, across + width / 2)
            cab = (start + length * rng.uniform(0.2, 0.3), start + length * rng.uniform(0.7, 0.8))
            colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
            shine = rng.uniform(0.6, 1.6)
            # (across lo, along lo, z lo), (across hi, along hi, z hi) of body, cabin and the two axles;
            # an axle is one box whose ends stick out of the body's sides as its wheels.
            parts = [((lat[0], start, 0.3), (lat[1], start + length, body_top), Material.CAR_BODY),
                     ((lat[0] + 0.08, cab[0], body_top), (lat[1] - 0.08, cab[1], roof), Material.CAR_CABIN)]
            for centre in (start + 0.75, start + length - 0.8):
                parts.append(((lat[0] - 0.02, centre - 0.32, 0.0), (lat[1] + 0.02, centre + 0.32, 0.64), Material.WHEELS))
            for lo, hi, material in parts:
                if axis == 1:  # the kerb runs along x: swap the across and along coordinates
                    lo, hi = (lo[1], lo[0], lo[2]), (hi[1], hi[0], hi[2])
                b.box(lo, hi, material, colour, shine)


_SIGN_COLOURS = [(0.75, 0.1, 0.1), (0.1, 0.25, 0.7), (0.9, 0.9, 0.88), (0.9, 0.75, 0.1)]


def _clutter(b: _Builder, rng: np.random.Generator, x0, x1, y0, y1, density: float) -> None:
    """Sidewalk clutter of the block between kerbs ``[x0, x1] x [y0, y1]``, every
    ~7 m along each kerb with chance ``density``: hedges at the back of the
    walk, signs, pedestrians and bins near the kerb."""
    for kerb, (a, c), axis, outward in ((x0, (y0, y1), 0, -1), (x1, (y0, y1), 0, 1),
                                        (y0, (x0, x1), 1, -1), (y1, (x0, x1), 1, 1)):
        def point(across, along):
            return (kerb + outward * across, along) if axis == 0 else (along, kerb + outward * across)

        for along in np.arange(a + 4, c - 4, 7.0) + rng.uniform(-2.5, 2.5):
            if rng.random() >= density:
                continue
            kind = rng.choice(4, p=[0.3, 0.2, 0.35, 0.15])
            if kind == 0:  # a hedge along the back of the walk
                length, across = rng.uniform(2.0, 6.0), -rng.uniform(2.4, 3.0)
                (ax, ay), (bx, by) = point(across - 0.4, along), point(across + 0.4, along + length)
                green = _hsv(rng.uniform(0.22, 0.33), rng.uniform(0.5, 0.8), rng.uniform(0.2, 0.4))
                b.box((min(ax, bx), min(ay, by), 0.15), (max(ax, bx), max(ay, by), rng.uniform(0.8, 1.8)),
                      Material.CROWN, green, rng.uniform(0.8, 1.2))
            elif kind == 1:  # a sign: a post and a plate facing the street
                px, py = point(-0.35, along)
                top = rng.uniform(2.0, 2.8)
                b.cylinder(px, py, 0.04, 0.0, top, Material.POLE, (0.5, 0.5, 0.52))
                half = rng.uniform(0.25, 0.45)
                lo = (px - 0.03, py - half) if axis == 0 else (px - half, py - 0.03)
                hi = (px + 0.03, py + half) if axis == 0 else (px + half, py + 0.03)
                b.box((*lo, top), (*hi, top + 2 * half), Material.POLE,
                      _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))], 1.6)
            elif kind == 2:  # a pedestrian: a body and a head
                px, py = point(-rng.uniform(0.8, 2.2), along)
                height = rng.uniform(1.5, 1.9)
                clothes = _hsv(rng.random(), rng.uniform(0.0, 0.6), rng.uniform(0.1, 0.7))
                b.cylinder(px, py, rng.uniform(0.18, 0.26), 0.15, 0.15 + 0.87 * height, Material.PERSON, clothes)
                b.sphere((px, py, 0.15 + 0.93 * height), 0.11, Material.PERSON, (0.6, 0.45, 0.35))
            else:  # a bin
                px, py = point(-0.6, along)
                b.cylinder(px, py, rng.uniform(0.25, 0.35), 0.15, rng.uniform(0.9, 1.2), Material.POLE,
                           _hsv(rng.uniform(0.0, 1.0), 0.5, 0.35))


def _traffic(b: _Builder, rng: np.random.Generator, streets: Streets, cross: Streets, axis: int, near: np.ndarray,
             radius: float, density: float) -> None:
    """Vehicles standing in the driving lanes of ``streets`` (centre lines at
    ``position`` on ``axis``, running along the other axis), one chance in
    ``density`` every ~12 m of each lane, none at the ``cross`` streets'
    junctions, none where the drive ``near (n, 2)`` passes (within 1.2 m of
    its sides, 3 m of its ends) nor beyond ``radius`` of it: queued traffic
    and oncoming cars, a fifth of them vans or lorries."""
    lo_along, hi_along = cross.position[0], cross.position[-1]
    for position, lane in zip(streets.position, streets.lane_width):
        for side in (-1, 1):
            across = position + side * lane / 2
            for along in np.arange(lo_along, hi_along, 12.0) + rng.uniform(0, 12.0):
                if rng.random() >= density:
                    continue
                truck = rng.random() < 0.2
                length = rng.uniform(6.0, 11.0) if truck else rng.uniform(3.8, 4.8)
                width = rng.uniform(2.2, 2.5) if truck else rng.uniform(1.65, 1.9)
                height = rng.uniform(2.6, 3.6) if truck else rng.uniform(1.35, 1.55)
                mid = along + length / 2
                d_across, d_along = np.abs(near[:, axis] - across), np.abs(near[:, 1 - axis] - mid)
                on_path = ((d_across < width / 2 + 1.2) & (d_along < length / 2 + 3.0)).any()
                junction = np.abs(cross.position - mid) < cross.half_width + length / 2 + 1.0
                if junction.any() or on_path or np.hypot(d_across, d_along).min() > radius:
                    continue
                colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
                parts = [((across - width / 2, along, 0.3), (across + width / 2, along + length, 0.5 * height + 0.3),
                          Material.CAR_BODY)]
                if truck:  # a cab and a box body
                    parts += [((across - width / 2, along, 0.5 * height + 0.3), (across + width / 2, along + 2.0, 0.8 * height),
                               Material.CAR_CABIN),
                              ((across - width / 2, along + 2.2, 0.5 * height + 0.3), (across + width / 2, along + length, height),
                               Material.CAR_BODY)]
                else:
                    parts.append(((across - width / 2 + 0.08, along + 0.25 * length, 0.5 * height + 0.3),
                                  (across + width / 2 - 0.08, along + 0.75 * length, height), Material.CAR_CABIN))
                for wheel in (along + 0.8, along + length - 0.9):
                    parts.append(((across - width / 2 - 0.02, wheel - 0.35, 0.0), (across + width / 2 + 0.02, wheel + 0.35, 0.7),
                                  Material.WHEELS))
                for lo, hi, material in parts:
                    if axis == 1:  # the street runs along x: across is y
                        lo, hi = (lo[1], lo[0], lo[2]), (hi[1], hi[0], hi[2])
                    b.box(lo, hi, material, colour, rng.uniform(0.6, 1.6))


def build_scene(seed: int, sequence: int, streets: tuple[Streets, Streets], near: np.ndarray, radius: float,
                density: Density) -> Scene:
    """The blocks of the grid that come within ``radius`` of any of the points
    ``near (n, 2)`` (the vehicle's path), each block drawn from its own seed so
    a block looks the same whenever the path passes it again."""
    sx, sy = streets
    b = _Builder()
    for i in range(len(sx.position) - 1):
        x0, x1 = sx.position[i] + sx.half_width[i], sx.position[i + 1] - sx.half_width[i + 1]
        if np.abs(near[:, 0] - np.clip(near[:, 0], x0, x1)).min() > radius:
            continue
        for j in range(len(sy.position) - 1):
            y0, y1 = sy.position[j] + sy.half_width[j], sy.position[j + 1] - sy.half_width[j + 1]
            gap = np.hypot(near[:, 0] - np.clip(near[:, 0], x0, x1), near[:, 1] - np.clip(near[:, 1], y0, y1))
            if gap.min() > radius:
                continue
            parking = (sx.parking[i], sx.parking[i + 1], sy.parking[j], sy.parking[j + 1])
            _block(b, np.random.default_rng([seed, sequence, 13, i, j]), x0, x1, y0, y1, parking, density)
            if density.clutter:
                # Its own stream: with or without clutter, the rest of the world is the same.
                _clutter(b, np.random.default_rng([seed, sequence, 17, i, j]), x0, x1, y0, y1, density.clutter)
    if density.clutter:
        _traffic(b, np.random.default_rng([seed, sequence, 19]), sx, sy, 0, near, radius, density.clutter)
        _traffic(b, np.random.default_rng([seed, sequence, 23]), sy, sx, 1, near, radius, density.clutter)
    return b.freeze(sx, sy)
