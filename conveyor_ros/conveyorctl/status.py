"""``conveyorctl status``: what the conveyor node is doing, as one snapshot or a live view.

The state comes from ``joint_states``/``voltage_applied``/``voltage_cmd`` (the newest message
only: depth 1, taken a few times a second, so this costs next to nothing at 1 kHz), health and
timing from the node's ``/diagnostics`` status (every ``diagnostics_period``). The node's state
rate is measured from the DDS publication sequence numbers, so it is what the node sent, not
what reached this reader.
"""
from __future__ import annotations

import json
import math
import sys
import time

from .client import HEALTH, Session, diagnostic_values, number, stopped_by_signal
from .samples import stamp_ns

REFRESH = 0.25  # s between redraws of the live view
STATE_TOPICS = ('joint_states', 'voltage_applied', 'voltage_cmd')
COLOURS = {'OK': '\x1b[32m', 'WARN': '\x1b[33m', 'ERROR': '\x1b[31m', 'STALE': '\x1b[90m'}


class StateWatcher:
    """The newest state, applied and commanded voltage, and the node's publish rate."""

    def __init__(self, session: Session, motor_joint: str = 'motor', load_joint: str = 'load'):
        self.tap = session.tap(STATE_TOPICS, depth=1)
        self.joints = (motor_joint, load_joint)
        self.state = None  # JointState
        self.state_at = -math.inf  # monotonic s
        self.applied = None
        self.command = None
        self.command_at = -math.inf
        self.rate = None  # Hz
        self._last = None  # (monotonic s, sequence)

    def poll(self) -> None:
        now = time.monotonic()
        taken = self.tap.take('joint_states')
        if taken:
            self.state, info = taken[-1]
            self.state_at = now
            sequence = info.get('publication_sequence_number')
            if sequence and self._last is not None and now - self._last[0] > 0.2:
                self.rate = (sequence - self._last[1]) / (now - self._last[0])
            if sequence and (self._last is None or now - self._last[0] > 0.2):
                self._last = (now, sequence)
        elif now - self.state_at > 1.0:
            self.rate = 0.0 if self.state is not None else None
        taken = self.tap.take('voltage_applied')
        if taken:
            self.applied = taken[-1][0].data
        taken = self.tap.take('voltage_cmd')
        if taken:
            self.command, self.command_at = taken[-1][0].data, now

    def joint(self, which: int):
        """(position, velocity, effort) of the motor (0) or load (1) joint, or Nones."""
        if self.state is None:
            return None, None, None
        names = list(self.state.name)
        name = self.joints[which]
        i = names.index(name) if name in names else which
        pick = (lambda seq: float(seq[i]) if len(seq) > i else None)
        return pick(self.state.position), pick(self.state.velocity), pick(self.state.effort)


def _finite(value):
    return value if isinstance(value, float) and math.isfinite(value) else None


def snapshot(session: Session, watcher: StateWatcher, torque_constant: float | None) -> dict:
    target = session.target
    status = session.diagnostics
    values = diagnostic_values(status) if status is not None else {}
    level = (status.level[0] if isinstance(status.level, bytes) else status.level) \
        if status is not None else None
    theta, omega, torque = watcher.joint(0)
    x_m, v_m, _ = watcher.joint(1)
    fresh_state = time.monotonic() - watcher.state_at < 1.0
    current = (torque / torque_constant if torque is not None and torque_constant
               and math.isfinite(torque) else None)
    commanded = watcher.command if time.monotonic() - watcher.command_at < 1.0 else None
    if commanded is None and 'requested_voltage' in values:
        commanded = number(values['requested_voltage'])
    lateness = number(values.get('lateness_p99'))
    snap = {
        'node': target.fqn,
        'kind': target.kind,
        'backend': values.get('backend', target.kind),
        'model': values.get('model'),
        'protocol': values.get('protocol'),
        'interface': values.get('interface'),
        'channel': values.get('channel'),
        'health': HEALTH.get(level, 'NONE') if level is not None else 'NONE',
        'level': level,
        'message': status.message if status is not None else 'no diagnostics yet',
        'fault': fault_text(values, status.message if status is not None else '', level),
        'watchdog': values.get('watchdog'),
        'travel_limit': values.get('travel_limit'),  # off, ok or tripped
        'travel_limits': values.get('travel_limits'),  # e.g. (-inf, 0.5] m
        'travel_limit_faults': _int(values.get('travel_limit_faults')),
        'paused': values.get('paused') == 'True',
        'motor_angle': theta,
        'motor_velocity': omega,
        'motor_current': current,
        'motor_torque': _finite(torque),
        'load_position': x_m,
        'load_velocity': v_m,
        'voltage_commanded': _finite(commanded),
        # a torque command (joint_commands, N m): the node's latest, from its diagnostics
        'effort_commanded': (_finite(number(values.get('requested_effort')))
                             if values.get('command_kind') == 'torque' else None),
        'voltage_applied': (watcher.applied if watcher.applied is not None and fresh_state
                            else _finite(number(values.get('applied_voltage')))),
        'lateness_p99': _finite(lateness),
        'overruns': _int(values.get('overruns')),
        'skipped_periods': _int(values.get('skipped_periods')),
        'command_age': _finite(number(values.get('command_age'))),
        'cycles': _int(values.get('cycles')),
        'state_rate_hz': watcher.rate,
        'state_stamp_ns': stamp_ns(watcher.state) if watcher.state is not None else None,
        'state_fresh': fresh_state,
        'torque_constant': torque_constant,
        'diagnostics': values,
    }
    return snap


def fault_text(values: dict, message: str, level) -> str:
    """The fault of a node's diagnostics ``values``: the interface's travel-limit fault first
    (a drive's own fault_reasons do not hold it), then the drive's reasons; an ERROR status
    (``level`` 2) with neither, its ``message``; '' when there is none."""
    return ('; '.join(filter(None, (values.get('travel_limit_fault'),
                                    values.get('fault_reasons'))))
            or (message if level == 2 else ''))


def _int(text):
    try:
        return int(text)
    except (TypeError, ValueError):
        return None


def _f(value, digits=4, unit=''):
    if value is None:
        return '--'
    return f'{value:+.{digits}f}{" " + unit if unit else ""}'


def render(snap: dict, colour: bool = False) -> list[str]:
    """The snapshot as lines of at most ~90 characters."""
    what = snap['model'] and f'{snap["model"]} model' or snap['protocol'] and \
        f'{snap["protocol"]} on {snap["interface"]} {snap["channel"]}' or snap['backend']
    health = snap['health']
    shown = f'{COLOURS.get(health, "")}{health}\x1b[0m' if colour else health
    lateness = snap['lateness_p99']
    rate = snap['state_rate_hz']
    current = (f'current {_f(snap["motor_current"], 3, "A")}' if snap['torque_constant']
               else 'current -- (no K_m)')
    age = snap['command_age']
    effort = snap.get('effort_commanded')
    commanded = (f'{_f(effort, 3, "N m")} effort (joint_commands)' if effort is not None
                 else _f(snap['voltage_commanded'], 3, 'V'))
    lines = [
        f'node      {snap["node"]}  ({snap["kind"]}: {what})',
        f'health    {shown}  {snap["message"]}',
        f'watchdog  {snap["watchdog"] or "--"}   paused {"yes" if snap["paused"] else "no"}'
        + (f'   fault: {snap["fault"]}' if snap['fault'] else ''),
        f'motor     theta {_f(snap["motor_angle"], 4, "rad")}   omega '
        f'{_f(snap["motor_velocity"], 3, "rad/s")}   {current}   torque '
        f'{_f(snap["motor_torque"], 3, "N m")}',
        f'load      x_m {_f(snap["load_position"], 4, "m")}   v_m '
        f'{_f(snap["load_velocity"], 4, "m/s")}' + _travel(snap),
        f'voltage   commanded {commanded}   applied {_f(snap["voltage_applied"], 3, "V")}',
        f'timing    lateness p99 {"--" if lateness is None else f"{lateness * 1e3:.3f} ms"}   '
        f'overruns {_dash(snap["overruns"])}   skipped periods {_dash(snap["skipped_periods"])}'
        f'   command age {"never" if age is None else f"{age:.3f} s"}',
        f'states    {"--" if rate is None else f"{rate:.0f} Hz"} published'
        + ('' if snap['state_fresh'] else '   (no state in the last second)')
        + f'   cycles {_dash(snap["cycles"])}',
    ]
    return lines


def _travel(snap: dict) -> str:
    """The travel limits on the load line, unless they are off (or unknown)."""
    state = snap.get('travel_limit')
    if state in (None, 'off'):
        return ''
    faults = snap.get('travel_limit_faults')
    return (f'   limits {snap.get("travel_limits")} {"TRIPPED" if state == "tripped" else state}'
            + (f' ({faults} faults)' if faults else ''))


def _dash(value):
    return '--' if value is None else str(value)


def run_once(session: Session, as_json: bool, timeout: float, out=sys.stdout) -> int:
    watcher = StateWatcher(session)
    torque_constant = session.torque_constant()
    session.wait_for_diagnostics(timeout)
    deadline = time.monotonic() + 1.5  # a paused node publishes no state: do not wait long
    while True:
        watcher.poll()
        if watcher.state is not None and watcher.applied is not None and watcher.rate is not None:
            break
        if time.monotonic() > deadline:
            break
        session.spin(0.05)
    snap = snapshot(session, watcher, torque_constant)
    if as_json:
        out.write(json.dumps(snap, indent=1, sort_keys=True) + '\n')
    else:
        out.write('\n'.join(render(snap)) + '\n')
    return 0


def run_live(session: Session, out=sys.stdout) -> int:
    """Redraw in place until Ctrl-C (on a terminal; elsewhere one block per refresh)."""
    watcher = StateWatcher(session)
    torque_constant = session.torque_constant()
    session.watch_diagnostics()
    tty = out.isatty()
    if tty:
        out.write('\x1b[2J\x1b[?25l')  # clear, hide the cursor
    try:
        while True:
            watcher.poll()
            lines = render(snapshot(session, watcher, torque_constant), colour=tty)
            lines.append(time.strftime('%H:%M:%S') + '   Ctrl-C quits')
            if tty:
                out.write('\x1b[H' + ''.join(f'{line}\x1b[K\n' for line in lines) + '\x1b[J')
            else:
                out.write('\n'.join(lines) + '\n\n')
            out.flush()
            session.spin(REFRESH)
    except Exception as error:  # a signal inside rclpy's C++ arrives as another exception
        if not stopped_by_signal(error):
            raise
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if tty:
            out.write('\x1b[?25h')
            out.flush()
