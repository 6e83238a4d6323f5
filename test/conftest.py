import os
import signal
import sys
import time

import pytest

# Before rclpy is imported anywhere: this process keeps to loopback as well.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)
HERE = os.path.dirname(os.path.abspath(__file__))
# once for every test: the shared helpers (one Probe, one ros_env, ...) and the scenario scripts
for _path in (os.path.join(HERE, 'helpers'), os.path.join(HERE, 'scenarios')):
    if _path not in sys.path:
        sys.path.insert(0, _path)

from ros_helpers import NodeProcess, Probe, new_domain_id  # noqa: E402


@pytest.fixture
def domain_id():
    return new_domain_id()


@pytest.fixture
def probe(domain_id):
    p = Probe(domain_id)
    yield p
    p.close()


@pytest.fixture
def launch(domain_id):
    """launch(module, params=..., params_file=...) -> NodeProcess; all stopped at the end."""
    started = []

    def start(module, **kwargs):
        process = NodeProcess(module, domain_id, **kwargs)
        started.append(process)
        return process
    yield start
    for process in started:
        try:
            process.stop()
        except AssertionError:
            pass


def _live_children() -> dict[int, str]:
    """This process's direct children that still run (zombies excluded): pid -> command."""
    me = os.getpid()
    found = {}
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as stream:
                stat = stream.read()
            # pid (comm) state ppid ...: comm may hold spaces and parentheses
            state, ppid = stat[stat.rindex(')') + 2:].split()[:2]
            if int(ppid) != me or state == 'Z':
                continue
            with open(f'/proc/{entry}/cmdline', 'rb') as stream:
                command = stream.read().replace(b'\0', b' ').decode(errors='replace').strip()
        except (OSError, ValueError):
            continue
        found[int(entry)] = command
    return found


def _virtual_channels() -> set:
    from can.interfaces import virtual
    with virtual.channels_lock:
        return {name for name, queues in virtual.channels.items() if queues}


@pytest.fixture(autouse=True)
def no_leaks(request):
    """Fail a test that leaves a child process running or a python-can virtual channel open
    (a leaked rig would hold the CPU, a bus or a port for every later test). Runs outside every
    other function fixture, so their own clean-up has happened first."""
    children, channels = set(_live_children()), _virtual_channels()
    yield
    if request.node.get_closest_marker('hands_over_children') is not None:
        children = None  # the test's new processes belong to a module fixture now
    deadline = time.monotonic() + 5.0  # a process told to stop may take a moment to go
    def still_running():
        if children is None:
            return {}
        return {pid: cmd for pid, cmd in _live_children().items() if pid not in children}
    leaked = still_running()
    while leaked and time.monotonic() < deadline:
        time.sleep(0.05)
        leaked = still_running()
    open_channels = _virtual_channels() - channels
    for pid in leaked:
        try:
            os.kill(pid, signal.SIGKILL)  # the next test starts clean either way
        except OSError:
            pass
    problems = [f'child process {pid} still running: {cmd[:200]}' for pid, cmd in leaked.items()]
    problems += [f'python-can virtual channel {name!r} still open' for name in open_channels]
    if problems:
        pytest.fail('the test leaked:\n' + '\n'.join(problems), pytrace=False)


#: The files that take longest (CI's --durations), longest first. `make test` runs each file on
#: one of two workers, handing files out in collection order: the longest go first, so that
#: what is left at the end is short and the two workers finish together (alphabetical order
#: left the fits and the twin recipe to the end, on one worker, while the other waited).
LONGEST_FIRST = (
    'test_driver_node.py', 'test_conveyorctl.py', 'test_shipped_defaults.py',
    'test_twin_recipe.py', 'test_simulator_node.py', 'test_recording.py',
    'test_readme_recipes.py', 'test_twin_fit.py', 'test_twin_delay.py', 'test_scope_browser.py',
    'test_node_signals.py', 'test_node_startup.py', 'test_drive_cst.py', 'test_twin_cli.py',
)


def pytest_collection_modifyitems(config, items):
    """Longest files first (`LONGEST_FIRST`), the rest in their order; within a file the
    order is kept (a stable sort on the file alone)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
