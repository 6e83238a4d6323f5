"""Child processes of the standalone test scenarios (netns_driver_scenario.py,
socketcan_guest_scenario.py), which run where pytest cannot: inside a network namespace or
a QEMU guest. Each child's merged output is collected so a failure can show it."""
import ctypes
import os
import signal
import subprocess
import sys
import threading

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL it if this scenario process dies (Linux)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Child:
    """A subprocess with its merged output collected by a reader thread."""

    def __init__(self, name: str, args: list[str], env: dict):
        self.name = name
        self.args = args
        self.lines: list[str] = []
        self.process = subprocess.Popen(args, env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True,
                                        preexec_fn=_die_with_parent)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, sig=signal.SIGTERM, timeout: float = 20.0) -> int | None:
        """Signal, wait; kill if it hangs. Returns the exit status, None if it had to be killed."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)
                self._reader.join(timeout=2)
                return None
        self._reader.join(timeout=2)
        return self.process.returncode

    def kill(self):
        if self.process.poll() is None:
            self.process.kill()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass

    def tail(self, lines: int = 80) -> str:
        return ''.join(self.lines[-lines:])


def ros_env(domain_id: str) -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=domain_id,
               PYTHONUNBUFFERED='1', PYTHONFAULTHANDLER='1',
               PYTHONPATH=ROOT + (os.pathsep + env['PYTHONPATH'] if env.get('PYTHONPATH') else ''))
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def ros_node(module: str, params: dict) -> list[str]:
    args = [sys.executable, '-m', module, '--ros-args']
    for name, value in params.items():
        args += ['-p', f'{name}:={value}']
    return args
