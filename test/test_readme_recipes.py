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
