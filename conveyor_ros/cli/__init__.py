"""``conveyor-model``: the command line above the layers it composes (plant, twin, control).

- ``main``: the argparse tree and ``main()`` (the ``conveyor-model`` and ``model`` scripts,
  ``python -m conveyor_ros.cli``);
- ``model``: eig, matrices, simulate, paper (handlers in ``plant/cli.py``);
- ``twin``: excite, fit, validate (handlers in ``twin/cli.py``);
- ``control``: design (handler in ``control/cli.py``);
- ``common``: what they share.

Building the tree imports none of the layers' heavy modules (scipy.signal, matplotlib, numba,
twin, control): a subcommand imports its handler when it runs, so ``--help`` and ``eig`` start
about as fast as numpy and scipy.linalg import (benchmarks/cli_start.py).
"""
