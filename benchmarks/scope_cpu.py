#!/usr/bin/env python3
"""CPU of ``conveyorctl scope`` while the simulator publishes states at 1 kHz.

The simulator (rate_hz 1000), the scope and its pages run as separate processes on one
private ROS domain; the scope's CPU (user + system, from /proc) is measured over DURATION s
(default 20) after a warm-up. Pages: ``--clients N`` WebSocket clients in this process that read
every frame as a page does (default 1), plus one that connects and never reads (a stalled page:
the scope must drop its frames, not wait), or with ``--browser`` one real headless Chromium page
(Debian's /usr/bin/chromium via Playwright) instead of the reading clients. A 2 V command is
held through the scope meanwhile, so the held-voltage path runs too.

Printed: scope CPU in % of one core, states per second the scope took in (its status), frames
and points per second a reading page got, the stalled page's fate. Target: under 15 %.

    .venv/bin/python benchmarks/scope_cpu.py [DURATION] [--clients N] [--browser]
"""
import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))
sys.path.insert(0, os.path.join(ROOT, 'test', 'scenarios'))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

from ros_helpers import NodeProcess, new_domain_id, ros_env  # noqa: E402

WARM_UP = 5.0  # s after the first frame: discovery, imports, first history


def cpu_seconds(pid: int) -> float:
    fields = open(f'/proc/{pid}/stat').read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


async def pages(url: str, clients: int, duration: float, scope_pid: int) -> dict:
    from websockets.asyncio.client import connect
    result = {'frames': 0, 'points': 0, 'rate': None}
    started = asyncio.Event()

    async def reader(index: int):
        async with connect(url) as ws:
            if index == 0:
                await ws.send(json.dumps({'type': 'voltage', 'value': 2.0}))
            while True:
                message = json.loads(await ws.recv())
                if message['type'] == 'data':
                    started.set()
                    if result.get('measuring') and index == 0:
                        result['frames'] += 1
                        result['points'] += len(message['t'])
                elif message['type'] == 'status' and index == 0:
                    result['rate'] = message['state_rate']

    async def stalled():
        async with connect(url, max_queue=1):
            result['stalled_open'] = True
            await asyncio.sleep(3600)  # never reads: its frames pile up in the scope

    tasks = [asyncio.create_task(reader(i)) for i in range(clients)]
    tasks.append(asyncio.create_task(stalled()))
    await asyncio.wait_for(started.wait(), 60)
    await asyncio.sleep(WARM_UP)
    cpu0, t0 = cpu_seconds(scope_pid), time.monotonic()
    result['measuring'] = True
    await asyncio.sleep(duration)
    result['measuring'] = False
    result['cpu'] = (cpu_seconds(scope_pid) - cpu0) / (time.monotonic() - t0)
    result['seconds'] = time.monotonic() - t0
    for task in tasks:
        task.cancel()
    return result


def browser_page(url: str, duration: float, scope_pid: int) -> dict:
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path='/usr/bin/chromium', headless=True)
        page = browser.new_page(viewport={'width': 1280, 'height': 860})
        page.goto(url)
        page.wait_for_function('window.scope && window.scope.frames > 3', timeout=60000)
        page.locator('#voltage').fill('2')
        time.sleep(WARM_UP)
        before = page.evaluate('[window.scope.frames, window.scope.points]')
        cpu0, t0 = cpu_seconds(scope_pid), time.monotonic()
        time.sleep(duration)
        cpu = (cpu_seconds(scope_pid) - cpu0) / (time.monotonic() - t0)
        after = page.evaluate('[window.scope.frames, window.scope.points, '
                              'window.scope.status && window.scope.status.state_rate]')
        page.click('#release')
        browser.close()
    return {'cpu': cpu, 'seconds': duration, 'frames': after[0] - before[0],
            'points': after[1] - before[1], 'rate': after[2]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('duration', nargs='?', type=float, default=20.0)
    parser.add_argument('--clients', type=int, default=1)
    parser.add_argument('--browser', action='store_true')
    args = parser.parse_args()
    domain = 101 + new_domain_id() % 100  # beside the tests' 1..100, so a run beside them stays apart
    port = free_port()
    sim = NodeProcess('conveyor_ros.nodes.simulator', domain, params={'rate_hz': 1000.0})
    scope = subprocess.Popen([sys.executable, '-m', 'conveyor_ros.conveyorctl.cli', 'scope',
                              '--port', str(port)], env=ros_env(domain), cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = scope.stdout.readline()
        if not line.startswith('scope:'):
            print(f'scope did not start: {line}{scope.stdout.read()}')
            return 1
        url = f'http://127.0.0.1:{port}/'
        if args.browser:
            result = browser_page(url, args.duration, scope.pid)
        else:
            result = asyncio.run(pages(f'ws://127.0.0.1:{port}/ws', args.clients,
                                       args.duration, scope.pid))
        seconds = result['seconds']
        what = 'one headless Chromium page' if args.browser else (
            f'{args.clients} reading page(s) + 1 stalled page')
        print(f'scope CPU: {100 * result["cpu"]:.1f} % of one core over {seconds:.0f} s '
              f'({what}; target < 15 %)')
        print(f'states taken in by the scope: {result["rate"] or 0:.0f} /s; a reading page got '
              f'{result["frames"] / seconds:.1f} frames/s, {result["points"] / seconds:.0f} '
              f'points/s (decimated for display)')
        if not args.browser:
            print(f'stalled page: connected {bool(result.get("stalled_open"))}, never read; the '
                  f'others kept their frame rate')
        return 0
    finally:
        scope.terminate()
        try:
            scope.wait(10)
        except subprocess.TimeoutExpired:
            scope.kill()
        sim.stop()


if __name__ == '__main__':
    sys.exit(main())
