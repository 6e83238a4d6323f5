"""The demo_nodes_py main() pattern, shared by every node here."""
from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from ..plant.parameters import ParameterError


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run(make_node, args=None, on_exit=None) -> int:
    """Init, build the node, spin until SIGINT/SIGTERM, then ``on_exit(node)``, destroy,
    try_shutdown. A bad parameter is one line on stderr and exit status 2.

    rclpy's own signal handlers are off: they would shut the context down before ``on_exit``
    runs, and then a last "0 V" could no longer be sent. SIGINT and SIGTERM both end the spin.
    """
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    status = 0
    try:
        node = make_node()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterError, ValueError) as error:
        print(f'error: {error}', file=sys.stderr)
        status = 2
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not skip on_exit
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if node is not None:
            if on_exit is not None:
                on_exit(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return status
