"""The scope's ROS thread, `Bridge`: it takes the node's 1 kHz topics in batches into the
stream (`stream.Samples`) about 30 times a second, follows the node (found by its services,
found again when it comes back) and its /diagnostics for the status line, and carries out the
pages' controls: a voltage held (re-sent every tick, so the node's watchdog does not trip, and
0 V when its page lets go, closes or drops), a setpoint, the node's services.
"""
from __future__ import annotations

import json
import math
import queue
import threading
import time
import typing

from ...plant import plotting
from ..client import HEALTH, CtlError, Session, diagnostic_values, join, normalize_namespace, number
from ..samples import rows_to_csv
from ..status import fault_text
from .stream import HISTORY, WINDOW, Samples

if typing.TYPE_CHECKING:
    from .server import Hub

# s between ticks: a batch taken from DDS (its history holds 2 s), a frame to the pages, a held
# voltage re-sent (the watchdog's default command_timeout is 0.2 s)
TICK = 1 / 30
ZERO_REPEATS = 3  # 0 V is sent this often (the node subscribes best effort)


class Bridge:
    """The ROS thread (see the module's docstring)."""

    def __init__(self, ns: str, node_name: str | None, hub: Hub, say=print):
        self.say = say
        self.ns = normalize_namespace(ns)
        self.find_error = None
        self.node_name = node_name
        self.hub = hub
        self.controls: queue.SimpleQueue = queue.SimpleQueue()
        self.samples = Samples(hub.post)
        self.voltage_limit = 24.0
        self.hold = None  # (client id, volts) of the page holding a voltage
        self.running = threading.Event()
        self.running.set()
        self.started = threading.Event()
        self.error = None
        self.session = None
        self._rate = (time.monotonic(), 0, None)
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
            self.samples.take(self.tap)
            if self.hold is not None:
                self.voltage_pub.publish(_float64(self.hold[1]))
            self.samples.send()
            if now >= next_look:
                self._look()
                next_look = now + (2.0 if session.target is not None else 0.5)
            if now >= next_status or session.diagnostics_at > self._status_sent:
                next_status = now + 1.0
                self._status()

    _status_sent = -math.inf

    # ------------------------------------------------------------------ data
    def csv(self) -> tuple[str, str]:
        """The download: (file name, the last HISTORY s at the full rate as CSV)."""
        rows, origin, km = self.samples.last(HISTORY)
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
            with self.samples.lock:
                self.samples.torque_constant = km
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
                                               or math.isnan(self.samples.assembler.setpoint)):
            self.samples.assembler.setpoint = value
        self._setpoint_polled = value

    def _status(self) -> None:
        session = self.session
        self._status_sent = session.diagnostics_at
        now = time.monotonic()
        t0, n0, rate = self._rate
        if now - t0 >= 1.0:
            rate = (self.samples.received - n0) / (now - t0)
            self._rate = (now, self.samples.received, rate)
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
            'fault': fault_text(values, status.message if status is not None else '', level),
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
            'current': 'current' if self.samples.torque_constant else 'torque',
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

