"""The `rtcontrol` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from rtcontrol.errors import RtControlError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"


def _cmd_bench(args: argparse.Namespace) -> int:
    from rtcontrol import bench

    return bench.main(args.json)


def _cmd_demo(args: argparse.Namespace) -> int:
    from rtcontrol import model_demo

    return model_demo.main(Path(args.out), Path(args.config))


def _cmd_check_config(args: argparse.Namespace) -> int:
    from rtcontrol import check_config

    return check_config.main(Path(args.config), args.experiment)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rtcontrol", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("bench", help="hot-path figures (medians over >= 1000 calls)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("demo", help="demo of the platform model (filter step, fuzzy surface) as PNGs")
    p.add_argument("--out", default="runs/model-demo", help="output folder (default runs/model-demo)")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("check-config", help="validate every configuration file the daemon reads")
    p.add_argument("--config", default=str(CONFIG_DIR), help="config folder")
    p.add_argument("experiment", nargs="*", help="experiment YAML files to check as well")
    p.set_defaults(func=_cmd_check_config)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except RtControlError as exc:
        print(f"rtcontrol: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
