"""``conveyorctl scope`` in a real browser: headless Chromium (Debian's ``chromium`` package)
driven by Playwright, against the simulator; scope and simulator are separate processes.

The page must work without any network but the scope, its plots advance, its controls reach
the node (slider -> voltage_applied, reset, pause), the CSV download has rows; a stalled
WebSocket client beside it holds nothing up; killing the browser or the scope leaves the node
as it was (a voltage the killed page held is released by the scope: 0 V)."""
import base64
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from ros_helpers import ROOT, NodeProcess, Probe, diagnostic_values, new_domain_id, ros_env
from std_msgs.msg import Float64
from std_srvs.srv import SetBool

CHROMIUM = '/usr/bin/chromium'
SIM = 'conveyor_ros.nodes.simulator'
OUT = os.path.join(ROOT, 'out')
pytestmark = pytest.mark.timeout(300)


def _require_browser():
    if not os.access(CHROMIUM, os.X_OK):
        pytest.fail(f'{CHROMIUM} missing: this test drives Debian\'s chromium (apt-get install '
                    f'chromium; `make test` installs it)', pytrace=False)
    try:
        import playwright.sync_api  # noqa: F401 - only whether it is there
    except ImportError:
        pytest.fail('the playwright Python package is missing (it is in requirements.txt: '
                    'run `make venv`)', pytrace=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class Scope:
    """``conveyorctl scope`` as a process."""

    def __init__(self, domain: int, port: int, transports: str | None = None):
        env = ros_env(domain)
        if transports:  # Fast DDS's own choice of built-in transports (e.g. UDPv4 only)
            env['FASTDDS_BUILTIN_TRANSPORTS'] = transports
        self.process = subprocess.Popen(
            [sys.executable, '-m', 'conveyor_ros.conveyorctl.cli', 'scope', '--port', str(port)],
            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        self.first = self.process.stdout.readline()
        self.output = [self.first]
        threading.Thread(target=lambda: self.output.extend(self.process.stdout), daemon=True
                         ).start()
        assert self.first.startswith(f'scope: http://127.0.0.1:{port}/ (loopback only'), \
            self.first + ''.join(self.output)

    def stop(self):
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
                raise AssertionError('the scope did not stop on SIGINT:\n'
                                     + ''.join(self.output)) from None
        return self.process.returncode


class ScopeRig:
    def __init__(self, playwright):
        self.domain = new_domain_id()
        self.probe = Probe(self.domain, 'scope_probe')
        self.applied = self.probe.record(Float64, '/voltage_applied', reliable=False)
        self.probe.record(DiagnosticArray, '/diagnostics')
        self.sim = NodeProcess(SIM, self.domain)
        self.probe.wait_for(lambda: len(self.applied) > 10, 40.0, 'voltage_applied', self.sim)
        self.port = free_port()
        self.url = f'http://127.0.0.1:{self.port}/'
        self.scope = Scope(self.domain, self.port)
        self.stalled = self._stalled_client()
        self.playwright = playwright
        self.errors = []  # uncaught exceptions on any page (none expected)
        self.browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        self.page, self.blocked = self.open(self.browser)

    def _stalled_client(self):
        """A page that connects and never reads (nor answers pings): the scope drops its frames,
        then the page itself."""
        sock = socket.socket()
        # backpressure soon: a small receive window from the handshake on (set later, the
        # window already offered stays, and the scope fills it in fits and starts)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.settimeout(10)
        sock.connect(('127.0.0.1', self.port))
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall(f'GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{self.port}\r\nUpgrade: websocket\r\n'
                     f'Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n'
                     f'Sec-WebSocket-Version: 13\r\n\r\n'.encode())
        answer = sock.recv(256)  # the handshake's answer; nothing is read after it
        assert answer.startswith(b'HTTP/1.1 101'), answer
        return sock

    def open(self, browser):
        """A page on the scope; every request elsewhere is refused and kept in ``blocked``."""
        page = browser.new_page(viewport={'width': 1280, 'height': 900}, accept_downloads=True)
        blocked = []

        def route(r):
            if r.request.url.startswith(self.url):
                r.continue_()
            else:
                blocked.append(r.request.url)
                r.abort()
        page.route('**/*', route)
        page.on('pageerror', lambda error: self.errors.append(f'{page.url}: {error}'))
        page.goto(self.url)
        page.wait_for_function('window.scope && window.scope.frames > 3', timeout=60000)
        return page, blocked

    def applied_now(self):
        message = self.probe.latest('/voltage_applied')
        return None if message is None else message.data

    def wait_applied(self, volts, timeout=15.0):
        self.probe.wait_for(lambda: self.applied_now() is not None
                            and abs(self.applied_now() - volts) < 1e-6, timeout,
                            f'voltage_applied {volts} V (last {self.applied_now()})', self.sim)

    def set_parameter(self, name, value: float | str):
        value = (ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
                 if isinstance(value, str) else
                 ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value))
        request = SetParameters.Request(parameters=[Parameter(name=name, value=value)])
        response = self.probe.call(SetParameters, '/conveyor_simulator/set_parameters', request)
        assert response.results[0].successful, response.results[0].reason

    def tmax(self, page=None):
        return (page or self.page).evaluate('window.scope.tmax')

    def close(self):
        for close in (self.browser.close, self.stalled.close, self.scope.stop, self.sim.stop,
                      self.probe.close):
            try:
                close()
            except Exception:  # noqa: BLE001 - the tests may have killed some of these
                pass


@pytest.fixture(scope='module')
def rig():
    _require_browser()
    from playwright.sync_api import sync_playwright
    with sync_playwright() as playwright:
        r = ScopeRig(playwright)
        try:
            yield r
        finally:
            r.close()


def eventually(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f'timed out after {timeout} s waiting for {what}')


def settle(get, what, quiet=0.5, timeout=20.0):
    """Wait until get() has not changed for ``quiet`` s (what was in flight has arrived)."""
    deadline = time.monotonic() + timeout
    last = get()
    while time.monotonic() < deadline:
        time.sleep(quiet)
        now = get()
        if now == last:
            return
        last = now
    raise AssertionError(f'timed out after {timeout} s waiting for {what}')


class Commander:
    """``conveyorctl voltage V`` in a process of its own (a controller's part): it re-sends the
    voltage every 20 ms, away from this test process (Playwright and the probe keep it busy:
    a commander thread here once let the node's 0.2 s watchdog trip on a loaded machine), and
    sends 0 V when stopped (SIGINT)."""

    def __init__(self, rig, volts: float):
        self.process = subprocess.Popen(
            [sys.executable, '-m', 'conveyor_ros.conveyorctl.cli', 'voltage', str(volts)],
            env=ros_env(rig.domain), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        self.output = []
        self.reader = threading.Thread(target=lambda: self.output.extend(self.process.stdout),
                                       daemon=True)
        self.reader.start()
        try:
            # it holds the voltage, and the node applies it: a voltage no earlier test held
            # (the probe's voltage_applied may lag seconds behind on a loaded machine)
            eventually(lambda: any(line.startswith('holding') for line in self.output), 30,
                       'conveyorctl holding the voltage')
            rig.wait_applied(volts, 30.0)
        except AssertionError as error:
            self.stop()
            raise AssertionError(f'{error}\nconveyorctl voltage said:\n'
                                 + ''.join(self.output)) from None

    def stop(self):
        """0 V and exit; it says it held the voltage (exit status 0)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            code = self.process.wait(15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(5)
            code = 'none (killed: no exit on SIGINT)'
        self.reader.join(5)
        assert code == 0, f'conveyorctl voltage exited {code}:\n' + ''.join(self.output)


def _stop_recording(rig, path: str):
    """The node closes its record_file; what it recorded, read as conveyorctl plot reads it."""
    from conveyor_ros.conveyorctl.runfile import load_run
    rig.set_parameter('record_file', '')
    return load_run(path)


def _held_throughout(run, volts: float, seconds: float, what: str) -> None:
    """The node's record: every control period applied ``volts``, for ``seconds`` at least,
    and no period is missing from it."""
    steps = np.diff(run.time)
    period = float(np.median(steps))
    gaps = run.voltage_cmd[0] if run.voltage_cmd is not None else np.array([])
    gaps = np.diff(np.concatenate([[run.time[0]], gaps, [run.time[-1]]]))
    facts = (f'{run.describe()}, applied {sorted(set(run.voltage_applied.tolist()))}, longest '
             f'step between periods {steps.max():.4f} s, longest time without a command '
             f'{gaps.max():.3f} s')
    assert run.time[-1] - run.time[0] >= seconds, f'{what}: record too short: {facts}'
    assert steps.max() <= 1.5 * period, f'{what}: periods missing from the record: {facts}'
    assert np.all(run.voltage_applied == volts), f'{what}: {facts}'


def test_page_loads_without_network_and_its_plots_advance(rig):
    page = rig.page
    assert rig.blocked == [], f'the page asked for something off the scope: {rig.blocked}'
    assert page.evaluate('typeof uPlot') == 'function'  # the shipped uPlot, from the scope
    eventually(lambda: page.locator('#node').inner_text().startswith('/conveyor_simulator'),
               20, 'the node found')
    eventually(lambda: page.locator('#health').inner_text() in ('OK', 'WARN'), 10,
               'a health badge')
    first = page.evaluate('[window.scope.tmax, window.scope.draws, '
                          'window.scope.charts.load.plot.scales.x.max]')
    time.sleep(1.5)
    later = page.evaluate('[window.scope.tmax, window.scope.draws, '
                          'window.scope.charts.load.plot.scales.x.max]')
    assert later[0] > first[0] and later[1] > first[1] and later[2] > first[2], (first, later)
    # the plot's x range is the last 10 s and its data reach up to its right edge
    assert later[2] == pytest.approx(later[0], abs=0.5)
    # A client that stalls beside the page holds nothing up. A fresh one, once it is backed
    # up: the scope drops frames for it (its queue is full: its send waits on a connection
    # nobody reads). For 3 s then, while the scope goes on dropping its frames, the page must
    # still get frames at about their rate (30 a second) and its data keep up with the node's
    # time: a scope that waited on the stalled client would send the page nothing.
    stalled = rig._stalled_client()
    try:
        eventually(lambda: _dropped(page) > 0, 20, 'the scope dropping a stalled client\'s frames')
        before, start = page.evaluate('[window.scope.frames, window.scope.tmax]'), time.monotonic()
        lost = _dropped(page)
        time.sleep(3.0)
        after, wall = page.evaluate('[window.scope.frames, window.scope.tmax]'), \
            time.monotonic() - start
        time.sleep(1.1)  # the scope's next status
        lost = _dropped(page) - lost
    finally:
        stalled.close()
    frames, advanced = after[0] - before[0], after[1] - before[1]
    assert frames >= 0.5 * 30 * wall and advanced >= 0.5 * wall, \
        f'beside a stalled client the page got {frames} frames, {advanced:.2f} s of data ' \
        f'in {wall:.2f} s'
    assert lost >= 0.5 * 30 * wall, f'no client stalled throughout: {lost} frames lost'
    assert rig.errors == [], rig.errors


def _dropped(page) -> int:
    """Frames the scope dropped for slow pages so far (its last status)."""
    return (page.evaluate('window.scope.status') or {}).get('frames_dropped') or 0


def _scope_holds(port: int, sock: socket.socket) -> bool:
    """The scope's end of this connection is open (ESTABLISHED in /proc/net/tcp)."""
    mine = sock.getsockname()[1]
    with open('/proc/net/tcp') as table:  # sl local remote state ...
        for line in table.readlines()[1:]:
            fields = line.split()
            if (int(fields[1].split(':')[1], 16) == port
                    and int(fields[2].split(':')[1], 16) == mine):
                return fields[3] == '01'
    return False


def test_a_page_that_stops_reading_is_dropped_and_its_voltage_ends(rig):
    """A page that holds a voltage and then reads nothing more (a frozen tab, a dead network
    with the connection still up): the scope drops it within seconds, and the voltage ends."""
    stalled = rig._stalled_client()
    try:
        payload = json.dumps({'type': 'voltage', 'value': 1.0}).encode()
        mask = os.urandom(4)
        stalled.sendall(bytes([0x81, 0x80 | len(payload)]) + mask
                        + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
        rig.wait_applied(1.0)  # held by the scope for that page (re-sent: no watchdog trip)
        start = time.monotonic()
        eventually(lambda: not _scope_holds(rig.port, stalled), 40,
                   'the scope dropping the page that reads nothing')
        rig.wait_applied(0.0, 10.0)
        dropped_after = time.monotonic() - start
    finally:
        stalled.close()
    assert dropped_after < 30, dropped_after
    assert rig.scope.process.poll() is None and rig.errors == []
    t = rig.tmax()
    eventually(lambda: rig.tmax() > t + 0.5, 10, 'the page still advancing')


def test_only_its_own_pages_may_command_through_the_scope(rig):
    """Another web site open in the same browser must not reach the WebSocket (Origin), nor a
    DNS name rebound to 127.0.0.1 the page (Host)."""
    import urllib.request

    def status(path, **headers):
        request = urllib.request.Request(rig.url.rstrip('/') + path, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=10) as response:
                return response.status
        except urllib.error.HTTPError as error:
            return error.code
    upgrade = {'Upgrade': 'websocket', 'Connection': 'Upgrade', 'Sec-WebSocket-Version': '13',
               'Sec-WebSocket-Key': base64.b64encode(os.urandom(16)).decode()}
    assert status('/ws', Origin='http://evil.example', **upgrade) == 403
    assert status('/', Host='evil.example') == 403
    assert status('/') == 200 and status('/nope') == 404


def test_slider_voltage_shows_up_as_voltage_applied_on_the_node(rig):
    page = rig.page
    rig.set_parameter('command_timeout', 0.0)  # only the page's release can zero it now
    try:
        page.locator('#voltage').fill('3')
        rig.wait_applied(3.0)
        eventually(lambda: 'this page holds 3.00 V' in page.locator('#holding').inner_text(),
                   10, 'the page says it holds 3 V')
        page.locator('#steps button', has_text='+1 V').click()
        rig.wait_applied(4.0)
        # and the page plots what the node applied
        eventually(lambda: 4.0 in page.evaluate('window.scope.data.voltage_applied.slice(-50)'),
                   10, 'the applied 4 V on the page')
        page.click('#release')
        rig.wait_applied(0.0)
        time.sleep(0.5)
        assert rig.applied_now() == 0.0  # released: nothing re-sends the old voltage
        eventually(lambda: 'commands nothing' in page.locator('#holding').inner_text(), 10,
                   'the page says it commands nothing')
    finally:
        rig.set_parameter('command_timeout', 0.2)


def test_reset_and_pause_work_from_the_page(rig):
    page = rig.page
    page.locator('#voltage').fill('6')
    rig.wait_applied(6.0)
    time.sleep(1.5)
    page.click('#release')
    rig.wait_applied(0.0)
    last_x = 'window.scope.data.x_m[window.scope.data.x_m.length - 1]'
    assert abs(page.evaluate(last_x)) > 0.05, 'the load should have moved'
    page.click('#reset')
    eventually(lambda: page.locator('#answer').inner_text() ==
               'reset: plant back to its initial state', 10, 'the reset answer')
    eventually(lambda: abs(page.evaluate(last_x)) < 1e-3, 10, 'the load back at 0 on the page')

    page.click('#pause')
    eventually(lambda: page.locator('#answer').inner_text() == 'pause: paused', 10,
               'the pause answer')
    eventually(lambda: page.locator('#paused').inner_text() == 'yes', 10, 'paused: yes')
    settle(lambda: (rig.tmax(), len(rig.applied)), 'the states to stop')  # in flight: delivered
    frozen, count = rig.tmax(), len(rig.applied)
    time.sleep(1.0)
    assert rig.tmax() == frozen and len(rig.applied) == count, 'time went on while paused'
    page.click('#resume')
    eventually(lambda: page.locator('#answer').inner_text() == 'resume: running', 10,
               'the resume answer')
    eventually(lambda: rig.tmax() > frozen + 0.5, 10, 'the plots advancing again')


def test_csv_download_has_rows_and_a_screenshot_is_saved(rig):
    page = rig.page
    with page.expect_download(timeout=30000) as download:
        page.click('#download')
    path = download.value.path()
    assert download.value.suggested_filename.startswith('conveyor_simulator_')
    lines = open(path).read().splitlines()
    assert lines[0].startswith('# conveyorctl scope: last 60 s of /conveyor_simulator')
    header = lines[1].split(',')
    assert header[:2] == ['time', 'voltage'] and 'x_m' in header and 'current' in header
    rows = [line.split(',') for line in lines[2:]]
    assert len(rows) > 1000, len(rows)  # every state, not the display's decimation
    times = [float(r[0]) for r in rows]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert 6.0 in {float(r[header.index('voltage_applied')]) for r in rows}  # the last test's
    os.makedirs(OUT, exist_ok=True)
    shot = os.path.join(OUT, 'scope_browser.png')
    page.screenshot(path=shot, full_page=True)
    assert open(shot, 'rb').read(8) == b'\x89PNG\r\n\x1a\n'


# What each plot shows: the y tick labels uPlot drew (axes[1]._values: the strings it put on
# the canvas), the width each takes in the axis' font beside the room the axis leaves it, the y
# range, and the least and greatest value plotted inside the visible time range.
AXES = '''(() => Object.fromEntries(Object.entries(window.scope.charts).map(([name, c]) => {
  const u = c.plot, axis = u.axes[1], x = u.scales.x;
  u.ctx.font = axis.font[0];
  const labels = axis._values || [];
  let lo = Infinity, hi = -Infinity;
  u.data.slice(1).forEach((series) => series.forEach((v, i) => {
    const t = u.data[0][i];
    if (v != null && t >= x.min && t <= x.max) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  }));
  return [name, {labels, x_labels: u.axes[0]._values || [],
    widths: labels.map((v) => u.ctx.measureText(v).width / devicePixelRatio),
    room: axis._size - axis.ticks.size - axis.gap,
    ymin: u.scales.y.min, ymax: u.scales.y.max, lo, hi}];
})))()'''


def _axes(page) -> dict:
    page.wait_for_function('window.scope.draws > 0', timeout=10000)
    return page.evaluate(AXES)


def _check_settled_axes(page, state: str, timeout: float = 20.0) -> None:
    """`_check_axes` on a settled signal, once what the plots show has settled too: the plots'
    own time range can still hold samples from before the signal came to rest (on a loaded
    machine the page redraws late), which are not the settled signal stretched. A page that
    stretches a settled signal fails every look until the timeout."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return _check_axes(_axes(page), state, settled=True)
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _check_axes(axes: dict, state: str, settled: bool) -> None:
    """Every plot's tick labels differ and fit; a settled signal is drawn flat in the middle."""
    assert len(axes) == 4, axes
    for name, a in axes.items():
        where = f'{state}: the {name} plot ({a})'
        labels = a['labels']
        assert len(labels) >= 2 and len(set(labels)) == len(labels), \
            f'{where}: its y tick labels repeat or are too few: {labels}'
        assert len(set(a['x_labels'])) == len(a['x_labels']) >= 2, where
        assert max(a['widths']) <= a['room'] + 0.5, f'{where}: labels wider than their axis'
        assert a['ymin'] <= a['lo'] <= a['hi'] <= a['ymax'], f'{where}: data off the plot'
        if settled:
            span, spread = a['ymax'] - a['ymin'], a['hi'] - a['lo']
            middle = (a['ymin'] + a['ymax']) / 2
            assert spread <= span / 3, f'{where}: a settled signal stretched over the plot'
            assert abs((a['lo'] + a['hi']) / 2 - middle) <= span / 10, \
                f'{where}: a settled signal off the middle of its plot'


# A signal at rest over the whole visible window moves less than this (the test's own idea of
# settled, well inside the least span the page gives each plot)
SETTLED = {'x_m': 2e-4, 'theta': 2e-3, 'voltage_applied': 0.0, 'current': 2e-3}
SPREADS = '''Object.fromEntries(%s.map((k) => {
  const s = window.scope, d = s.data, from = s.tmax - s.window;
  const v = d[k].filter((x, i) => x != null && d.t[i] >= from);
  return [k, v.length ? Math.max(...v) - Math.min(...v) : null];
}))''' % list(SETTLED)


def _wait_settled(page, what: str, timeout: float = 60.0) -> None:
    last = {}

    def settled():
        last.update(page.evaluate(SPREADS))
        return all(last[k] is not None and last[k] <= limit for k, limit in SETTLED.items())
    try:
        eventually(settled, timeout, what)
    except AssertionError as error:
        raise AssertionError(f'{error}: spreads over the window {last}') from None


def test_axes_label_each_tick_distinctly_and_show_a_settled_signal_flat(rig):
    """The y axes: at rest, after a voltage step and settled away from 0, every
    plot's tick labels differ (a settled x_m once read "0.5" four times), and a settled signal
    is flat in the middle of its plot, not its noise stretched over the full height."""
    page = rig.page
    page.click('#reset')
    eventually(lambda: page.locator('#answer').inner_text() ==
               'reset: plant back to its initial state', 10, 'the reset answer')
    _wait_settled(page, 'the plant at rest after its reset')
    _check_settled_axes(page, 'at rest, 0 V')

    rig.set_parameter('command_timeout', 0.0)  # only the page's release ends the step
    try:
        page.locator('#voltage').fill('2')
        rig.wait_applied(2.0)
        time.sleep(1.5)
        _check_axes(_axes(page), 'moving, 2 V step', settled=False)
        page.click('#release')
        rig.wait_applied(0.0)
    finally:
        rig.set_parameter('command_timeout', 0.2)
    _wait_settled(page, 'the load at rest after the step')
    assert abs(page.evaluate('window.scope.data.x_m[window.scope.data.x_m.length - 1]')) > 0.05
    _check_settled_axes(page, 'settled away from 0 after the step, 0 V')
    assert rig.errors == [], rig.errors


def _chromium_roots() -> set:
    """Main Chromium processes started below this test process (by its Playwright)."""
    parent, command = {}, {}
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                parent[int(entry)] = int(open(f'/proc/{entry}/stat').read()
                                         .rsplit(')', 1)[1].split()[1])
                command[int(entry)] = open(f'/proc/{entry}/cmdline', 'rb').read().split(b'\0')[0]
            except (OSError, IndexError, ValueError):
                continue

    def ours(pid):
        while pid > 1:
            pid = parent.get(pid, 0)
            if pid == os.getpid():
                return True
        return False
    chromium = {pid for pid, cmd in command.items() if cmd.endswith(b'/chromium')}
    return {pid for pid in chromium if parent.get(pid) not in chromium and ours(pid)}


def test_killing_the_browser_changes_nothing_on_the_node(rig, tmp_path):
    before = _chromium_roots()
    browser = rig.playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
    page, _ = rig.open(browser)
    pid, = _chromium_roots() - before
    rig.set_parameter('command_timeout', 0.0)
    try:
        # a page that holds a voltage and dies: the scope ends that voltage (0 V)
        page.locator('#voltage').fill('2')
        rig.wait_applied(2.0)
        os.kill(pid, signal.SIGKILL)
        rig.wait_applied(0.0, 30.0)
        # a page that holds nothing and dies: the node goes on exactly as it was
        second = rig.playwright.chromium.launch(executable_path=CHROMIUM, headless=True)
        rig.open(second)
        pid, = _chromium_roots() - before
        commander = Commander(rig, 1.5)
        try:
            record = str(tmp_path / 'browser_killed.mcap')
            rig.set_parameter('record_file', record)
            count = len(rig.applied)
            os.kill(pid, signal.SIGKILL)
            time.sleep(2.0)
            with rig.probe.lock:
                since = [m.data for _, m in rig.applied[count:]]
            assert len(since) > 100 and set(since) == {1.5}, set(since)
            _held_throughout(_stop_recording(rig, record), 1.5, 1.0, 'the browser killed')
        finally:
            commander.stop()
        assert rig.sim.process.poll() is None and rig.scope.process.poll() is None
        t = rig.tmax()
        eventually(lambda: rig.tmax() > t + 0.5, 10, 'the other page still advancing')
    finally:
        rig.set_parameter('command_timeout', 0.2)
        for b in (browser, locals().get('second')):
            try:
                b.close()
            except Exception:  # noqa: BLE001 - killed
                pass


def _new_scope_hears_the_node(rig, page, timeout: float) -> str | None:
    """A scope just started (the last was killed): None once its data reach the page. If in
    ``timeout`` s none came while the node published, and that is all that went wrong, why
    (the symptom of eProsima/Fast-DDS#5053, see below); anything else fails at once."""
    scope = rig.scope

    def alive():
        assert scope.process.poll() is None, \
            f'the new scope exited ({scope.process.returncode}):\n' + ''.join(scope.output)
        assert rig.errors == [], f'the page failed: {rig.errors}'
    eventually(lambda: alive() or page.locator('#link').inner_text() == 'live', 30,
               'the page back live')
    page.evaluate('window.scope.status = null')  # from here on: the new scope's word only
    published = len(rig.applied)
    deadline = time.monotonic() + timeout
    while rig.tmax() is None and time.monotonic() < deadline:
        alive()
        time.sleep(0.05)
    if rig.tmax() is not None:
        return None
    alive()
    status = page.evaluate('window.scope.status')
    assert status is not None, 'the new scope sent the page no status in ' \
        f'{timeout:g} s:\n' + ''.join(scope.output)
    assert not status['state_rate'], (f'the new scope received states ({status}), yet the page '
                                      f'shows none:\n' + ''.join(scope.output))
    node_published = len(rig.applied) - published
    assert node_published > 100 and rig.sim.process.poll() is None, \
        f'the node published {node_published} voltage_applied meanwhile:\n{rig.sim.text}'
    return (f'the new scope received no data in {timeout:g} s while the node published '
            f'({node_published} voltage_applied reached this test; the scope '
            f'{"found " + status["node"] if status["node"] else "found no node"}; its status '
            f'{status["message"]!r}); its output:\n' + ''.join(scope.output))


@pytest.mark.hands_over_children  # the new scope it starts is the rig's from then on
def test_killing_the_scope_changes_nothing_on_the_node(rig, tmp_path):
    page = rig.page
    # The commander's 20 ms re-sends, not the scope, keep the voltage: the node's 0.2 s
    # watchdog off, so a command late on a loaded machine (a fresh-clone CI run saw one 0 V
    # period in the kill) cannot pass for something the kill did; the commander sends 0 V
    # when stopped, and the watchdog is back on after
    rig.set_parameter('command_timeout', 0.0)
    try:
        commander = Commander(rig, 1.25)
    except BaseException:
        rig.set_parameter('command_timeout', 0.2)
        raise
    try:
        # the node's own account of every period from before the kill to after it
        record = str(tmp_path / 'scope_killed.mcap')
        rig.set_parameter('record_file', record)
        count = len(rig.applied)
        rig.scope.process.kill()
        rig.scope.process.wait(10)
        eventually(lambda: 'disconnected' in page.locator('#link').inner_text(), 10,
                   'the page saying it lost the scope')
        time.sleep(1.5)
        with rig.probe.lock:
            since = [m.data for _, m in rig.applied[count:]]
        assert len(since) > 100 and set(since) == {1.25}, set(since)
        _held_throughout(_stop_recording(rig, record), 1.25, 1.0, 'the scope killed')
        answer = rig.probe.call(SetBool, '/conveyor_simulator/pause', SetBool.Request(data=False))
        assert answer.success and rig.sim.process.poll() is None
        assert diagnostic_values(rig.probe.latest('/diagnostics'))['_level'] in (0, 1)
    finally:
        try:
            commander.stop()
        finally:
            rig.set_parameter('command_timeout', 0.2)
    # A new scope on the same port: the page reconnects by itself, and the scope has to find
    # the node again (DDS): room for a loaded machine. Fast DDS 2.14's shared-memory transport
    # can leave a process restarted after kill -9 unreached (eProsima/Fast-DDS#5053, seen twice
    # in CI: the new scope found the node, and no data came in 40 s): the new scope talks UDP
    # on loopback only, out of the dead one's shared memory. Should the symptom still show (a
    # live scope and page, the node publishing, the scope hearing nothing), one more scope
    # starts, and the run says so in pytest's warnings summary; a scope that exits, a page
    # error, a page that shows nothing of what the scope got fail at once.
    causes = []
    for attempt in (1, 2):
        rig.scope = Scope(rig.domain, rig.port, transports='UDPv4')
        cause = _new_scope_hears_the_node(rig, page, 40.0)
        if cause is None:
            break
        causes.append(f'scope {attempt}: {cause}')
        if attempt == 2:
            raise AssertionError('no data from a new scope (two tries):\n' + '\n'.join(causes))
        warnings.warn(UserWarning(f'a second new scope started: {causes[-1]}'), stacklevel=1)
        rig.scope.stop()
    t = rig.tmax()  # the new scope's time axis starts where it first heard the node
    eventually(lambda: rig.tmax() > t + 0.5, 30, 'the plots advancing again')
    assert rig.errors == [], rig.errors
