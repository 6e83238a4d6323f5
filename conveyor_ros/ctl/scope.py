"""``conveyorctl scope``: a live page of the conveyor in the browser.

    conveyorctl scope [--ns NS] [--host 127.0.0.1] [--port 8080]

Two threads in one process:

- the ROS thread reads the 1 kHz topics in batches (``client.Tap``), turns them into rows
  (``samples.Assembler``), keeps the last minute at the full rate (``samples.Ring``: the CSV
  download), and about 30 times a second hands the new rows, decimated to one per
  ``DISPLAY_STEP`` of node time, to the web side as one JSON text. It also follows the node's
  /diagnostics, calls its services and re-sends a voltage the page holds (30 Hz, so the node's
  watchdog does not trip).
- the asyncio thread serves the page's files, the CSV and one WebSocket per page (the
  ``websockets`` package). Each page has a short queue of its own: a slow page loses frames,
  one that reads nothing for ``SEND_TIMEOUT`` s or closes is dropped; neither can hold up the
  other pages, the ROS thread or the node (the node publishes best effort to this reader and
  never waits for it). The status counts the pages and the frames slow ones lost.

Safety: a voltage a page holds ends (0 V, sent three times) when that page releases it, closes
or drops, and when the scope stops. If the scope is killed outright, the node's command
watchdog (``command_timeout``) brings it to 0 V.

Loopback (127.0.0.1) by default: whoever reaches the page can command the motor. The WebSocket
accepts only pages served from this scope (Origin must match Host), and on loopback only the
loopback host names, so another web site open in the same browser cannot command it.
"""
from __future__ import annotations

import asyncio
import json
import math
import mimetypes
import os
import queue
import socket
import threading
import time

import numpy as np

from ..plant import plotting
from .client import HEALTH, CtlError, Session, diagnostic_values, join, normalize_namespace, number
from .samples import COL, Assembler, Ring, rows_to_csv


def static_dir() -> str:
    """The page's files: beside this module in a source tree or editable install, else in the
    package's share/ folder (a colcon install puts them there, see setup.py)."""
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'static')
    if os.path.isfile(os.path.join(here, 'index.html')):
        return here
    try:
        from ament_index_python.packages import get_package_share_directory
        share = os.path.join(get_package_share_directory('conveyor_ros'), 'static')
    except Exception as error:  # noqa: BLE001 - PackageNotFoundError, no ament index
        raise CtlError(f'the scope\'s page is missing: not in {here}, and no installed '
                       f'conveyor_ros share folder ({error})') from None
    if not os.path.isfile(os.path.join(share, 'index.html')):
        raise CtlError(f'the scope\'s page is missing: not in {here} nor in {share}')
    return share


DEFAULT_HOST, DEFAULT_PORT = '127.0.0.1', 8080
WINDOW = 10.0  # s shown
HISTORY = 60.0  # s kept at the full rate (CSV download)
DISPLAY_STEP = 0.005  # s of node time per point sent to a page (200 points/s)
# s between ticks: a batch taken from DDS (its history holds 2 s), a frame to the pages, a held
# voltage re-sent (the watchdog's default command_timeout is 0.2 s)
TICK = 1 / 30
ZERO_REPEATS = 3  # 0 V is sent this often (the node subscribes best effort)
CLIENT_QUEUE = 8  # frames waiting for one page before its oldest are dropped
# bytes the kernel may hold unsent for one page (Linux doubles it): a page that stops reading
# backs up within seconds, and then loses frames, instead of a send buffer grown to megabytes
# (Linux's autotuning) taking minutes of frames that would reach it ever later
PAGE_SEND_BUFFER = 16 * 1024
SEND_TIMEOUT = 10.0  # s a send may wait on a page before the scope drops that page
SIGNALS = ('x_m', 'setpoint', 'theta', 'voltage_cmd', 'voltage_applied', 'current')
LOOPBACK = ('127.0.0.1', 'localhost', '::1', '[::1]')


def _json_list(values, digits: int) -> list:
    return [None if v != v else round(v, digits) for v in values.tolist()]


class Decimator:
    """One row per ``step`` of node time (the first row in each step), for display only."""

    def __init__(self, step: float):
        self.step = step
        self.bucket = -math.inf

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        if not len(rows):
            return rows
        buckets = np.floor(rows[:, 0] / self.step)
        keep = np.empty(len(rows), dtype=bool)
        keep[0] = buckets[0] != self.bucket
        keep[1:] = buckets[1:] != buckets[:-1]
        self.bucket = buckets[-1]
        return rows[keep]

    def reset(self) -> None:
        self.bucket = -math.inf


class Bridge:
    """The ROS thread (see the module's docstring)."""

    def __init__(self, ns: str, node_name: str | None, hub: 'Hub', say=print):
        self.say = say
        self.ns = normalize_namespace(ns)
        self.find_error = None
        self.node_name = node_name
        self.hub = hub
        self.controls: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()  # guards ring, assembler origin, torque constant
        self.ring = Ring(int(HISTORY * 2000) + 1)  # a minute at up to 2 kHz
        self.assembler = Assembler()
        self.decimator = Decimator(DISPLAY_STEP)
        self.torque_constant = None
        self.voltage_limit = 24.0
        self.hold = None  # (client id, volts) of the page holding a voltage
        self.running = threading.Event()
        self.running.set()
        self.started = threading.Event()
        self.error = None
        self.session = None
        self.received = 0
        self._rate = (time.monotonic(), 0, None)
        self._pending = []  # rows not yet sent to the pages
        self._setpoint_polled = None
        self.thread = threading.Thread(target=self._main, name='scope-ros', daemon=True)

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        self.thread.start()
        self.started.wait(30.0)
        if self.error is not None:
            raise self.error

    def stop(self) -> None:
        self.running.clear()
        if self.thread.ident is not None:  # started
            self.thread.join(timeout=5.0)

    def _main(self) -> None:
        try:
            self.session = Session(self.ns, 'conveyor_scope')
            self.tap = self.session.tap(('voltage_applied', 'joint_states', 'voltage_cmd',
                                         'load_position_setpoint'), depth=2000, raw=True)
            self.voltage_pub = self.session.publisher('voltage_cmd')
            self.setpoint_pub = self.session.publisher('load_position_setpoint')
            self.session.watch_diagnostics()
            # a control from a page wakes the executor at once (no polling)
            self.wake = self.session.node.create_guard_condition(self._controls)
        except Exception as error:  # noqa: BLE001 - reported by start()
            self.error = error
            self.started.set()
            return
        self.started.set()
        try:
            self._loop()
        finally:
            self._release(None)  # whoever held a voltage: 0 V before the scope goes
            self.session.close()

    def _loop(self) -> None:
        """One tick per frame: take the batch, re-send a held voltage, send the frame. Between
        ticks the executor waits for diagnostics, service answers and controls (a guard
        condition wakes it), so the thread sleeps unless there is work."""
        session = self.session
        next_tick = next_look = next_status = time.monotonic()
        while self.running.is_set():
            session.executor.spin_once(timeout_sec=max(0.0, next_tick - time.monotonic()))
            now = time.monotonic()
            if now < next_tick:
                continue
            next_tick = _next(next_tick, TICK, now)
            self._take()
            if self.hold is not None:
                self.voltage_pub.publish(_float64(self.hold[1]))
            self._frame()
            if now >= next_look:
                self._look()
                next_look = now + (2.0 if session.target is not None else 0.5)
            if now >= next_status or session.diagnostics_at > self._status_sent:
                next_status = now + 1.0
                self._status()

    _status_sent = -math.inf

    # ------------------------------------------------------------------ data
    def _take(self) -> None:
        tap = self.tap
        applied = tap.take('voltage_applied')
        joints = tap.take('joint_states')
        applied += tap.take('voltage_applied')  # published before the states just taken
        rows = self.assembler.feed_raw(joints, applied, tap.take('voltage_cmd'),
                                       tap.take('load_position_setpoint'))
        if not len(rows):
            return
        self.received += len(rows)
        restarted = np.nonzero(np.diff(rows[:, 0]) < 0)[0]
        with self.lock:
            if restarted.size or self.assembler.restarts:
                # the node started again: its time runs from 0 again, so does the view
                self.assembler.restarts = 0
                self.ring.clear()
                self.decimator.reset()
                self._pending.clear()
                if restarted.size:
                    rows = rows[restarted[-1] + 1:]
                self.hub.post(json.dumps({'type': 'restart'}))
            self.ring.extend(rows)
        self._pending.append(rows)

    def _frame(self) -> None:
        if not self._pending:
            return
        rows = self.decimator(np.concatenate(self._pending))
        self._pending = []
        if len(rows):
            self.hub.post(self.frame(rows))

    def frame(self, rows: np.ndarray) -> str:
        """Rows as the page's data message: time and one list per signal (null for NaN)."""
        effort = rows[:, COL['effort']]
        current = effort / self.torque_constant if self.torque_constant else effort
        columns = {'t': _json_list(rows[:, COL['time']], 4)}
        for name in SIGNALS:
            values = current if name == 'current' else rows[:, COL[name]]
            columns[name] = _json_list(values, 6)
        return json.dumps({'type': 'data', **columns}, separators=(',', ':'))

    def history(self) -> str | None:
        """The last WINDOW seconds, decimated, for a page that just connected."""
        with self.lock:
            rows = self.ring.last(WINDOW)
        if not len(rows):
            return None
        return self.frame(Decimator(DISPLAY_STEP)(rows))

    def csv(self) -> tuple[str, str]:
        with self.lock:
            rows = self.ring.last(HISTORY)
            origin = self.assembler.origin_ns or 0
            km = self.torque_constant
        target = self.session.target
        node = target.fqn if target else self.ns
        name = (node.strip('/').replace('/', '_') or 'conveyor') + time.strftime(
            '_%Y%m%d_%H%M%S.csv')
        return name, rows_to_csv(rows, origin, km, f'conveyorctl scope: last '
                                                   f'{HISTORY:g} s of {node}')

    # ------------------------------------------------------------------ the node
    def _look(self) -> None:
        """Find the node (again, if it went), and the setpoint of a controller by its
        parameter (the PID takes its setpoint from there when nobody publishes one)."""
        session = self.session
        target = session.target
        present = target is not None and any(t.fqn == target.fqn for t in session.candidates())
        if not present:
            if target is not None:
                session.target = None
                self.hub.post(self.hello_text())
            try:
                session.find(timeout=0.0, node_name=self.node_name)
                self.find_error = None
            except CtlError as error:
                self.find_error = str(error) if 'several' in str(error) else None
                return
            values = {}
            try:
                values = session.get_parameters(session.target, ['voltage_limit'], timeout=2.0)
            except CtlError:
                pass
            km = session.torque_constant()
            with self.lock:
                self.torque_constant = km
            if isinstance(values.get('voltage_limit'), float):
                self.voltage_limit = values['voltage_limit']
            self.hub.post(self.hello_text())
            lines = session.summary()
            if lines:  # beside the scope's URL (make run prints both)
                self.say('\n'.join(lines + [f'  scope       {self.hub.url}']), flush=True)
        self._poll_setpoint()

    def _poll_setpoint(self) -> None:
        session = self.session
        topic = join(self.ns, 'load_position_setpoint')
        me = session.node.get_name()
        for info in session.node.get_subscriptions_info_by_topic(topic):
            if info.node_name.startswith(me):
                continue
            from rcl_interfaces.srv import GetParameters
            client = session.client(GetParameters, join(info.node_namespace, info.node_name)
                                    + '/get_parameters')
            if not client.service_is_ready():
                continue
            future = client.call_async(GetParameters.Request(names=['setpoint']))
            future.add_done_callback(self._on_setpoint_parameter)
            return

    def _on_setpoint_parameter(self, future) -> None:
        try:
            values = future.result().values
        except Exception:  # noqa: BLE001 - a controller that left
            return
        if not values or values[0].type != 3:  # PARAMETER_DOUBLE
            return
        value = values[0].double_value
        # a changed parameter is the newest setpoint; an unchanged one does not override what
        # arrived on the topic since
        if value != self._setpoint_polled and (self._setpoint_polled is not None
                                               or math.isnan(self.assembler.setpoint)):
            self.assembler.setpoint = value
        self._setpoint_polled = value

    def _status(self) -> None:
        session = self.session
        self._status_sent = session.diagnostics_at
        now = time.monotonic()
        t0, n0, rate = self._rate
        if now - t0 >= 1.0:
            rate = (self.received - n0) / (now - t0)
            self._rate = (now, self.received, rate)
        status = session.diagnostics if session.target is not None else None
        values = diagnostic_values(status) if status is not None else {}
        level = None
        if status is not None:
            level = status.level[0] if isinstance(status.level, bytes) else status.level
        stale = now - session.diagnostics_at > 5.0
        self.hub.post(json.dumps({
            'type': 'status',
            'node': session.target.fqn if session.target else None,
            'health': 'STALE' if status is not None and stale else HEALTH.get(level, 'NONE'),
            'message': (status.message if status is not None else self.find_error or
                        f'waiting for a conveyor node in {self.ns}'),
            'fault': values.get('fault_reasons', ''),
            'backend': values.get('backend'),
            'model': values.get('model') or values.get('protocol'),
            'watchdog': values.get('watchdog'),
            'paused': values.get('paused') == 'True',
            'lateness_p99': _finite(number(values.get('lateness_p99'))),
            'overruns': values.get('overruns'),
            'skipped_periods': values.get('skipped_periods'),
            'command_age': values.get('command_age'),
            'requested_voltage': _finite(number(values.get('requested_voltage'))),
            'state_rate': rate,
            'pages': len(self.hub.clients),
            'frames_dropped': self.hub.dropped,
            'holder': self.hold[0] if self.hold else None,
            'holding': self.hold[1] if self.hold else None,
        }))

    def hello(self) -> dict:
        target = self.session.target if self.session else None
        return {
            'type': 'hello', 'node': target.fqn if target else None,
            'kind': target.kind if target else None,
            'services': list(target.services) if target else [],
            'namespace': self.ns, 'window': WINDOW, 'history': HISTORY,
            'voltage_limit': self.voltage_limit,
            'current': 'current' if self.torque_constant else 'torque',
            'colours': plotting.SIGNAL_COLOURS,
            'labels': plotting.RUN_LABELS,
        }

    def hello_text(self) -> str:
        return json.dumps(self.hello())

    # ------------------------------------------------------------------ controls
    def control(self, client, message: dict) -> None:
        """From the web thread: a page's control, handled in the ROS thread."""
        self.controls.put((client, message))
        wake = getattr(self, 'wake', None)
        if wake is not None:
            try:
                wake.trigger()
            except Exception:  # noqa: BLE001 - shutting down
                pass

    def _controls(self) -> None:
        while True:
            try:
                client, message = self.controls.get_nowait()
            except queue.Empty:
                return
            try:
                self._control(client, message)
            except (CtlError, ValueError, TypeError, KeyError) as error:
                client.answer(message.get('type', '?'), False, str(error))

    def _control(self, client, message: dict) -> None:
        kind = message.get('type')
        if kind == 'voltage':
            volts = float(message['value'])
            if not math.isfinite(volts):
                raise ValueError('the voltage must be a finite number')
            self.hold = (client.id, volts)
            self.voltage_pub.publish(_float64(volts))
            self._status()
        elif kind == 'release':
            self._release(None)
            client.answer('release', True, '0 V sent; this page commands nothing')
        elif kind == 'setpoint':
            value = float(message['value'])
            if not math.isfinite(value):
                raise ValueError('the setpoint must be a finite number')
            self.setpoint_pub.publish(_float64(value))
            listeners = self.setpoint_pub.get_subscription_count() - 1  # minus this tap
            client.answer('setpoint', listeners > 0,
                          f'setpoint {value:g} m published' if listeners > 0 else
                          f'setpoint {value:g} m published, but nobody subscribes '
                          f'load_position_setpoint (no controller running?)')
        elif kind == 'service':
            self._service(client, str(message.get('name')))
        elif kind == 'closed':  # the page went: end a voltage it held
            if self.hold is not None and self.hold[0] == client.id:
                self._release(None)
        else:
            raise ValueError(f'unknown control {kind!r}')

    def _release(self, _client) -> None:
        if self.hold is None:
            return
        self.hold = None
        for _ in range(ZERO_REPEATS):
            self.voltage_pub.publish(_float64(0.0))
        self._status()

    def _service(self, client, name: str) -> None:
        session = self.session
        if session.target is None:
            raise CtlError(f'no conveyor node in {self.ns} yet')
        from std_srvs.srv import SetBool, Trigger
        short = 'pause' if name == 'resume' else name
        session.require(short)
        if short == 'pause':
            srv, request = SetBool, SetBool.Request(data=name == 'pause')
        else:
            srv, request = Trigger, Trigger.Request()
        service = session.client(srv, session.target.service(short))
        if not service.service_is_ready():
            raise CtlError(f'{session.target.service(short)} is not available')
        future = service.call_async(request)

        def done(future):
            try:
                response = future.result()
                client.answer(name, bool(response.success), response.message)
            except Exception as error:  # noqa: BLE001
                client.answer(name, False, str(error))
        future.add_done_callback(done)


def _next(deadline: float, period: float, now: float) -> float:
    """The next deadline on a fixed grid; after a stall, from now (no burst to catch up)."""
    deadline += period
    return deadline if deadline > now else now + period


def _float64(value: float):
    from std_msgs.msg import Float64
    return Float64(data=float(value))


def _finite(value):
    return value if isinstance(value, float) and math.isfinite(value) else None


class Client:
    """One page: its queue of frames and a way back for answers (thread-safe)."""

    _ids = iter(range(1, 1 << 62))

    def __init__(self, hub: 'Hub', connection):
        self.id = next(self._ids)
        self.hub = hub
        self.connection = connection
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=CLIENT_QUEUE)
        self.dropped = 0

    def push(self, text: str) -> None:  # in the event loop
        if self.queue.full():
            self.queue.get_nowait()  # a slow page loses its oldest frame, nobody waits
            self.dropped += 1
            self.hub.dropped += 1
        self.queue.put_nowait(text)

    def answer(self, name: str, success: bool, message: str) -> None:  # from any thread
        self.hub.post(json.dumps({'type': 'answer', 'name': name, 'success': success,
                                  'message': message}), only=self)


class Hub:
    """The asyncio side: pages, their queues, the HTTP routes."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.url = url_of(host, port)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[Client] = set()
        self.dropped = 0  # frames slow pages lost, all pages since the start
        self.bridge: Bridge | None = None
        self.files = {}
        static = static_dir()
        for directory, _, names in os.walk(static):
            for name in names:
                path = os.path.join(directory, name)
                route = '/' + os.path.relpath(path, static).replace(os.sep, '/')
                self.files[route] = path
        self.files['/'] = self.files['/index.html']

    def post(self, text: str, only: Client | None = None) -> None:
        """From any thread: a text to every page (or one)."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._deliver, text, only)
        except RuntimeError:  # the loop is closing
            pass

    def _deliver(self, text: str, only: Client | None) -> None:
        for client in ([only] if only is not None else list(self.clients)):
            if client in self.clients:
                client.push(text)

    # ------------------------------------------------------------------ HTTP
    def _allowed_host(self, request) -> bool:
        host = request.headers.get('Host', '')
        if self.host not in LOOPBACK:
            return True  # served to the network on purpose
        name = host.rsplit(':', 1)[0] if not host.startswith('[') else host.split(']')[0] + ']'
        return name in LOOPBACK

    async def process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        def respond(status: int, reason: str, body: bytes, content_type: str,
                    extra: dict | None = None):
            headers = Headers({'Content-Type': content_type, 'Content-Length': str(len(body)),
                               'Cache-Control': 'no-store', 'Connection': 'close',
                               'X-Content-Type-Options': 'nosniff', **(extra or {})})
            return Response(status, reason, headers, body)
        if not self._allowed_host(request):
            return respond(403, 'Forbidden', b'wrong Host for a loopback server\n',
                           'text/plain; charset=utf-8')
        path = request.path.split('?', 1)[0]
        if path == '/ws':
            origin = request.headers.get('Origin')
            if origin is not None and origin != 'http://' + request.headers.get('Host', ''):
                return respond(403, 'Forbidden', b'this WebSocket serves its own page only\n',
                               'text/plain; charset=utf-8')
            return None  # the WebSocket handshake goes on
        if path == '/download.csv':
            name, text = await asyncio.to_thread(self.bridge.csv)
            return respond(200, 'OK', text.encode(), 'text/csv; charset=utf-8',
                           {'Content-Disposition': f'attachment; filename="{name}"'})
        file = self.files.get(path)
        if file is None:
            return respond(404, 'Not Found', b'not found\n', 'text/plain; charset=utf-8')
        with open(file, 'rb') as stream:
            body = stream.read()
        kind = mimetypes.guess_type(file)[0] or 'text/plain'
        if kind.startswith('text/') or kind.endswith('javascript'):
            kind += '; charset=utf-8'
        return respond(200, 'OK', body, kind)

    # ------------------------------------------------------------------ WebSocket
    async def handler(self, connection) -> None:
        sock = connection.transport.get_extra_info('socket')
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PAGE_SEND_BUFFER)
        client = Client(self, connection)
        self.clients.add(client)
        sender = asyncio.create_task(self._send(client))
        try:
            async for text in connection:
                try:
                    message = json.loads(text)
                    if not isinstance(message, dict):
                        raise ValueError
                except ValueError:
                    client.answer('?', False, 'not a JSON object')
                    continue
                self.bridge.control(client, message)
        except Exception:  # noqa: BLE001 - a page that went away in any manner
            pass
        finally:
            self.clients.discard(client)
            sender.cancel()
            self.bridge.control(client, {'type': 'closed'})

    async def _send(self, client: Client) -> None:
        """To one page: hello, the last window, then its queue. A send that waits SEND_TIMEOUT
        on a page that reads nothing ends the page (websockets' ping timeout cannot: its ping
        waits behind the frames), so the handler cleans up and a voltage it held ends."""
        connection = client.connection
        try:
            await asyncio.wait_for(connection.send(json.dumps(
                {**self.bridge.hello(), 'you': client.id})), SEND_TIMEOUT)
            history = await asyncio.to_thread(self.bridge.history)
            if history is not None:
                await asyncio.wait_for(connection.send(history), SEND_TIMEOUT)
            while True:
                text = await client.queue.get()
                await asyncio.wait_for(connection.send(text), SEND_TIMEOUT)
        except asyncio.TimeoutError:
            connection.transport.abort()  # the handler's loop ends: it cleans up
        except Exception:  # noqa: BLE001 - closed: the handler cleans up
            pass

    async def serve(self, ready: asyncio.Event | None = None, stop: asyncio.Event | None = None):
        from websockets.asyncio.server import serve
        self.loop = asyncio.get_running_loop()
        async with serve(self.handler, self.host, self.port, process_request=self.process_request,
                         compression=None, ping_interval=5, ping_timeout=10, max_size=2**16,
                         close_timeout=1,
                         server_header='conveyorctl-scope') as server:
            sockets = server.sockets
            if sockets:
                self.port = sockets[0].getsockname()[1]
            self.url = url_of(self.host, self.port)
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.Future())


def url_of(host: str, port: int) -> str:
    shown = f'[{host}]' if ':' in host else host
    return f'http://{shown}:{port}/'


def run_scope(ns: str, host: str, port: int, node_name: str | None = None,
              say=print) -> int:
    hub = Hub(host, port)
    bridge = Bridge(ns, node_name, hub, say)
    hub.bridge = bridge

    async def main():
        ready = asyncio.Event()
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        task = asyncio.create_task(hub.serve(ready, stop))
        done, _ = await asyncio.wait([task, asyncio.create_task(ready.wait())],
                                     return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            task.result()  # raises: e.g. the port is taken
        where = ('loopback only: this machine alone can open it' if host in LOOPBACK else
                 f'on {host}: ANY machine that reaches it can command the motor')
        say(f'scope: {url_of(host, hub.port)} ({where}; --host/--port to change) for the '
            f'conveyor in {bridge.ns}; Ctrl-C stops it', flush=True)
        # only now: the URL is the first line, whatever the bridge finds and says first
        await asyncio.to_thread(bridge.start)
        await task

    try:
        asyncio.run(main())
    except OSError as error:
        raise CtlError(f'cannot serve on {host}:{port}: {error.strerror or error}') from None
    finally:
        bridge.stop()
    return 0
