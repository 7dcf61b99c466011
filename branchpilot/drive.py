"""The ``drive`` command (see ``inference.cli`` for the options and what each mode does):

  drive --model model.onnx --mavlink udp:127.0.0.1:14550 --camera 0 --route autopilot   # on the truck
  drive --check --model model.onnx                                          # preflight (deploy/)
  drive --sim                                                               # the simulator (sitl/)

The plain drive is ``inference.cli.drive``; ``--sim`` and ``--check`` are the simulator's and the
deployment's, imported only when asked for, so the truck's drive never loads either.
"""
from typing import List, Optional

from inference.cli import build_parser, config_from_args, drive
from inference.cliutil import run_cli, setup_logging


def _main(argv: List[str]) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    cfg = config_from_args(args)
    if args.sim:
        from sitl import drive_sim

        return int(drive_sim.main(args, cfg) or 0)
    if args.check:
        from deploy.preflight import run_preflight

        return int(run_preflight(cfg, args.model, record_dir=args.record) or 0)
    return drive(args, cfg)


def main(argv: Optional[List[str]] = None) -> int:
    return run_cli("drive", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
