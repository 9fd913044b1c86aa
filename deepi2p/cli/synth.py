"""``deepi2p synth``: write a synthetic street world in the KITTI Odometry layout."""

from __future__ import annotations

import argparse
import os
import sys

from ..synth.render import LAYOUTS, SynthConfig
from ..synth.scene import Density
from ..synth.writer import generate

_DESCRIPTION = """\
Write procedural street scenes as a KITTI Odometry dataset:

  OUT/sequences/XX/velodyne/NNNNNN.bin  float32 (N, 4) x, y, z, reflectance (velodyne frame)
  OUT/sequences/XX/image_2/NNNNNN.png   camera 2 (left) colour image
  OUT/sequences/XX/image_3/NNNNNN.png   with --cameras 2 3: camera 3 (right) colour image
  OUT/sequences/XX/depth_C/NNNNNN.png   with --depth: camera C's depth, uint16 metres x 256 (0: sky)
  OUT/sequences/XX/calib.txt            P0..P3, Tr (velodyne -> rectified camera 0), KITTI's values
  OUT/poses/XX.txt                      camera 0 -> world per frame (world = first frame's camera 0)

A vehicle drives a Manhattan grid of streets (buildings with windows, trees,
poles, parked cars), a frame about every --frame-spacing metres, turning at
intersections (or, with --layout winding, one street of gentle arcs). An
HDL-64E-like lidar (beams from +2 to -24.8 deg, 360 deg, --columns shots per
turn) and the cameras ray-cast the same scene, so the points of a scan
project onto the objects they hit. The output depends only on
the options (not on --workers): the same seed gives the same bytes.
"""

_EPILOG = """\
OUT must be absent or empty. --overwrite first removes what a previous run
wrote there (sequences/, poses/, preview/, synth.json) and nothing else;
--resume continues an interrupted run with the same options, keeping its
complete frames. Nothing outside OUT is written or deleted.

example: deepi2p synth --out data/synthetic --sequences 2 --frames 200 --preview 5
"""


def _parser() -> argparse.ArgumentParser:
    defaults, density = SynthConfig(), Density()
    parser = argparse.ArgumentParser(
        prog="deepi2p synth",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (the KITTI root)")
    parser.add_argument("--sequences", type=int, default=2, metavar="N", help="sequences 00, 01, ... (default 2)")
    parser.add_argument("--frames", type=int, default=200, metavar="M", help="frames per sequence (default 200)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="world seed (default 0)")
    sensors = parser.add_argument_group("sensors")
    sensors.add_argument(
        "--width", type=int, default=defaults.width, help="image width in pixels (default %(default)s)"
    )
    sensors.add_argument(
        "--height", type=int, default=defaults.height, help="image height in pixels (default %(default)s)"
    )
    sensors.add_argument("--beams", type=int, default=defaults.beams, help="lidar beams (default %(default)s)")
    sensors.add_argument(
        "--columns",
        type=int,
        default=defaults.columns,
        help="lidar shots per beam and turn, i.e. azimuth columns (default %(default)s; "
        "the real HDL-64E fires ~2000 at 10 Hz, 1024 keeps a scan at ~55k points)",
    )
    sensors.add_argument(
        "--max-range", type=float, default=defaults.max_range, help="lidar range in metres (default %(default)s)"
    )
    world = parser.add_argument_group("scene")
    world.add_argument(
        "--layout",
        choices=LAYOUTS,
        default=defaults.layout,
        help="grid: a Manhattan grid driven in the right-hand lane, whose axis-aligned streets and "
        "lane give the camera's heading away to the cloud alone; winding: one street of gentle "
        "arcs at any heading, driven in either lane (kept for 100-400 m at a time) and lined "
        "alike on both sides, so the cloud shows the street's direction but not which way along "
        "it the camera looks (default %(default)s)",
    )
    world.add_argument(
        "--frame-spacing",
        type=float,
        default=defaults.frame_spacing,
        help="metres driven between frames, +-10%% (default %(default)s)",
    )
    world.add_argument(
        "--building-density",
        type=float,
        default=density.buildings,
        help="chance a building plot is built, 0..1 (default %(default)s)",
    )
    world.add_argument(
        "--car-density",
        type=float,
        default=density.cars,
        help="chance a parking slot holds a car, 0..1 (default %(default)s)",
    )
    world.add_argument(
        "--tree-density",
        type=float,
        default=density.trees,
        help="chance a tree spot on the sidewalk has a tree, 0..1 (default %(default)s)",
    )
    world.add_argument(
        "--pole-density",
        type=float,
        default=density.poles,
        help="chance a pole spot has a pole, 0..1 (default %(default)s)",
    )
    world.add_argument(
        "--clutter-density",
        type=float,
        default=density.clutter,
        help="chance a sidewalk spot every ~7 m holds a hedge, sign, pedestrian or bin, 0..1 (default %(default)s)",
    )
    sensors.add_argument(
        "--realism",
        action=argparse.BooleanOptionalAction,
        default=defaults.realism,
        help="KITTI's camera (auto exposure with a blown-out sky, tone curve, white balance, "
        "vignetting, blur, noise, Bayer demosaicing) and lidar reflectance response "
        "instead of ideal sensors (default %(default)s)",
    )
    sensors.add_argument(
        "--cameras",
        type=int,
        nargs="+",
        choices=[2, 3],
        default=[2],
        metavar="C",
        help="colour cameras rendered: 2 (left), or 2 3 to add the right one at KITTI's baseline "
        "(camera 2's images stay the same bytes); default 2",
    )
    run = parser.add_argument_group("run")
    run.add_argument(
        "--depth",
        action="store_true",
        help="also write each camera's depth maps (depth_2/, KITTI's uint16 PNG: metres x 256), "
        "what the monocular depth baseline trains on",
    )
    run.add_argument(
        "--preview",
        type=int,
        default=0,
        metavar="N",
        help="also write N evenly spaced frames per sequence as scan-on-image overlays, "
        "points coloured by depth, to OUT/preview/ (default 0)",
    )
    run.add_argument(
        "--workers",
        type=int,
        default=min(8, os.cpu_count() or 1),
        help="rendering processes (default: CPU count, at most 8; here %(default)s)",
    )
    mode = run.add_mutually_exclusive_group()
    mode.add_argument("--overwrite", action="store_true", help="replace a previous world in OUT")
    mode.add_argument("--resume", action="store_true", help="continue an interrupted run in OUT")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    config = SynthConfig(
        width=args.width,
        height=args.height,
        beams=args.beams,
        columns=args.columns,
        max_range=args.max_range,
        frame_spacing=args.frame_spacing,
        realism=args.realism,
        layout=args.layout,
        density=Density(
            buildings=args.building_density,
            cars=args.car_density,
            trees=args.tree_density,
            poles=args.pole_density,
            clutter=args.clutter_density,
        ),
    )
    try:
        out = generate(
            args.out,
            args.sequences,
            args.frames,
            args.seed,
            config,
            overwrite=args.overwrite,
            resume=args.resume,
            preview=args.preview,
            workers=args.workers,
            progress=not args.no_progress,
            depth=args.depth,
            cameras=tuple(args.cameras),
        )
    except (ValueError, FileExistsError) as error:
        parser.error(str(error))
    except OSError as error:
        print(f"deepi2p synth: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("deepi2p synth: interrupted; run again with --resume to continue", file=sys.stderr)
        return 130
    print(f"wrote {args.sequences} x {args.frames} frames to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
