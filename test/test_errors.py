"""Every error the package raises for a person derives from one root, `ConveyorError` (as
python-can's derive from ``can.CanError``), so each command-line tool catches one type."""
import importlib
import inspect
import pkgutil

import conveyor_ros
from conveyor_ros.errors import ConveyorError

#: exceptions that are control flow, not errors (a play profile that has run to its end)
NOT_ERRORS = {'conveyor_ros.nodes.play.ProfileFinished'}


def test_every_exception_class_of_the_package_derives_from_conveyor_error():
    found = {}
    for info in pkgutil.walk_packages(conveyor_ros.__path__, 'conveyor_ros.'):
        if info.name.endswith('__main__'):
            continue
        module = importlib.import_module(info.name)
        for name, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, BaseException) and cls.__module__ == info.name:
                found[f'{info.name}.{name}'] = cls
    assert len(found) >= 10, sorted(found)  # the walk found the package's errors
    strays = sorted(name for name, cls in found.items()
                    if name not in NOT_ERRORS and not issubclass(cls, ConveyorError))
    assert strays == [], strays


def test_the_roots_keep_their_builtin_kinds():
    """Code that caught ValueError or RuntimeError before still does."""
    from conveyor_ros.backend import BackendError, DriveNotFound
    from conveyor_ros.config import ParameterError
    assert issubclass(ParameterError, ValueError) and issubclass(BackendError, RuntimeError)
    assert issubclass(DriveNotFound, BackendError)
