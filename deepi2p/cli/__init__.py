"""The ``deepi2p`` console script.

``fit``, ``validate``, ``test`` and ``predict`` go to LightningCLI (see
:class:`deepi2p.build.DeepI2PCLI`); the other subcommands are small programs of
their own in this package, imported only when asked for so ``--help`` stays
fast. Every subcommand's parsing, printing and exit codes live here; the
library below (``deepi2p.scoring``, ``deepi2p.registration``, ...) never imports
this package.
"""

from __future__ import annotations

import importlib
import sys

from .. import __version__

LIGHTNING_SUBCOMMANDS = {
    "fit": "train a model (LightningCLI; --config configs/synthetic.yaml)",
    "validate": "run the validation split with the solvers",
    "test": "run the test split with the solvers",
    "predict": "write the frustum / grid labels of the test split (RUN/predictions/)",
}

# name -> (module with main(argv) -> int, one-line help)
SUBCOMMANDS = {
    "synth": ("deepi2p.cli.synth", "generate a synthetic street world in the KITTI Odometry layout"),
    "prepare-oxford": ("deepi2p.cli.prepare_oxford", "build the Oxford RobotCar training layout from the raw release"),
    "evaluate": ("deepi2p.cli.evaluate", "run the pose solvers on a split, write metrics.json, CSV and histograms"),
    "register": ("deepi2p.cli.register", "register an image (or a CSV of many) to a point cloud with a trained model"),
    "report": ("deepi2p.cli.report", "compare runs: Markdown / HTML table and overlaid curves"),
    "demo": ("deepi2p.cli.demo", "the end-to-end demo on the synthetic world (what `make demo` runs)"),
}


def _usage() -> str:
    lines = [
        f"deepi2p {__version__}: image-to-point-cloud registration (DeepI2P, CVPR 2021)",
        "",
        "usage: deepi2p SUBCOMMAND [options]   (deepi2p SUBCOMMAND --help for its options)",
        "",
        "subcommands:",
    ]
    entries = {**LIGHTNING_SUBCOMMANDS, **{k: v[1] for k, v in SUBCOMMANDS.items()}}
    width = max(map(len, entries))
    lines += [f"  {name:<{width}}  {text}" for name, text in entries.items()]
    lines += ["", "options:", "  -h, --help  show this message", "  --version   print the version"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        print(f"deepi2p {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name in SUBCOMMANDS:
        module = importlib.import_module(SUBCOMMANDS[name][0])
        return int(module.main(rest) or 0)
    if name in LIGHTNING_SUBCOMMANDS:
        from ..build import run_lightning_cli
        from ..errors import user_error

        try:
            run_lightning_cli(argv)
        except Exception as error:
            # a user's data, set-up or value problem, named with its file or
            # setting: one line, no traceback
            line = user_error(error)
            if line is None:
                raise
            print(f"deepi2p {name}: error: {line}", file=sys.stderr)
            return 2
        return 0
    print(_usage(), file=sys.stderr)
    print(f"\ndeepi2p: error: unknown subcommand {name!r}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
