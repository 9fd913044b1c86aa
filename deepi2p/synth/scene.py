"""Procedural street scenes, in one of two layouts: a Manhattan grid of roads
with blocks (``"grid"``, :func:`street_grid`), or one winding street of gentle
arcs at any heading, lined alike on both sides (``"winding"``,
:func:`winding_road`). Buildings, trees, poles and parked cars line the
streets, and optionally (``Density.clutter``) hedges, signs, pedestrians and
bins on the sidewalks and vehicles standing in the driving lanes.

World frame: metres, z up, the road surface is the plane z = 0. Every solid is
a box, a vertical cylinder or a sphere, so the ray caster
(:mod:`deepi2p.synth.raycast`) intersects it analytically. The grid's boxes
are axis-aligned, which is why its streets form a grid: buildings and cars
line up with the roads. The winding street's boxes are turned about their
vertical axis to face it.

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


def sample_path(pieces, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions ``(n, 2)``, headings ``(n,)`` and signed curvatures ``(n,)``
    (+ turning left) at arc lengths ``s (n,)`` of a path of ``pieces``:
    ``("line", start (2,), direction (2,), length)`` and ``("arc", centre (2,),
    radius, start angle, sweep sign (+1 counter-clockwise), length)``."""
    ends = np.cumsum([p[-1] for p in pieces])
    which = np.minimum(np.searchsorted(ends, s, side="right"), len(pieces) - 1)
    u = s - (ends[which] - np.array([p[-1] for p in pieces])[which])
    xy, heading, curvature = np.zeros((len(s), 2)), np.zeros(len(s)), np.zeros(len(s))
    for k, piece in enumerate(pieces):
        m = which == k
        if piece[0] == "line":
            _, start, direction, _ = piece
            xy[m] = start + u[m, None] * direction
            heading[m] = np.arctan2(direction[1], direction[0])
        else:
            _, centre, radius, a0, sweep, _ = piece
            angle = a0 + sweep * u[m] / radius
            xy[m] = centre + radius * np.stack([np.cos(angle), np.sin(angle)], 1)
            heading[m] = angle + sweep * np.pi / 2
            curvature[m] = sweep / radius
    return xy, heading, curvature


@dataclass(frozen=True)
class Road:
    """The winding street: ``street``, its cross-section (:class:`Streets` of
    one street at ``position`` 0), along a centre line of :func:`sample_path`
    ``pieces`` whose first point is at arc length ``begin``."""

    pieces: tuple
    street: Streets
    begin: float

    @property
    def end(self) -> float:
        """The arc length of the centre line's last point."""
        return self.begin + sum(p[-1] for p in self.pieces)

    def at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:func:`sample_path` of the centre line at arc lengths ``s (n,)``."""
        return sample_path(self.pieces, np.asarray(s, np.float64) - self.begin)

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Offset ``(n,)`` of the points ``xy (n, 2)`` from the centre line (+ to
        its left) and the arc length ``(n,)`` of the centre line's nearest point."""
        best = np.full(len(xy), np.inf)
        offset, along = np.zeros(len(xy)), np.zeros(len(xy))
        start = self.begin
        for piece in self.pieces:
            length = piece[-1]
            if piece[0] == "line":
                _, origin, direction, _ = piece
                rel = xy - origin
                u = rel @ direction
                side = direction[0] * rel[:, 1] - direction[1] * rel[:, 0]
            else:
                _, centre, radius, a0, sweep, _ = piece
                rel = xy - centre
                # The angle from the arc's start, wrapped to within half a turn of the arc's middle.
                half = length / radius / 2
                angle = np.mod(sweep * (np.arctan2(rel[:, 1], rel[:, 0]) - a0) - half + np.pi, 2 * np.pi) - np.pi + half
                u = radius * angle
                side = sweep * (radius - np.hypot(rel[:, 0], rel[:, 1]))
            clipped = np.clip(u, 0.0, length)
            distance = np.hypot(u - clipped, side)
            better = distance < best
            best[better], offset[better], along[better] = distance[better], side[better], start + clipped[better]
            start += length
        return offset, along


@dataclass(frozen=True)
class Scene:
    """The solids of one sequence's world and their per-object tables.

    Primitives: ``box_lo, box_hi (B, 3)`` corners of boxes turned by
    ``box_yaw (B,)`` (radians, counter-clockwise; 0 for an axis-aligned box)
    about their vertical centre line; ``cylinders (C, 5)`` as ``cx, cy,
    radius, z0, z1``; ``spheres (S, 4)`` as ``cx, cy, cz, radius``.
    Per object id (``n = 2 + B + C + S``): ``material (n,)`` int8,
    ``colour (n, 3)`` float32 RGB in [0, 1], ``reflectance (n,)`` float32 (a
    per-object factor on the material's lidar reflectance) and ``style (n, 6)``
    float32 texture parameters (buildings: floor height, window pitch, window
    width and height fractions, facade style, phase; sidewalks: walk width).
    ``streets``: the grid's two families (the first runs along y, its centre
    lines at fixed x; the second along x) or the winding :class:`Road`.
    """

    box_lo: np.ndarray
    box_hi: np.ndarray
    box_yaw: np.ndarray
    cylinders: np.ndarray
    spheres: np.ndarray
    material: np.ndarray
    colour: np.ndarray
    reflectance: np.ndarray
    style: np.ndarray
    streets: tuple[Streets, Streets] | Road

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
        box_lo, box_hi = self.box_lo.astype(np.float64), self.box_hi.astype(np.float64)
        turned = np.flatnonzero(self.box_yaw)
        if len(turned):
            centre, half = (box_lo[turned] + box_hi[turned]) / 2, (box_hi[turned] - box_lo[turned]) / 2
            cos, sin = np.abs(np.cos(self.box_yaw[turned])), np.abs(np.sin(self.box_yaw[turned]))
            half[:, 0], half[:, 1] = cos * half[:, 0] + sin * half[:, 1], sin * half[:, 0] + cos * half[:, 1]
            box_lo[turned], box_hi[turned] = centre - half, centre + half
        lo = np.concatenate([box_lo, np.stack([c[:, 0] - c[:, 2], c[:, 1] - c[:, 2], c[:, 3]], 1), s[:, :3] - s[:, 3:]])
        hi = np.concatenate([box_hi, np.stack([c[:, 0] + c[:, 2], c[:, 1] + c[:, 2], c[:, 4]], 1), s[:, :3] + s[:, 3:]])
        return lo.astype(np.float64), hi.astype(np.float64)


def street_grid(seed: int, sequence: int, extent: float) -> tuple[Streets, Streets]:
    """The two street families covering ``[-extent, extent]`` on both axes.

    Block lengths (55-110 m), lane widths and parking lanes are drawn per
    street from its own seed, so the grid does not depend on ``extent``.
    """
    families = []
    count = int(np.ceil(extent / 55.0)) + 1
    for axis in range(2):
        gap = np.array(
            [55.0 + 55.0 * np.random.default_rng([seed, sequence, 11, axis, m]).random() for m in range(2 * count)]
        )
        # Street `count` (the middle one) passes through the origin.
        position = np.concatenate([[0.0], np.cumsum(gap)]) - gap[:count].sum()
        draws = np.array([np.random.default_rng([seed, sequence, 12, axis, k]).random(2) for k in range(2 * count + 1)])
        lane = 3.0 + 0.7 * draws[:, 0]
        parking = draws[:, 1] < 0.7
        families.append(Streets(position, lane + np.where(parking, 2.3, 0.7), lane, parking))
    return families[0], families[1]


# The winding street's direction stays within this of its mean heading, so it never doubles back on itself.
WANDER = np.radians(40.0)


def winding_road(seed: int, sequence: int, behind: float, ahead: float) -> Road:
    """A winding street covering arc lengths ``[-behind, ahead]``: straights
    of 10-80 m between arcs of 100-400 m radius that turn 10-40 degrees left or
    right with even odds, its mean heading uniform and its direction within
    :data:`WANDER` of it. Lane width and parking are drawn as a grid street's."""
    rng = np.random.default_rng([seed, sequence, 14])
    lane, parking = 3.0 + 0.7 * rng.random(), rng.random() < 0.7
    street = Streets(np.zeros(1), np.array([lane + (2.3 if parking else 0.7)]), np.array([lane]), np.array([parking]))
    mean = rng.uniform(-np.pi, np.pi)
    heading = mean + rng.uniform(-WANDER, WANDER)
    point, pieces, length = np.zeros(2), [], 0.0
    while length < behind + ahead:
        direction = np.array([np.cos(heading), np.sin(heading)])
        run = rng.uniform(10.0, 80.0)
        pieces.append(("line", point, direction, run))
        point = point + run * direction
        radius, turn = rng.uniform(100.0, 400.0), rng.uniform(np.radians(10.0), np.radians(40.0))
        sweep = 1.0 if rng.random() < 0.5 else -1.0
        if abs(heading + sweep * turn - mean) > WANDER:
            sweep = -sweep
        centre = point + sweep * radius * np.array([-direction[1], direction[0]])
        a0 = np.arctan2(*(point - centre)[::-1])
        pieces.append(("arc", centre, radius, a0, sweep, radius * turn))
        point = centre + radius * np.array([np.cos(a0 + sweep * turn), np.sin(a0 + sweep * turn)])
        heading += sweep * turn
        length += run + radius * turn
    return Road(tuple(pieces), street, -behind)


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

    def box(self, lo, hi, material, colour, reflectance=1.0, style=(0.0,) * 6, yaw=0.0) -> None:
        self.boxes.append((lo, hi, material, colour, reflectance, style, yaw))

    def cylinder(self, cx, cy, radius, z0, z1, material, colour, reflectance=1.0) -> None:
        self.cylinders.append(((cx, cy, radius, z0, z1), material, colour, reflectance))

    def sphere(self, centre, radius, material, colour, reflectance=1.0) -> None:
        self.spheres.append(((*centre, radius), material, colour, reflectance))

    def freeze(self, streets: tuple[Streets, Streets] | Road) -> Scene:
        def table(rows, width):
            return np.array(rows, dtype=np.float32).reshape(-1, width)

        attributes = [(m, c, r, s) for _, _, m, c, r, s, _ in self.boxes]
        attributes += [(m, c, r, (0.0,) * 6) for _, m, c, r in self.cylinders + self.spheres]
        head = [(Material.SKY, (0.0, 0.0, 0.0), 0.0, (0.0,) * 6), (Material.ROAD, (0.3, 0.3, 0.3), 1.0, (0.0,) * 6)]
        attributes = head + attributes
        return Scene(
            box_lo=table([b[0] for b in self.boxes], 3),
            box_hi=table([b[1] for b in self.boxes], 3),
            box_yaw=np.array([b[6] for b in self.boxes], dtype=np.float32),
            cylinders=table([c[0] for c in self.cylinders], 5),
            spheres=table([s[0] for s in self.spheres], 4),
            material=np.array([a[0] for a in attributes], dtype=np.int8),
            colour=table([a[1] for a in attributes], 3),
            reflectance=np.array([a[2] for a in attributes], dtype=np.float32),
            style=table([a[3] for a in attributes], 6),
            streets=streets,
        )


class _AxisFrame:
    """A grid street's coordinates: ``across`` it is the world axis ``axis``,
    ``along`` it the other one; its boxes stay axis-aligned."""

    def __init__(self, axis: int) -> None:
        self.axis = axis

    def point(self, across, along):
        """World ``(x, y)`` of a point."""
        return (across, along) if self.axis == 0 else (along, across)

    def box(self, b: _Builder, lo, hi, *attributes) -> None:
        """Adds the box of corners ``lo, hi`` as ``(across, along, z)``, with :meth:`_Builder.box`'s ``attributes``."""
        if self.axis == 1:
            lo, hi = (lo[1], lo[0], lo[2]), (hi[1], hi[0], hi[2])
        b.box(lo, hi, *attributes)


_AXES = (_AxisFrame(0), _AxisFrame(1))


class _RoadFrame:
    """The winding street's coordinates: ``across`` is the offset from its
    centre line (+ to the left), ``along`` the arc length; its boxes turn to
    face the street."""

    def __init__(self, road: Road) -> None:
        self.road = road

    def _at(self, across, along):
        xy, heading, curvature = (v[0] for v in self.road.at([along]))
        return xy[0] - across * np.sin(heading), xy[1] + across * np.cos(heading), heading, curvature

    def point(self, across, along):
        """World ``(x, y)`` of a point."""
        return self._at(across, along)[:2]

    def box(self, b: _Builder, lo, hi, *attributes) -> None:
        """Adds the box of corners ``lo, hi`` as ``(across, along, z)``, with :meth:`_Builder.box`'s ``attributes``,
        turned to the street's heading at its middle."""
        across, along = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
        x, y, heading, curvature = self._at(across, along)
        width = hi[0] - lo[0]
        # On an arc the box spans the street's arc length at its far side, so boxes laid end to end leave no gap.
        length = (hi[1] - lo[1]) * (1.0 - curvature * across + abs(curvature) * width / 2)
        b.box((x - length / 2, y - width / 2, lo[2]), (x + length / 2, y + width / 2, hi[2]), *attributes, yaw=heading)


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


_CAR_COLOURS = [
    (0.92, 0.92, 0.9),
    (0.08, 0.08, 0.09),
    (0.6, 0.62, 0.65),
    (0.35, 0.36, 0.38),
    (0.65, 0.08, 0.07),
    (0.1, 0.2, 0.5),
    (0.12, 0.3, 0.18),
    (0.8, 0.65, 0.2),
]


def _building(b: _Builder, rng: np.random.Generator, frame, lo, hi, density: Density) -> None:
    """A building on the plot ``lo, hi`` (``(across, along)`` of ``frame``) with chance ``density.buildings``."""
    if rng.random() >= density.buildings:
        return
    kind = rng.random()
    height = rng.uniform(5, 15) if kind < 0.6 else rng.uniform(15, 35) if kind < 0.9 else rng.uniform(35, 60)
    style = rng.choice(3, p=[0.55, 0.25, 0.2])
    params = (
        rng.uniform(2.8, 3.8),
        rng.uniform(1.8, 4.0),
        rng.uniform(0.35, 0.75),
        rng.uniform(0.4, 0.65),
        style,
        rng.random(),
    )
    frame.box(
        b,
        (lo[0], lo[1], 0.0),
        (hi[0], hi[1], height),
        Material.BUILDING,
        _facade_colour(rng),
        rng.uniform(0.7, 1.3),
        params,
    )


def _frontage(b: _Builder, rng: np.random.Generator, frame, front, first, last, inward, deep, density: Density) -> None:
    """Buildings side by side along the front line at ``front`` (across
    ``frame``) from ``first`` to ``last`` (along it), each set back from the
    line by up to 3 m towards ``inward`` (a sign) and up to ``deep`` deep."""
    s = first + rng.uniform(0.5, 4)
    while s < last - 8:
        width = min(rng.uniform(8, 30), last - s)
        setback = rng.uniform(0, 3)
        depth = rng.uniform(8, deep)
        near, far = sorted((front + inward * setback, front + inward * depth))
        _building(b, rng, frame, (near, s), (far, s + width), density)
        s += width + rng.uniform(0.5, 6)


def _kerbside(b: _Builder, rng: np.random.Generator, frame, kerb, a, c, outward, cars, walk, density: Density) -> None:
    """Street furniture along the kerb at ``kerb`` (across ``frame``) from
    ``a`` to ``c`` (along it), the street towards ``outward`` (a sign): poles
    and trees on the ``walk`` metres of sidewalk, and when ``cars`` (the street
    has parking lanes) cars parked in the parking lane."""
    for along in np.arange(a + 10, c - 10, 25.0) + rng.uniform(-3, 3):
        if rng.random() < density.poles:
            px, py = frame.point(kerb + outward * -0.5, along)
            b.cylinder(px, py, rng.uniform(0.08, 0.16), 0.0, rng.uniform(4.0, 8.0), Material.POLE, (0.45, 0.46, 0.48))
    for along in np.arange(a + 7, c - 7, 11.0) + rng.uniform(-2, 2):
        if rng.random() < density.trees:
            px, py = frame.point(kerb + outward * -rng.uniform(1.0, min(2.0, walk - 0.8)), along)
            trunk = rng.uniform(2.2, 4.0)
            radius = rng.uniform(1.4, 2.8)
            green = _hsv(rng.uniform(0.2, 0.33), rng.uniform(0.45, 0.75), rng.uniform(0.25, 0.5))
            b.cylinder(px, py, rng.uniform(0.12, 0.25), 0.0, trunk + 0.3 * radius, Material.TRUNK, (0.33, 0.24, 0.16))
            b.sphere((px, py, trunk + 0.7 * radius), radius, Material.CROWN, green, rng.uniform(0.8, 1.2))
    if not cars:
        return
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
        parts = [
            ((lat[0], start, 0.3), (lat[1], start + length, body_top), Material.CAR_BODY),
            ((lat[0] + 0.08, cab[0], body_top), (lat[1] - 0.08, cab[1], roof), Material.CAR_CABIN),
        ]
        for centre in (start + 0.75, start + length - 0.8):
            parts.append(((lat[0] - 0.02, centre - 0.32, 0.0), (lat[1] + 0.02, centre + 0.32, 0.64), Material.WHEELS))
        for lo, hi, material in parts:
            frame.box(b, lo, hi, material, colour, shine)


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
            _building(b, rng, _AXES[0], (xs[0], ys[0]), (xs[1], ys[1]), density)
    # The frontages between the corner buildings: (front line, start, end), axis of the front's normal, inward sign.
    sides = [((zx0, zy0, zy1), 0, 1), ((zx1, zy0, zy1), 0, -1), ((zy0, zx0, zx1), 1, 1), ((zy1, zx0, zx1), 1, -1)]
    for (front, start, end), normal_axis, inward in sides:
        _frontage(b, rng, _AXES[normal_axis], front, start + deep, end - deep, inward, deep, density)
    # (kerb coordinate, span, axis of the kerb's normal, outward sign, parking) of each kerb.
    kerb_lines = [
        (x0, (y0, y1), 0, -1, parking[0]),
        (x1, (y0, y1), 0, 1, parking[1]),
        (y0, (x0, x1), 1, -1, parking[2]),
        (y1, (x0, x1), 1, 1, parking[3]),
    ]
    for kerb, (a, c), axis, outward, cars in kerb_lines:
        _kerbside(b, rng, _AXES[axis], kerb, a, c, outward, cars, walk, density)


_SIGN_COLOURS = [(0.75, 0.1, 0.1), (0.1, 0.25, 0.7), (0.9, 0.9, 0.88), (0.9, 0.75, 0.1)]


def _kerb_clutter(b: _Builder, rng: np.random.Generator, frame, kerb, a, c, outward, density: float) -> None:
    """Sidewalk clutter along the kerb at ``kerb`` (across ``frame``) from
    ``a`` to ``c`` (along it), the street towards ``outward`` (a sign), every
    ~7 m with chance ``density``: hedges at the back of the walk, signs,
    pedestrians and bins near the kerb."""
    for along in np.arange(a + 4, c - 4, 7.0) + rng.uniform(-2.5, 2.5):
        if rng.random() >= density:
            continue
        kind = rng.choice(4, p=[0.3, 0.2, 0.35, 0.15])
        if kind == 0:  # a hedge along the back of the walk
            length, across = rng.uniform(2.0, 6.0), -rng.uniform(2.4, 3.0)
            ends = kerb + outward * (across - 0.4), kerb + outward * (across + 0.4)
            green = _hsv(rng.uniform(0.22, 0.33), rng.uniform(0.5, 0.8), rng.uniform(0.2, 0.4))
            frame.box(
                b,
                (min(ends), along, 0.15),
                (max(ends), along + length, rng.uniform(0.8, 1.8)),
                Material.CROWN,
                green,
                rng.uniform(0.8, 1.2),
            )
        elif kind == 1:  # a sign: a post and a plate facing the street
            across = kerb + outward * -0.35
            px, py = frame.point(across, along)
            top = rng.uniform(2.0, 2.8)
            b.cylinder(px, py, 0.04, 0.0, top, Material.POLE, (0.5, 0.5, 0.52))
            half = rng.uniform(0.25, 0.45)
            frame.box(
                b,
                (across - 0.03, along - half, top),
                (across + 0.03, along + half, top + 2 * half),
                Material.POLE,
                _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))],
                1.6,
            )
        elif kind == 2:  # a pedestrian: a body and a head
            px, py = frame.point(kerb + outward * -rng.uniform(0.8, 2.2), along)
            height = rng.uniform(1.5, 1.9)
            clothes = _hsv(rng.random(), rng.uniform(0.0, 0.6), rng.uniform(0.1, 0.7))
            b.cylinder(px, py, rng.uniform(0.18, 0.26), 0.15, 0.15 + 0.87 * height, Material.PERSON, clothes)
            b.sphere((px, py, 0.15 + 0.93 * height), 0.11, Material.PERSON, (0.6, 0.45, 0.35))
        else:  # a bin
            px, py = frame.point(kerb + outward * -0.6, along)
            b.cylinder(
                px,
                py,
                rng.uniform(0.25, 0.35),
                0.15,
                rng.uniform(0.9, 1.2),
                Material.POLE,
                _hsv(rng.uniform(0.0, 1.0), 0.5, 0.35),
            )


def _clutter(b: _Builder, rng: np.random.Generator, x0, x1, y0, y1, density: float) -> None:
    """:func:`_kerb_clutter` along the four kerbs of the block between kerbs ``[x0, x1] x [y0, y1]``."""
    for kerb, (a, c), axis, outward in (
        (x0, (y0, y1), 0, -1),
        (x1, (y0, y1), 0, 1),
        (y0, (x0, x1), 1, -1),
        (y1, (x0, x1), 1, 1),
    ):
        _kerb_clutter(b, rng, _AXES[axis], kerb, a, c, outward, density)


def _vehicle_size(rng: np.random.Generator) -> tuple[bool, float, float, float]:
    """Whether a standing vehicle is a van or lorry (a fifth are), and its length, width and height."""
    truck = rng.random() < 0.2
    length = rng.uniform(6.0, 11.0) if truck else rng.uniform(3.8, 4.8)
    width = rng.uniform(2.2, 2.5) if truck else rng.uniform(1.65, 1.9)
    height = rng.uniform(2.6, 3.6) if truck else rng.uniform(1.35, 1.55)
    return truck, length, width, height


def _vehicle(
    b: _Builder, rng: np.random.Generator, frame, across, along, truck, length, width, height, flip: bool = False
) -> None:
    """A vehicle standing in a lane of ``frame``, its middle at ``across`` and
    its rear at ``along`` (its front when ``flip``): a car, or a lorry with a
    cab and a box body (:func:`_vehicle_size`)."""
    colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
    parts = [
        ((across - width / 2, along, 0.3), (across + width / 2, along + length, 0.5 * height + 0.3), Material.CAR_BODY)
    ]
    if truck:  # a cab and a box body
        parts += [
            (
                (across - width / 2, along, 0.5 * height + 0.3),
                (across + width / 2, along + 2.0, 0.8 * height),
                Material.CAR_CABIN,
            ),
            (
                (across - width / 2, along + 2.2, 0.5 * height + 0.3),
                (across + width / 2, along + length, height),
                Material.CAR_BODY,
            ),
        ]
    else:
        parts.append(
            (
                (across - width / 2 + 0.08, along + 0.25 * length, 0.5 * height + 0.3),
                (across + width / 2 - 0.08, along + 0.75 * length, height),
                Material.CAR_CABIN,
            )
        )
    for wheel in (along + 0.8, along + length - 0.9):
        parts.append(
            (
                (across - width / 2 - 0.02, wheel - 0.35, 0.0),
                (across + width / 2 + 0.02, wheel + 0.35, 0.7),
                Material.WHEELS,
            )
        )
    for lo, hi, material in parts:
        if flip:  # mirrored about the vehicle's middle
            lo, hi = (lo[0], 2 * along + length - hi[1], lo[2]), (hi[0], 2 * along + length - lo[1], hi[2])
        frame.box(b, lo, hi, material, colour, rng.uniform(0.6, 1.6))


def _traffic(
    b: _Builder,
    rng: np.random.Generator,
    streets: Streets,
    cross: Streets,
    axis: int,
    near: np.ndarray,
    radius: float,
    density: float,
) -> None:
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
                truck, length, width, height = _vehicle_size(rng)
                mid = along + length / 2
                d_across, d_along = np.abs(near[:, axis] - across), np.abs(near[:, 1 - axis] - mid)
                on_path = ((d_across < width / 2 + 1.2) & (d_along < length / 2 + 3.0)).any()
                junction = np.abs(cross.position - mid) < cross.half_width + length / 2 + 1.0
                if junction.any() or on_path or np.hypot(d_across, d_along).min() > radius:
                    continue
                _vehicle(b, rng, _AXES[axis], across, along, truck, length, width, height)


# Metres of lawn behind the winding street's sidewalks: more than its buildings' 20 m depth.
LAWN = 25.0


def _road_ground(b: _Builder, road: Road, kerb, inward, walk) -> None:
    """The raised ground along one side of the winding street: its sidewalk,
    ``walk`` metres from the kerb at ``kerb`` towards ``inward`` (a sign), and
    the lawn behind it, one box per straight and per at most 8 m of an arc."""
    frame, ends = _RoadFrame(road), [road.begin]
    for piece in road.pieces:
        parts = 1 if piece[0] == "line" else int(np.ceil(piece[-1] / 8.0))
        ends += (ends[-1] + piece[-1] * np.arange(1, parts + 1) / parts).tolist()
    for a, c in zip(ends[:-1], ends[1:]):
        # Paving where the distance to the box's edge is under style[0]: the whole walk, none of the lawn.
        for near, far, paving in ((0.0, walk, walk), (walk, walk + LAWN, 0.0)):
            u, v = sorted((kerb + inward * near, kerb + inward * far))
            frame.box(b, (u, a, 0.0), (v, c, 0.15), Material.SIDEWALK, (0.62, 0.61, 0.58), 1.0, (paving, 0, 0, 0, 0, 0))


def _road_traffic(b: _Builder, rng: np.random.Generator, road: Road, near: np.ndarray, density: float) -> None:
    """Vehicles standing in both lanes of the winding street as :func:`_traffic`
    stands them in the grid's, each facing either way with even odds."""
    offset, along_near = road.nearest(near)
    frame, lane = _RoadFrame(road), road.street.lane_width[0]
    for side in (-1, 1):
        across = side * lane / 2
        for along in np.arange(road.begin, road.end, 12.0) + rng.uniform(0, 12.0):
            if rng.random() >= density:
                continue
            truck, length, width, height = _vehicle_size(rng)
            mid = along + length / 2
            if ((np.abs(offset - across) < width / 2 + 1.2) & (np.abs(along_near - mid) < length / 2 + 3.0)).any():
                continue
            _vehicle(b, rng, frame, across, along, truck, length, width, height, flip=rng.random() < 0.5)


def _road_scene(seed: int, sequence: int, road: Road, near: np.ndarray, density: Density) -> Scene:
    """The winding street and both its sides, each drawn as the other (from a
    stream of its own), so nothing tells the street's left side from its right."""
    b, frame = _Builder(), _RoadFrame(road)
    for k, side in enumerate((-1.0, 1.0)):
        rng = np.random.default_rng([seed, sequence, 13, k])
        walk = rng.uniform(2.5, 4.5)
        kerb = side * road.street.half_width[0]
        _road_ground(b, road, kerb, side, walk)
        _frontage(b, rng, frame, kerb + side * walk, road.begin, road.end, side, 20.0, density)
        _kerbside(b, rng, frame, kerb, road.begin, road.end, -side, road.street.parking[0], walk, density)
        if density.clutter:
            _kerb_clutter(
                b,
                np.random.default_rng([seed, sequence, 17, k]),
                frame,
                kerb,
                road.begin,
                road.end,
                -side,
                density.clutter,
            )
    if density.clutter:
        _road_traffic(b, np.random.default_rng([seed, sequence, 19]), road, near, density.clutter)
    return b.freeze(road)


def build_scene(
    seed: int, sequence: int, streets: tuple[Streets, Streets] | Road, near: np.ndarray, radius: float, density: Density
) -> Scene:
    """The scene around the points ``near (n, 2)`` (the vehicle's path). In
    the grid, the blocks that come within ``radius`` of any of them, each block
    drawn from its own seed so a block looks the same whenever the path passes
    it again; on a winding :class:`Road`, the whole street."""
    if isinstance(streets, Road):
        return _road_scene(seed, sequence, streets, near, density)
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
    return b.freeze(streets)
