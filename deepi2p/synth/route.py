"""The vehicle's drive: through the street grid in right-hand lanes, with 90
degree turns at intersections on circular arcs, or along the winding street in
either lane; a frame about every metre."""

from __future__ import annotations

import numpy as np

from .scene import Road, Streets, sample_path
from .sensors import KITTI_TR

# Mounting height of the HDL-64E on the KITTI car (the camera sits ~8 cm lower).
LIDAR_HEIGHT = 1.73
LANE_CHANGE = 30.0  # metres over which the vehicle moves to the other lane of the winding street
# The cameras look up by this much from the velodyne's horizon (KITTI's Tr: the optical axis' z component).
MOUNT_PITCH = float(np.arcsin(KITTI_TR[2, 2]))
# On the winding street the camera's optical axis rises and falls about level by up to this much, as the road's
# grade would: the ground's tilt in the camera frame (real KITTI frames: -1.3 to +0.8 deg, sd 0.55) then says
# nothing of which way along the street it looks. Over the grid's level streets the constant MOUNT_PITCH does.
GRADE_PITCH = np.radians(0.8)

_DIRECTIONS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # E, N, W, S; +1 = a left turn


def _intersections(streets: tuple[Streets, Streets], rng: np.random.Generator, length: float) -> list[tuple[int, int]]:
    """Grid nodes ``(i, j)`` visited in order, from the middle node heading east,
    until the path is ``length`` metres long; turns prefer unvisited nodes."""
    sx, sy = streets
    node, heading = (len(sx.position) // 2, len(sy.position) // 2), 0
    nodes, visited, travelled = [node], {node}, 0.0
    while travelled < length:
        options = []
        for turn, weight in ((0, 0.5), (1, 0.25), (-1, 0.25)):
            h = (heading + turn) % 4
            nxt = (node[0] + _DIRECTIONS[h][0], node[1] + _DIRECTIONS[h][1])
            if 0 <= nxt[0] < len(sx.position) and 0 <= nxt[1] < len(sy.position):
                options.append((h, nxt, weight * (0.05 if nxt in visited else 1.0)))
        weights = np.array([o[2] for o in options])
        heading, nxt, _ = options[rng.choice(len(options), p=weights / weights.sum())]
        travelled += abs(sx.position[nxt[0]] - sx.position[node[0]]) + abs(sy.position[nxt[1]] - sy.position[node[1]])
        node = nxt
        nodes.append(node)
        visited.add(node)
    return nodes


def _lane_path(streets: tuple[Streets, Streets], nodes: list[tuple[int, int]], rng: np.random.Generator):
    """Pieces of the lane centre line: ``("line", start (2,), direction (2,), length)``
    and ``("arc", centre (2,), radius, start angle, sweep sign, length)``."""
    sx, sy = streets
    points = np.array([[sx.position[i], sy.position[j]] for i, j in nodes])
    directions = np.sign(np.diff(points, axis=0))
    # A move along x drives on a street of the y family and vice versa.
    offset = np.array([sy.lane_width[j] / 2 if d[0] else sx.lane_width[i] / 2 for (i, j), d in zip(nodes, directions)])
    right = np.stack([directions[:, 1], -directions[:, 0]], 1)
    corners = [points[0] + offset[0] * right[0]]
    turns = []
    for k in range(1, len(directions)):
        if (directions[k] == directions[k - 1]).all():
            continue
        corners.append(points[k] + offset[k - 1] * right[k - 1] + offset[k] * right[k])
        # +1: a left (counter-clockwise) turn, on a wider arc as it crosses the oncoming lane.
        (ax, ay), (bx, by) = directions[k - 1], directions[k]
        sweep = float(ax * by - ay * bx)
        turns.append(
            (directions[k - 1], directions[k], rng.uniform(9, 13) if sweep > 0 else rng.uniform(5.5, 8), sweep)
        )
    corners.append(points[-1] + offset[-1] * right[-1])
    pieces, start = [], corners[0]
    for corner, (d_in, d_out, radius, sweep) in zip(corners[1:-1], turns):
        entry, exit_ = corner - radius * d_in, corner + radius * d_out
        pieces.append(("line", start, d_in, float(np.linalg.norm(entry - start))))
        centre = entry + radius * d_out
        a0 = np.arctan2(*(entry - centre)[::-1])
        pieces.append(("arc", centre, radius, a0, sweep, radius * np.pi / 2))
        start = exit_
    end = corners[-1]
    direction = (end - start) / np.linalg.norm(end - start)
    pieces.append(("line", start, direction, float(np.linalg.norm(end - start))))
    return pieces


def _lanes(road: Road, s: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``(n, 2)`` and headings ``(n,)`` at arc lengths ``s (n,)`` of
    the winding street, in either lane: the vehicle keeps to the left or the
    right of the centre line (even odds) for 100-400 m at a time, changing
    lanes over :data:`LANE_CHANGE` metres."""
    ends, sides = [s[0]], [1.0 if rng.random() < 0.5 else -1.0]
    while ends[-1] <= s[-1]:
        ends.append(ends[-1] + rng.uniform(100.0, 400.0))
        sides.append(1.0 if rng.random() < 0.5 else -1.0)
    stretch = np.searchsorted(ends, s, side="right") - 1
    sides = np.array(sides)
    before = sides[np.maximum(stretch - 1, 0)]
    u = np.clip((s - np.array(ends)[stretch]) / LANE_CHANGE, 0.0, 1.0)
    # A smoothstep from the previous stretch's side to this one's, and its slope.
    half_lane = road.street.lane_width[0] / 2
    offset = half_lane * (before + (sides[stretch] - before) * u * u * (3 - 2 * u))
    slope = half_lane * (sides[stretch] - before) * 6 * u * (1 - u) / LANE_CHANGE
    xy, heading, _ = road.at(s)
    xy = xy + offset[:, None] * np.stack([-np.sin(heading), np.cos(heading)], 1)
    return xy, heading + np.arctan(slope)


def _rotation(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, ``(n, 3, 3)`` from angles ``(n,)``."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )


def route_length(frames: int, spacing: float) -> float:
    """Metres of intersection-to-intersection street planned for a drive of
    ``frames`` frames: enough for its start offset, its +10% spacing jitter and
    the corners its turning arcs cut (under 10% of the length)."""
    return 1.15 * (30.0 + 1.1 * spacing * frames) + 60.0


def drive(streets: tuple[Streets, Streets] | Road, seed: int, sequence: int, frames: int, spacing: float) -> np.ndarray:
    """Velodyne poses ``T_world_velo (frames, 4, 4)`` float64 along a random
    drive through the grid ``streets``, or along a winding :class:`Road` from
    its arc length 10-30 m.

    Frames are ``spacing`` metres apart (+-10%); the vehicle weaves gently in
    its lane (+-0.2 m) and rolls and pitches by a fraction of a degree, so
    poses are full 6-DoF like a real drive. On the winding street the pitch
    holds the cameras' optical axis within :data:`GRADE_PITCH` of level,
    looking up as often as down.
    """
    rng = np.random.default_rng([seed, sequence, 21])
    start = rng.uniform(10.0, 30.0)
    steps = spacing * rng.uniform(0.9, 1.1, frames)
    s = start + np.concatenate([[0.0], np.cumsum(steps[:-1])])
    if isinstance(streets, Road):
        xy, heading = _lanes(streets, s, rng)
    else:
        pieces = _lane_path(streets, _intersections(streets, rng, route_length(frames, spacing)), rng)
        xy, heading, _ = sample_path(pieces, s)
    wave, phase = rng.uniform(60, 120, 4), rng.uniform(0, 2 * np.pi, 4)
    weave = 0.2 * np.sin(2 * np.pi * s / wave[0] + phase[0])
    # The weave's slope turns the vehicle a little, as steering would.
    heading = heading + np.arctan(0.2 * 2 * np.pi / wave[0] * np.cos(2 * np.pi * s / wave[0] + phase[0]))
    left = np.stack([-np.sin(heading), np.cos(heading)], 1)
    xy = xy + weave[:, None] * left
    roll = np.radians(0.4) * np.sin(2 * np.pi * s / wave[1] + phase[1])
    if isinstance(streets, Road):
        # Positive pitch lowers the nose: MOUNT_PITCH of it levels the cameras.
        pitch = MOUNT_PITCH + GRADE_PITCH * np.sin(2 * np.pi * s / wave[2] + phase[2])
    else:
        pitch = np.radians(0.4) * np.sin(2 * np.pi * s / wave[2] + phase[2])
    z = LIDAR_HEIGHT + 0.02 * np.sin(2 * np.pi * s / wave[3] + phase[3])
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, :3, :3] = _rotation(roll, pitch, heading)
    poses[:, :3, 3] = np.column_stack([xy, z])
    return poses
