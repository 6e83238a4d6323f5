"""What the ``conveyor-model`` subcommand groups share; argparse and the standard library only."""
from __future__ import annotations

import argparse
import importlib

PROG = 'conveyor-model'

#: ``plant.models.MODEL_NAMES``, here so that building the parser does not load the models
#: (their kernels load numba); test_plant_cli.py checks the two agree
MODEL_NAMES = ('nonlinear', 'linearized', 'linear')


class OneLineErrors(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit 2), like every other error here."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message}\n')


def handler(module: str, name: str):
    """``args.func`` for a subcommand: ``module.name(args)``, the module imported only when the
    subcommand runs (so ``--help`` and the other subcommands never pay for it)."""
    def run(args) -> int:
        return getattr(importlib.import_module(module), name)(args)
    run.__qualname__ = f'{module}.{name}'
    return run
