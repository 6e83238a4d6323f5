"""The ROS side of ``conveyorctl``: find the conveyor node in a namespace, call its services and
its parameter services, publish commands, and read its 1 kHz topics in batches.

Finding the node: in the namespace, a node that offers ``~/pause`` (std_srvs/SetBool) and
publishes ``joint_states`` and ``voltage_applied`` there is a conveyor (simulator or driver
alike); one that also offers ``~/recover`` is a driver. Its ``/diagnostics`` status is the one
named ``<node>: conveyor``.

Reading 1 kHz topics: an rclpy executor costs tens of microseconds per callback, i.e. 40 % of
a core for two 1 kHz topics on this machine. The topics a ``Tap`` reads are therefore never
given to an executor: their subscriptions live on a node of their own, keep a deep best-effort
history in DDS, and are emptied in batches (``take_message`` until none is left, as the
executor itself does per message) a few dozen times a second: about 5 % of a core. Best
effort: the node's publishers never wait for this reader's acknowledgements.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import (
    DescribeParameters,
    GetParameters,
    GetParameterTypes,
    ListParameters,
    SetParameters,
)
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger

from conveyor_ros.errors import ConveyorError

#: the node's services conveyorctl calls, by short name (~/NAME)
SERVICES = {'reset': Trigger, 'pause': SetBool, 'recover': Trigger, 'enable': Trigger,
            'disable': Trigger}
DRIVER_ONLY = ('recover', 'enable', 'disable')
#: interface topics read by a Tap (relative: resolved in the namespace)
TOPIC_TYPES = {'joint_states': JointState, 'voltage_applied': Float64, 'voltage_cmd': Float64,
               'load_position_setpoint': Float64, 'motor_angle': Float64,
               'load_position': Float64, 'diagnostics': DiagnosticArray}
BEST_EFFORT = ReliabilityPolicy.BEST_EFFORT
#: parameters that hold the motor's torque constant K_m (N m/A): simulator, driver
TORQUE_CONSTANT_PARAMETERS = ('torque_constant', 'drive.torque_constant')
HEALTH = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}
ABSOLUTE = ('/diagnostics', '/clock')  # the interface's names outside the namespace


class CtlError(ConveyorError):
    """Something the user must hear about, as one line; ``status`` is the exit status."""

    def __init__(self, message: str, status: int = 2):
        super().__init__(message)
        self.status = status


class Refused(CtlError):
    """The node answered no (a service's success false, a parameter refused): exit status 1."""

    def __init__(self, message: str):
        super().__init__(message, status=1)


def normalize_namespace(ns: str | None) -> str:
    ns = (ns or '').strip()
    return '/' + ns.strip('/') if ns.strip('/') else '/'


def join(ns: str, name: str) -> str:
    return name if name.startswith('/') else (ns.rstrip('/') + '/' + name)


@dataclasses.dataclass
class Target:
    """The conveyor node found in a namespace."""

    name: str
    namespace: str
    services: tuple  # short names of the conveyor services it offers
    hardware_id: str = ''  # set when another node elsewhere has the same name (diagnostics)

    @property
    def fqn(self) -> str:
        return join(self.namespace, self.name)

    @property
    def kind(self) -> str:
        return 'driver' if 'recover' in self.services else 'simulator'

    def service(self, short: str) -> str:
        return f'{self.fqn}/{short}'

    def owns(self, status) -> bool:
        """Is this /diagnostics status this node's? (named '<node name>: conveyor')."""
        if status.name not in (f'{self.name}: conveyor', f'{self.fqn}: conveyor'):
            return False
        return not self.hardware_id or status.hardware_id == self.hardware_id


_SIGNALS: list = []  # the stop signals that arrived since the handlers were installed


def install_interrupt_handlers() -> None:
    """SIGINT and SIGTERM both raise KeyboardInterrupt, so every ``finally`` (0 V!) runs;
    rclpy's own handlers would shut the context down first, and a last 0 V could not be sent."""
    _SIGNALS.clear()

    def interrupt(signum, frame):
        _SIGNALS.append(signum)
        raise KeyboardInterrupt
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)


def stopped_by_signal(error: BaseException) -> bool:
    """Whether ``error`` is a stop signal: a KeyboardInterrupt, or whatever the handler's
    KeyboardInterrupt became when the signal landed inside rclpy's C++ (pybind11 turns it into
    a RuntimeError "Unable to convert call argument")."""
    return isinstance(error, KeyboardInterrupt) or bool(_SIGNALS)


def ignore_interrupts() -> None:
    """While zeroing and closing: a second Ctrl-C must not skip the 0 V."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def diagnostic_values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def number(text, default=math.nan) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return default


class Session:
    """One rclpy context and node in the namespace, and an executor for services and the
    (1 Hz) diagnostics. Not thread-safe: one thread uses it."""

    def __init__(self, ns: str = '/', name: str = 'conveyorctl'):
        self.ns = normalize_namespace(ns)
        self.context = rclpy.context.Context()
        rclpy.init(args=[], context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f'{name}_{os.getpid()}', namespace=self.ns,
                                      context=self.context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._tap_node = None
        self._clients = {}
        self.target: Target | None = None
        self.diagnostics = None  # latest DiagnosticStatus of the target
        self.diagnostics_at = -math.inf  # monotonic s
        self._diag_sub = None

    # ------------------------------------------------------------------ finding the node
    def candidates(self) -> list[Target]:
        found = []
        me = self.node.get_name()
        graph = self.node.get_node_names_and_namespaces()
        for name, namespace in graph:
            if namespace != self.ns or name == me:
                continue
            try:
                services = self.node.get_service_names_and_types_by_node(name, namespace)
                publishers = self.node.get_publisher_names_and_types_by_node(name, namespace)
            except Exception:  # noqa: BLE001 - the node left the graph meanwhile
                continue
            prefix = join(namespace, name) + '/'
            offered = {s[len(prefix):]: types for s, types in services if s.startswith(prefix)}
            topics = {t for t, _ in publishers}
            if ('std_srvs/srv/SetBool' in offered.get('pause', ())
                    and join(self.ns, 'joint_states') in topics
                    and join(self.ns, 'voltage_applied') in topics):
                short = tuple(s for s in SERVICES if s in offered)
                namesakes = sum(1 for n, _ in graph if n == name)
                found.append(Target(name, namespace, short, '' if namesakes == 1 else '?'))
        return found

    def find(self, timeout: float = 10.0, node_name: str | None = None) -> Target:
        """The conveyor node in the namespace (``node_name`` picks one of several)."""
        deadline = time.monotonic() + timeout
        while True:
            found = [t for t in self.candidates() if node_name in (None, t.name)]
            if len(found) == 1:
                break
            if len(found) > 1:
                raise CtlError(f'several conveyor nodes in {self.ns}: '
                               f'{", ".join(t.fqn for t in found)}; pick one with --node NAME')
            if time.monotonic() > deadline:
                what = f'node {node_name!r}' if node_name else 'conveyor node'
                raise CtlError(
                    f'no {what} in namespace {self.ns} after {timeout:g} s (looked for a node '
                    f'offering ~/pause and publishing joint_states there; is the simulator or '
                    f'driver running, with ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}?)')
            self.executor.spin_once(timeout_sec=0.1)
        target = found[0]
        if target.hardware_id == '?':  # a namesake elsewhere: tell diagnostics apart by backend
            target.hardware_id = 'simulator'
            if target.kind == 'driver':
                target.hardware_id = str(self.get_parameters(target, ['protocol'])
                                         .get('protocol') or '')
        self.target = target
        return target

    def summary(self, target: Target | None = None) -> list[str]:
        """The node's interface as the graph shows it, and how to command it (lines)."""
        target = target or self.target
        ns = target.namespace

        def names(entries, prefix=''):
            shown = []
            for name, types in sorted(entries):
                if name.startswith('/rosout') or name.startswith('/parameter_events') or \
                        (prefix and not name.startswith(prefix)):
                    continue
                inside = name.startswith(ns.rstrip('/') + '/') and name not in ABSOLUTE
                short = name[len(ns.rstrip('/')) + 1:] if inside else name
                shown.append(f'{short} ({types[0].replace("/msg/", "/").replace("/srv/", "/")})')
            return ', '.join(shown) or '--'
        try:
            subs = self.node.get_subscriber_names_and_types_by_node(target.name, ns)
            pubs = self.node.get_publisher_names_and_types_by_node(target.name, ns)
            services = self.node.get_service_names_and_types_by_node(target.name, ns)
        except Exception:  # noqa: BLE001 - gone meanwhile
            return []
        own = [(name.replace(target.fqn + '/', '~/'), types) for name, types in services
               if name.split('/')[-1] in SERVICES]
        flag = '' if self.ns == '/' else f' --ns {self.ns}'
        commands = [s for s in target.services for s in ((s, 'resume') if s == 'pause' else (s,))]
        return [
            f'conveyor {target.fqn} ({target.kind}):',
            f'  subscribes  {names(subs)}',
            f'  publishes   {names(pubs)}',
            f'  services    {names(own)}',
            f'  command     conveyorctl{flag} voltage 3 --for 2 (0 V after), conveyorctl{flag} '
            f'status, conveyorctl{flag} {"|".join(commands)}, conveyorctl --help',
        ]

    def require(self, short: str) -> Target:
        target = self.target
        if short not in target.services:
            hint = (f' ({short} is a driver service; this node is the simulator)'
                    if short in DRIVER_ONLY and target.kind == 'simulator' else '')
            raise CtlError(f'{target.fqn} offers no ~/{short}{hint}')
        return target

    # ------------------------------------------------------------------ diagnostics
    def watch_diagnostics(self) -> None:
        """Keep the target's latest /diagnostics status in ``self.diagnostics``."""
        def on_diagnostics(array):
            for status in array.status:
                if self.target is not None and self.target.owns(status):
                    self.diagnostics = status
                    self.diagnostics_at = time.monotonic()
        if self._diag_sub is None:
            self._diag_sub = self.node.create_subscription(DiagnosticArray, '/diagnostics',
                                                           on_diagnostics, 10)

    def wait_for_diagnostics(self, timeout: float, after: float = -math.inf):
        """The first status of the target received after monotonic time ``after``."""
        self.watch_diagnostics()
        deadline = time.monotonic() + timeout
        while self.diagnostics_at <= after:
            if time.monotonic() > deadline:
                raise CtlError(f'no /diagnostics from {self.target.fqn} within {timeout:g} s')
            self.executor.spin_once(timeout_sec=0.05)
        return self.diagnostics

    # ------------------------------------------------------------------ services
    def client(self, srv_type, name: str):
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def call(self, srv_type, name: str, request, timeout: float = 10.0):
        client = self.client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise CtlError(f'service {name} is not available (waited {timeout:g} s)')
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        if not future.done():
            client.remove_pending_request(future)
            raise CtlError(f'service {name} did not answer within {timeout:g} s')
        if future.exception() is not None:
            raise CtlError(f'service {name} failed: {future.exception()}')
        return future.result()

    def call_service(self, short: str, timeout: float = 10.0) -> tuple[bool, str]:
        """reset, recover, enable, disable (Trigger), pause/resume (SetBool ~/pause)."""
        name = 'pause' if short == 'resume' else short
        target = self.require(name)
        if name == 'pause':
            response = self.call(SetBool, target.service(name),
                                 SetBool.Request(data=short == 'pause'), timeout)
        else:
            response = self.call(Trigger, target.service(name), Trigger.Request(), timeout)
        return bool(response.success), response.message

    # ------------------------------------------------------------------ parameters
    def list_parameters(self, target: Target | None = None, timeout: float = 10.0) -> list:
        target = target or self.target
        response = self.call(ListParameters, target.service('list_parameters'),
                             ListParameters.Request(), timeout)
        return sorted(response.result.names)

    def get_parameters(self, target: Target | None, names, timeout: float = 10.0) -> dict:
        """name -> Python value, None for a parameter the node does not have."""
        target = target or self.target
        names = list(names)
        response = self.call(GetParameters, target.service('get_parameters'),
                             GetParameters.Request(names=names), timeout)
        if len(response.values) != len(names):
            # rclpy answers nothing at all when one name is not declared or has no value: ask
            # again for those that have one (their types say which)
            if len(names) == 1:
                return {names[0]: None}
            types = self.call(GetParameterTypes, target.service('get_parameter_types'),
                              GetParameterTypes.Request(names=names), timeout).types
            values = dict.fromkeys(names)
            if len(types) != len(names):  # a name not declared at all: one by one
                for name in names:
                    values.update(self.get_parameters(target, [name], timeout))
                return values
            known = [n for n, t in zip(names, types) if t != ParameterType.PARAMETER_NOT_SET]
            if known and len(known) < len(names):
                values.update(self.get_parameters(target, known, timeout))
            return values
        return {name: (None if value.type == ParameterType.PARAMETER_NOT_SET
                       else parameter_value_to_python(value))
                for name, value in zip(names, response.values)}

    def describe_parameter(self, name: str, timeout: float = 10.0):
        response = self.call(DescribeParameters, self.target.service('describe_parameters'),
                             DescribeParameters.Request(names=[name]), timeout)
        return response.descriptors[0] if response.descriptors else None

    def set_parameter(self, name: str, value, timeout: float = 10.0) -> tuple[bool, str]:
        message = Parameter(name, value=value).to_parameter_msg()
        response = self.call(SetParameters, self.target.service('set_parameters'),
                             SetParameters.Request(parameters=[message]), timeout)
        result = response.results[0]
        return bool(result.successful), result.reason

    def torque_constant(self) -> float | None:
        """K_m (N m/A) of the target, to show the armature current from joint_states effort."""
        try:
            values = self.get_parameters(self.target, TORQUE_CONSTANT_PARAMETERS)
        except CtlError:
            return None
        for name in TORQUE_CONSTANT_PARAMETERS:
            value = values.get(name)
            if isinstance(value, (int, float)) and value > 0:
                return float(value)
        return None

    # ------------------------------------------------------------------ topics
    def publisher(self, topic: str, reliable: bool = True, depth: int = 10):
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE if reliable
                         else BEST_EFFORT)
        return self.node.create_publisher(Float64, topic, qos)

    def wait_for_subscriber(self, publisher, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while publisher.get_subscription_count() == 0:
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def tap(self, topics, depth: int = 2000, raw: bool = False) -> 'Tap':
        if self._tap_node is None:
            self._tap_node = rclpy.create_node(f'{self.node.get_name()}_tap', namespace=self.ns,
                                               context=self.context,
                                               start_parameter_services=False)
        return Tap(self._tap_node, topics, depth, raw)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def close(self) -> None:
        try:
            self.executor.shutdown(timeout_sec=1.0)
            if self._tap_node is not None:
                self._tap_node.destroy_node()
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)


class Tap:
    """Best-effort subscriptions emptied in batches (see the module's docstring)."""

    def __init__(self, node, topics, depth: int, raw: bool):
        qos = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=BEST_EFFORT)
        self.raw = raw
        self.subscriptions = {
            topic: node.create_subscription(TOPIC_TYPES.get(topic.split('/')[-1], Float64),
                                            topic, _never_called, qos, raw=raw)
            for topic in topics}

    def take(self, topic: str) -> list:
        """Every message waiting on ``topic``: (message or bytes, info dict) in arrival order."""
        sub = self.subscriptions[topic]
        taken = []
        with sub.handle:
            take = sub.handle.take_message
            while True:
                item = take(sub.msg_type, self.raw)
                if item is None:
                    return taken
                taken.append(item)


def _never_called(message):  # a Tap's subscriptions are in no executor
    pass
