"""``conveyorctl`` (``ros2 run conveyor_ros conveyorctl``): operate a conveyor, simulator or
driver alike, through the shared interface only.

    conveyorctl [--ns NS] status [--once] [--json]
    conveyorctl voltage V [--for SECONDS]      # held (re-sent), 0 V at the end and on Ctrl-C
    conveyorctl setpoint X                     # load_position_setpoint, m
    conveyorctl reset | pause | resume | recover | enable | disable
    conveyorctl param get NAME | set NAME VALUE | list
    conveyorctl record --duration S --out run.mcap|run.csv [--topics ...]
    conveyorctl plot RUN.mcap|RUN.csv --out run.png
    conveyorctl scope [--host 127.0.0.1] [--port 8080]

``--ns`` (default: root) and ``--node`` may stand before or after the subcommand. Errors are
one line on stderr: exit status 1 when the node said no (a service answered false, a parameter
was refused, nobody took a setpoint, a voltage never got applied), 2 for anything else (bad
input, no node found, no answer). Nothing here leaves a voltage applied: ``voltage`` and the
scope send 0 V on every way out, and the node's watchdog covers a kill.
"""
from __future__ import annotations

import argparse
import math
import sys
import time

from .client import CtlError, Refused

SERVICE_COMMANDS = {
    'reset': 'the plant back to its initial state (~/reset)',
    'pause': 'freeze simulated time; a driver holds 0 V (~/pause true)',
    'resume': 'run on (~/pause false)',
    'recover': 'clear a driver fault once its cause is gone (~/recover)',
    'enable': 'enable the drive at 0 V (~/enable)',
    'disable': 'disable the drive at 0 V (~/disable)',
}
VOLTAGE_RESEND = 0.02  # s; the watchdog's default command_timeout is 0.2 s


def _common(parser: argparse.ArgumentParser, top: bool) -> None:
    default = None if top else argparse.SUPPRESS  # a subcommand's copy keeps the top's value
    parser.add_argument('--ns', default='/' if top else default, metavar='NAMESPACE',
                        help='namespace of the conveyor node (default: root)')
    parser.add_argument('--node', default=default, metavar='NAME',
                        help='node name, when the namespace holds several conveyors')
    parser.add_argument('--timeout', type=float, default=10.0 if top else default,
                        metavar='SECONDS', help='how long to look for the node and wait for '
                        'answers (default 10)')


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='conveyorctl', description='Operate and see a conveyor (simulator or CAN driver) '
        'through its ROS interface.')
    _common(parser, top=True)
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')

    def command(name, help_text):
        p = sub.add_parser(name, help=help_text, description=help_text)
        _common(p, top=False)
        return p

    p = command('status', 'live view of the node (refreshed 4 times a second)')
    p.add_argument('--once', action='store_true', help='print one snapshot and exit')
    p.add_argument('--json', action='store_true', help='the snapshot as JSON (implies --once)')
    p = command('voltage', 'hold a motor voltage (V); 0 V at the end and on Ctrl-C')
    p.add_argument('volts', type=str, metavar='V')
    p.add_argument('--for', dest='seconds', type=float, metavar='SECONDS',
                   help='hold this long (default: until Ctrl-C)')
    p = command('setpoint', 'publish load_position_setpoint (m) for a controller')
    p.add_argument('metres', type=str, metavar='X')
    for name, text in SERVICE_COMMANDS.items():
        command(name, text)
    p = command('param', 'get, set or list the node\'s parameters')
    actions = p.add_subparsers(dest='action', metavar='ACTION')
    actions.required = True
    g = actions.add_parser('get', help='print a parameter and its description')
    g.add_argument('name')
    s = actions.add_parser('set', help='set a parameter (the node may refuse, with its reason)')
    s.add_argument('name')
    s.add_argument('value')
    actions.add_parser('list', help='every parameter and its value')
    p = command('record', 'record the interface topics from outside into MCAP or CSV')
    p.add_argument('--duration', type=float, required=True, metavar='SECONDS')
    p.add_argument('--out', required=True, metavar='FILE', help='run.mcap or run.csv')
    p.add_argument('--topics', nargs='+', metavar='TOPIC',
                   help='default: joint_states voltage_applied voltage_cmd '
                        'load_position_setpoint /diagnostics')
    p = command('plot', 'plot a recorded run (MCAP or CSV) into a PNG')
    p.add_argument('run', metavar='RUN')
    p.add_argument('--out', required=True, metavar='PNG')
    p.add_argument('--title', default=None)
    p.add_argument('--torque-constant', type=float, default=None, metavar='NM_PER_A',
                   help='K_m to show current when the run does not say (default: from the run)')
    p = command('scope', 'serve a live page of the conveyor (http://127.0.0.1:8080/)')
    p.add_argument('--host', default='127.0.0.1',
                   help='address to listen on (default 127.0.0.1: this machine only)')
    p.add_argument('--port', type=int, default=8080)
    return parser


def _finite_number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CtlError(f'{what} {text!r} is not a number') from None
    if not math.isfinite(value):
        raise CtlError(f'{what} must be finite, not {text}')
    return value


def remove_ros_args(argv: list) -> list:
    """Without ``--ros-args ... [--]`` (what ``ros2 run ... --ros-args`` appends), as
    rclpy.utilities.remove_ros_args does; here so that a bad argument fails before rclpy loads."""
    out, inside = [], False
    for arg in argv:
        if arg == '--ros-args':
            inside = True
        elif inside and arg == '--':
            inside = False
        elif not inside:
            out.append(arg)
    return out


def main(argv=None) -> int:
    argv = remove_ros_args(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return _dispatch(args)
    except CtlError as error:
        print(f'error: {error}', file=sys.stderr)
        return error.status
    except KeyboardInterrupt:
        return 130
    except Exception as error:
        from .client import stopped_by_signal
        if stopped_by_signal(error):
            return 130
        raise


def _dispatch(args) -> int:
    if args.command == 'plot':  # no ROS needed
        return cmd_plot(args)
    if args.command == 'voltage':  # checked before anything is started
        args.volts = _finite_number(args.volts, 'voltage')
        if args.seconds is not None and not (args.seconds > 0 and math.isfinite(args.seconds)):
            raise CtlError(f'--for {args.seconds:g} must be a positive number of seconds')
    if args.command == 'setpoint':
        args.metres = _finite_number(args.metres, 'setpoint')
    if args.command == 'scope':
        from .scope import run_scope
        if not 0 <= args.port <= 65535:
            raise CtlError(f'--port {args.port} is not a TCP port')
        return run_scope(args.ns, args.host, args.port, args.node)
    if args.command == 'record':
        from .record import check_topics
        check_topics(args.topics)
        if not (args.duration > 0 and math.isfinite(args.duration)):
            raise CtlError(f'--duration {args.duration:g} must be a positive number of seconds')
        if not args.out.lower().endswith(('.mcap', '.csv')):
            raise CtlError(f'--out {args.out!r}: the file name must end in .mcap or .csv')
    from .client import Session
    session = Session(args.ns)
    try:
        session.find(args.timeout, args.node)
        return COMMANDS[args.command](session, args)
    finally:
        session.close()


# ---------------------------------------------------------------------- subcommands
def cmd_status(session, args) -> int:
    from . import status
    if args.once or args.json:
        return status.run_once(session, args.json, args.timeout)
    from .client import install_interrupt_handlers
    install_interrupt_handlers()
    return status.run_live(session)


def cmd_service(session, args) -> int:
    ok, message = session.call_service(args.command, args.timeout)
    if not ok:
        raise Refused(f'{args.command} refused by {session.target.fqn}: {message}')
    print(f'{args.command}: {message}')
    return 0


def _expected(volts: float, limit) -> float:
    if isinstance(limit, (int, float)) and abs(volts) > limit:
        return math.copysign(limit, volts)
    return volts


def _near(applied, volts: float) -> bool:
    return applied is not None and abs(applied - volts) <= 0.02 + 0.01 * abs(volts)


def cmd_voltage(session, args) -> int:
    from .client import ignore_interrupts, install_interrupt_handlers, stopped_by_signal
    from .status import StateWatcher
    volts, target = args.volts, session.target
    settings = session.get_parameters(target, ['voltage_limit', 'command_timeout'], args.timeout)
    limit, timeout = settings.get('voltage_limit'), settings.get('command_timeout')
    expected = _expected(volts, limit)
    if expected != volts:
        print(f'note: {volts:g} V is beyond voltage_limit; the node applies {expected:g} V',
              file=sys.stderr)
    if timeout == 0:
        print('warning: the node\'s command_timeout is 0 (watchdog off): were this tool '
              'killed, its voltage would stay applied', file=sys.stderr)
    resend = min(VOLTAGE_RESEND, timeout / 4) if timeout else VOLTAGE_RESEND
    publisher = session.publisher('voltage_cmd')
    if not session.wait_for_subscriber(publisher, args.timeout):
        raise CtlError(f'nobody subscribes {session.node.resolve_topic_name("voltage_cmd")}')
    watcher = StateWatcher(session)
    session.watch_diagnostics()
    from std_msgs.msg import Float64
    tty = sys.stdout.isatty()
    reached = False
    interrupted = False
    start = time.monotonic()
    install_interrupt_handlers()
    try:
        print(f'holding {volts:g} V on {publisher.topic_name}'
              + (f' for {args.seconds:g} s' if args.seconds else '') + ' (Ctrl-C: 0 V and exit)',
              flush=True)
        while args.seconds is None or time.monotonic() - start < args.seconds:
            publisher.publish(Float64(data=volts))
            session.spin(resend)
            watcher.poll()
            reached = reached or _near(watcher.applied, expected)
            if tty:
                shown = '--' if watcher.applied is None else f'{watcher.applied:+.3f} V'
                sys.stdout.write(f'\r{time.monotonic() - start:6.1f} s   applied {shown}\x1b[K')
                sys.stdout.flush()
    except Exception as error:  # a signal inside rclpy's C++ arrives as another exception
        if not stopped_by_signal(error):
            raise
        interrupted = True
    except KeyboardInterrupt:
        interrupted = True
    finally:
        ignore_interrupts()
        held = time.monotonic() - start
        for _ in range(3):  # best-effort subscription on the node: more than once
            publisher.publish(Float64(data=0.0))
            session.spin(0.01)
        publisher.wait_for_all_acked()
        if tty:
            sys.stdout.write('\n')
    # what the node applies now that the command is 0 V
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        watcher.poll()
        if _near(watcher.applied, 0.0):
            break
        session.spin(0.02)
    now = '--' if watcher.applied is None else f'{watcher.applied:+.3f} V'
    print(f'held {volts:g} V for {held:.1f} s' + (' (interrupted)' if interrupted else '')
          + f'; 0 V sent; voltage_applied now {now}')
    if not reached and (held >= 0.5 or not interrupted):  # not judged when stopped at once
        reason = ''
        try:  # why: the node's own word
            reason = f' (node: {session.wait_for_diagnostics(2.0).message})'
        except CtlError:
            pass
        raise Refused(f'voltage_applied never reached {expected:g} V while holding{reason}')
    return 0


def cmd_setpoint(session, args) -> int:
    from std_msgs.msg import Float64
    publisher = session.publisher('load_position_setpoint')
    topic = publisher.topic_name
    if not session.wait_for_subscriber(publisher, min(args.timeout, 5.0)):
        raise Refused(f'nobody subscribes {topic} (no controller running?)')
    # every subscriber the graph knows of matched too (discovery goes on after the first)
    deadline = time.monotonic() + 2.0
    while (publisher.get_subscription_count() < session.node.count_subscribers(topic)
           and time.monotonic() < deadline):
        session.spin(0.02)
    publisher.publish(Float64(data=args.metres))
    publisher.wait_for_all_acked()
    session.spin(0.1)
    print(f'setpoint {args.metres:g} m published on {topic} '
          f'({publisher.get_subscription_count()} subscriber(s))')
    return 0


def _parse_value(text: str, current):
    import yaml
    if isinstance(current, str):
        return text
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        raise CtlError(f'cannot read {text!r} as a value') from None
    if isinstance(current, bool) and not isinstance(value, bool):
        raise CtlError(f'{text!r} is not true or false')
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, (list, tuple)) or hasattr(current, 'tolist'):
        if not isinstance(value, list):
            raise CtlError(f'{text!r} is not a list (write it as [1.0, 2.0])')
        if all(isinstance(v, float) for v in list(current)) or not len(current):
            value = [float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                     for v in value]
    return value


def cmd_param(session, args) -> int:
    target = session.target
    if args.action == 'list':
        names = session.list_parameters(target, args.timeout)
        values = session.get_parameters(target, names, args.timeout)
        for name in names:
            print(f'{name} = {_show(values[name])}')
        return 0
    current = session.get_parameters(target, [args.name], args.timeout)[args.name]
    if current is None:
        raise Refused(f'{target.fqn} has no parameter {args.name!r}')
    if args.action == 'get':
        descriptor = session.describe_parameter(args.name, args.timeout)
        about = ''
        if descriptor is not None:
            parts = [p for p in (descriptor.description, descriptor.additional_constraints) if p]
            if descriptor.read_only:
                parts.append('read-only')
            about = f'   ({"; ".join(parts)})' if parts else ''
        print(f'{args.name} = {_show(current)}{about}')
        return 0
    value = _parse_value(args.value, current)
    ok, reason = session.set_parameter(args.name, value, args.timeout)
    if not ok:
        raise Refused(f'{args.name} not set: {reason or "refused by the node"}')
    print(f'{args.name} = {_show(value)} (was {_show(current)})')
    return 0


def _show(value) -> str:
    if value is None:
        return '(no value)'
    if hasattr(value, 'tolist'):
        value = value.tolist()
    if isinstance(value, str):
        return repr(value)
    return str(list(value)) if isinstance(value, tuple) else str(value)


def cmd_record(session, args) -> int:
    from .client import install_interrupt_handlers
    from .record import record
    install_interrupt_handlers()
    print(record(session, args.duration, args.out, args.topics, args.timeout))
    return 0


def cmd_plot(args) -> int:
    import os

    from ..plant import plotting
    from .runfile import load_run
    if not args.out.lower().endswith('.png'):
        raise CtlError(f'--out {args.out!r}: the figure is a PNG (name it *.png)')
    run = load_run(args.run, args.torque_constant)
    title = args.title or f'{os.path.basename(args.run)}: {run.describe()}'
    figure = plotting.recorded_run_figure(run.time, run.x_m, run.theta, run.voltage_applied,
                                          current=run.current, torque=run.torque,
                                          voltage_cmd=run.voltage_cmd, setpoint=run.setpoint,
                                          title=title)
    directory = os.path.dirname(os.path.abspath(args.out))
    os.makedirs(directory, exist_ok=True)
    try:
        plotting.save(figure, args.out)
    except OSError as error:
        raise CtlError(f'cannot write {args.out!r}: {error.strerror}') from None
    print(f'{args.out}: {run.describe()} from {args.run}')
    return 0


COMMANDS = {'status': cmd_status, 'voltage': cmd_voltage, 'setpoint': cmd_setpoint,
            'param': cmd_param, 'record': cmd_record,
            **{name: cmd_service for name in SERVICE_COMMANDS}}


if __name__ == '__main__':
    sys.exit(main())
