"""The documented driver + emulator recipe for machines without CAN, run as written.

The recipe lives in docs/drive-setup.md (the README links it); it is found by its marker in the
README or any docs/*.md, and must be there exactly once. Its first line makes a private network
namespace (`unshare -n`) and sets up its loopback; the test runs that same set-up and then the
recipe's remaining lines inside it, so the udp_multicast frames and DDS stay in the namespace
this test made.
"""
import glob
import os
import re
import shlex
import signal
import subprocess
import threading
import time

import pytest
from ros_helpers import ROOT, new_domain_id, ros_env

pytestmark = pytest.mark.timeout(120)
MARKER = '<!-- recipe: udp_multicast'


def documents() -> list[str]:
    return [os.path.join(ROOT, 'README.md')] + sorted(glob.glob(os.path.join(ROOT, 'docs', '*.md')))


def recipe_text() -> str:
    """The one document holding the udp_multicast recipe block."""
    texts = [open(path, encoding='utf-8').read() for path in documents()]
    holding = [text for text in texts if MARKER in text]
    assert len(holding) == 1 and holding[0].count(MARKER) == 1, \
        f'expected one udp_multicast recipe block in README.md and docs/*.md, found ' \
        f'{sum(text.count(MARKER) for text in texts)}'
    return holding[0]


def recipe() -> tuple[str, list[str]]:
    """(namespace set-up, the lines to run inside it) from the block after MARKER."""
    text = recipe_text()
    block = text.split(MARKER, 1)[1].split('```', 2)[1]
    lines = [line for line in block.strip().splitlines() if line.strip()]
    first = shlex.split(lines[0])
    assert first[:4] == ['unshare', '-n', 'bash', '-c'], lines[0]
    setup = re.sub(r'\s*&&\s*exec bash\s*$', '', first[4])
    assert setup != first[4], f'the first line should end with "&& exec bash": {lines[0]}'
    return setup, lines[1:]


def test_the_udp_multicast_recipe_brings_the_driver_up_and_keeps_it_healthy():
    setup, lines = recipe()
    assert any('drive_emulator' in line for line in lines)
    assert lines[-1].startswith('.venv/bin/driver')
    script = f'{setup}\n' + '\n'.join(lines) + '\n'
    env = ros_env(new_domain_id())
    process = subprocess.Popen(['unshare', '-n', 'bash', '-c', script], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               start_new_session=True)
    output = []
    reader = threading.Thread(target=lambda: output.extend(process.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        up_at = None
        while time.monotonic() < deadline and process.poll() is None:
            text = ''.join(output)
            if up_at is None and 'control loop running' in text:
                up_at = time.monotonic()
            if up_at is not None and time.monotonic() - up_at > 8.0:
                break  # eight seconds of the default timing on this machine
            time.sleep(0.1)
        text = ''.join(output)
        assert process.poll() is None, f'the recipe ended early\n{text}'
        assert up_at is not None, f'the driver did not come up\n{text}'
        assert 'fault' not in text.lower(), f'the driver faulted at its default timing\n{text}'
    finally:
        os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


TWIN_MARKER = '<!-- recipe: digital twin -->'


def twin_recipe() -> list[str]:
    """The README's digital-twin block, one command per entry (continuations joined)."""
    text = open(os.path.join(ROOT, 'README.md'), encoding='utf-8').read()
    assert text.count(TWIN_MARKER) == 1, f'expected one {TWIN_MARKER} block in README.md'
    block = text.split(TWIN_MARKER, 1)[1].split('```', 2)[1]
    return [line.strip() for line in block.replace('\\\n', ' ').strip().splitlines()
            if line.strip()]


@pytest.mark.timeout(400)
def test_the_digital_twin_recipe_runs_as_written_against_the_simulator(tmp_path):
    """Every line of the README's twin recipe, as written, with the simulator as the node behind
    the interface (the recipe is the same for the driver): the records, the fit, the validation
    and the simulator on fitted.yaml. Run in a scratch folder that sees the repository's .venv
    and config/ under their names, so the recipe's relative paths hold and its files land there."""
    lines = twin_recipe()
    assert lines[-1].startswith('.venv/bin/simulator --ros-args --params-file fitted.yaml'), lines
    for name in ('.venv', 'config'):
        (tmp_path / name).symlink_to(os.path.join(ROOT, name))
    domain = new_domain_id()
    env = ros_env(domain)

    def start(command):
        return subprocess.Popen(shlex.split(command, comments=True), cwd=tmp_path, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def stop(process):
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        return process.stdout.read()

    # the node behind the interface while the recipe records: the simulator on the defaults
    node = start('.venv/bin/simulator --ros-args --params-file config/conveyor.yaml')
    try:
        for command in lines[:-1]:
            result = subprocess.run(shlex.split(command, comments=True), cwd=tmp_path, env=env,
                                    capture_output=True, text=True, timeout=240)
            assert result.returncode == 0, \
                f'{command}\nexit {result.returncode}\n{result.stdout}\n{result.stderr}'
            if 'validate' in command:
                validation = result.stdout
    finally:
        node_output = stop(node)
    for name in ('prbs.mcap', 'chirp.mcap', 'fitted.yaml', 'fit.png', 'validate.png'):
        assert (tmp_path / name).stat().st_size > 0, f'{name} missing\n{node_output}'
    # the simulator recorded with its own Table 1: the fit must reproduce the chirp closely
    fits = {m.group(1): float(m.group(2))
            for m in re.finditer(r'\b(theta|x_m)\b\D*?(-?\d+(?:\.\d+)?) ?%', validation)}
    assert fits.get('theta', 0.0) >= 90.0, validation
    twin = start(lines[-1])
    try:
        deadline = time.monotonic() + 60
        text = ''
        while time.monotonic() < deadline and twin.poll() is None:
            time.sleep(0.5)
            probe = subprocess.run([os.path.join(ROOT, '.venv', 'bin', 'conveyorctl'), 'status',
                                    '--json'], cwd=tmp_path, env=env, capture_output=True,
                                   text=True, timeout=60)
            if probe.returncode == 0:
                text = probe.stdout
                break
        assert text, f'the simulator on fitted.yaml did not come up\n{stop(twin)}'
    finally:
        stop(twin)
