"""``conveyor-model`` (also ``ros2 run conveyor_ros model``): the paper's models from a shell.

    conveyor-model eig | matrices | simulate | paper     the models (cli/model.py)
    conveyor-model excite | fit | validate               the digital twin (cli/twin.py)
    conveyor-model design                                a controller (cli/control.py)

Errors are one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import sys

from ..errors import ConveyorError
from . import control, model, twin
from .common import PROG, OneLineErrors


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrors(prog=PROG, description=__doc__.split('\n')[0])
    sub = parser.add_subparsers(dest='command', required=True, parser_class=OneLineErrors)
    model.add_subcommands(sub)
    twin.add_subcommands(sub)
    control.add_subcommands(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.own_process = argv is None  # the console script or python -m, not a caller's main([...])
    if hasattr(args, 'default_models') and not args.model:
        args.model = args.default_models
    try:
        return args.func(args)
    # the package's own errors (CliError, ParameterError, DataError, ... all ConveyorError), and
    # the ValueErrors of numpy and scipy on bad numbers
    except (ConveyorError, ValueError) as error:
        print(f'{PROG}: error: {error}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
