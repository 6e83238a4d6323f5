#!/usr/bin/env python3
"""CAN timing of the drive layer, for each protocol (cia402, vesc), on python-can's virtual bus.

    PYTHONPATH=. python benchmarks/can_timing.py [CPU_SECONDS]

Printed per protocol (no floors, no asserts; the figures are this machine's, which is shared):

1. Command-to-feedback round trip (median, p99) through `CanDriveBackend` and the drive emulator
   in this process (ROS-free layer, the same pairing as test/helpers/drive_rigs.py), the
   backend driven like the node at 1 kHz (write, update(1 ms), read every millisecond).
   Definition: t0 = `time.monotonic()` just before ``backend.write(v); backend.update(0.001)``
   (the command frame leaves the backend in update); t1 = the time the backend's receive thread
   accepts the FIRST feedback frame that the emulated drive sent AFTER its power stage applied v
   (cia402: TPDO1/TPDO2, the drive's TPDO after it applied the RPDO; vesc: STATUS/STATUS_4/5,
   the first of which is STATUS carrying the duty echo, checked). "Applied" is seen by wrapping
   the emulator's status senders: the first status send (a plant step's; cia402 sync mode: the
   TPDOs right after a SYNC, where the drive applies the command) whose applied voltage is v
   stamps the wall time, and a received frame counts only if its send timestamp (python-can
   virtual sets it in send) is not earlier. Round trip = t1 - t0; also split into send -> applied and
   applied -> received. Commands alternate 2 V / 3 V, each held a random 0-9 ms after its
   answer so the command falls at every phase of the drive's feedback timer (a command with no
   answer in 100 ms counts as lost). Includes the wait
   for the emulator's next 1 kHz plant step and for the next due feedback frame (TPDO event
   timer / VESC status period): a real drive has the same waits. The VESC runs at its default
   status periods (10 ms) and with STATUS every 1 ms (`VESC_VARIANTS`: STATUS_4 / STATUS_5 at
   their 10 ms defaults, or at 4 ms), the round trip defined the same way.
2. CPU of the ROS driver node at rate_hz 1000, from /proc/<pid>/stat (utime + stime) over wall
   time, CPU_SECONDS (default 10) s after the loop is running: test/scenarios/drive_rig.py (driver node +
   emulator in ONE process, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, private ROS_DOMAIN_ID) at
   the protocols' default feedback rates (and the VESC at the `VESC_VARIANTS` status periods,
   emulator and driver alike), minus an emulator-only process for the same time: the
   emulator stepped at 1 kHz, brought up by a backend that is then closed, fed the same command
   frame at 1 kHz (and the master heartbeat for cia402) by a bare python-can sender thread whose
   own CPU (/proc/self/task/<tid>/stat) is subtracted. driver ~= rig - emulator. The rig's node
   keeps its default 3-feedback-period stale limit, so a stall may latch a fault (counted in
   the notes); it still sends one command frame per period, so the CPU figure stands.
   Beside it, from the rig itself over the same seconds: the CPU of its threads by name
   (drive_rig.py's `threads`), the emulated drive's (`*emulator*`) and all the others (the
   node's: its loop, executor, bus receive thread, heartbeat, DDS threads), "driver threads".
   That one needs no second process, so the machine's noise between two runs does not enter
   it; what the emulator's threads cost the driver's in the shared GIL and caches does.
   ``CPU_ONLY=1`` runs this part only.
   In process (1., 3.) the backend's stale limit is widened to 50 feedback periods instead, so
   a stall never turns the drive off mid-measurement; the feedback rates stay the defaults.
3. Bus load at 1 kHz as % of a 1 Mbit/s bus. Configured: command frames per control cycle +
   feedback frames per cycle at the default config rates (Cia402Config: tpdo_period 5 ms for
   TPDO1 and TPDO2, drive and master heartbeats 50 ms; VescConfig: status_period,
   status4_period, status5_period for STATUS, STATUS_4, STATUS_5, 10 ms each by default, and
   the `VESC_VARIANTS`; the VESC sends no heartbeat) times bits per classical CAN frame
   with worst-case bit stuffing (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
   schedulability analysis: refuted, revisited and revised", Real-Time Systems 35, 2007, eq. 3;
   with the 3-bit interframe space):
       standard 11-bit id: 47 + 8n + floor((34 + 8n - 1) / 4) bits
       extended 29-bit id: 67 + 8n + floor((54 + 8n - 1) / 4) bits
   (n data bytes; 34 + 8n resp. 54 + 8n bits SOF..CRC are subject to stuffing).
   Measured: frames per second seen by a third, listening python-can virtual Bus on the channel
   while backend + emulator run a steady 1 kHz loop in this process for a few seconds, per id,
   with the load they make, beside the configured figures.
"""
from __future__ import annotations

import collections
import json
import os
import queue
import random
import subprocess
import sys
import tempfile
import threading
import time

import can
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
# ros_helpers (and drive_rigs, which drive_rig.py uses) live in test/helpers, outside the package
sys.path.insert(0, os.path.join(ROOT, 'test', 'helpers'))
sys.path.insert(0, os.path.join(ROOT, 'test', 'scenarios'))

from ros_helpers import new_domain_id, ros_env  # noqa: E402

from conveyor_ros.drive import vesc  # noqa: E402
from conveyor_ros.drive.backend import make_backend  # noqa: E402
from conveyor_ros.drive.bus import BusConfig  # noqa: E402
from conveyor_ros.drive.cia402 import Cia402Config  # noqa: E402
from conveyor_ros.drive.emulation import make_emulator, make_plant  # noqa: E402
from conveyor_ros.drive.vesc import Packet, VescConfig  # noqa: E402

PROTOCOLS = ('cia402', 'vesc')
#: VESC variants: status periods (s) per frame beside the defaults (all three every 10 ms):
#: STATUS at 1 kHz with STATUS_4 / STATUS_5 at their defaults, and with both at 250 Hz (the
#: VESC's CAN Status Rate 1 = 1000 Hz for STATUS, Rate 2 = 100 Hz resp. 250 Hz for 4 and 5)
VESC_VARIANTS = {
    '1ms': {'status_period': 0.001},
    '1ms+4ms': {'status_period': 0.001, 'status4_period': 0.004, 'status5_period': 0.004},
}
#: round trip and bus load: CiA 402 in sync mode (the default) beside event mode, and the VESC
#: at its defaults beside its 1 kHz status variants
VARIANTS = (('cia402', 'sync'), ('cia402', 'event'), ('vesc', None),
            *(('vesc', name) for name in VESC_VARIANTS))
RATE_HZ = 1000.0
PERIOD = 1.0 / RATE_HZ
BITRATE = 1_000_000
ROUND_TRIPS = 300
COUNT_SECONDS = 3.0
CPU_SECONDS = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
VOLTS = (2.0, 3.0)
VESC_BUS_VOLTAGE = 24.0  # the emulator's default input voltage


# frame sizes --------------------------------------------------------------------------------
def frame_bits(n: int, extended: bool) -> int:
    """Worst-case bits on the wire of a classical CAN data frame with n data bytes, bit
    stuffing and interframe space included (Davis et al. 2007)."""
    if extended:
        return 67 + 8 * n + (54 + 8 * n - 1) // 4
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def configured_frames(protocol: str, mode: str | None = None
                      ) -> list[tuple[str, int, bool, float, str]]:
    """(frame, data bytes, extended id, frames per second at 1 kHz, sender) at default rates."""
    if protocol == 'cia402' and mode == 'sync':
        c = Cia402Config()
        # RPDO1 = controlword (2) + voltage INTEGER16 (2); SYNC, no data; TPDO1 = position
        # INTEGER32 (4) + velocity INTEGER32 (4) every tpdo1_sync_every-th SYNC; TPDO2 =
        # statusword (2) + current INTEGER16 (2) every tpdo2_sync_every-th (cia402/master.py)
        return [('RPDO1 cmd 0x201', 4, False, RATE_HZ, 'driver'),
                ('SYNC 0x080', 0, False, RATE_HZ, 'driver'),
                ('master heartbeat 0x77F', 1, False, 1 / c.master_heartbeat_period, 'driver'),
                ('TPDO1 0x181', 8, False, RATE_HZ / c.tpdo1_sync_every, 'drive'),
                ('TPDO2 0x281', 4, False, RATE_HZ / c.tpdo2_sync_every, 'drive'),
                ('drive heartbeat 0x701', 1, False, 1 / c.drive_heartbeat_period, 'drive')]
    if protocol == 'cia402':
        c = Cia402Config()
        # RPDO1 = controlword (2) + voltage INTEGER16 (2); TPDO1 = statusword (2) + position
        # INTEGER32 (4); TPDO2 = velocity INTEGER32 (4) + current INTEGER16 (2) (cia402/master.py)
        return [('RPDO1 cmd 0x201', 4, False, RATE_HZ, 'driver'),
                ('master heartbeat 0x77F', 1, False, 1 / c.master_heartbeat_period, 'driver'),
                ('TPDO1 0x181', 6, False, 1 / c.tpdo_period, 'drive'),
                ('TPDO2 0x281', 6, False, 1 / c.tpdo_period, 'drive'),
                ('drive heartbeat 0x701', 1, False, 1 / c.drive_heartbeat_period, 'drive')]
    periods = VescConfig(**VESC_VARIANTS.get(mode, {})).status_periods()
    sizes = {Packet.STATUS: len(vesc.encode_status(0, 0, 0)),
             Packet.STATUS_4: len(vesc.encode_status_4(0, 0, 0, 0)),
             Packet.STATUS_5: len(vesc.encode_status_5(0, 0))}
    return [('SET_DUTY', len(vesc.encode_duty(0.0)), True, RATE_HZ, 'driver')] + [
        (Packet(packet).name, sizes[packet], True, 1 / period, 'drive')
        for packet, period in periods.items()]


def frame_name(protocol: str, msg: can.Message) -> str:
    cid = msg.arbitration_id
    if protocol == 'vesc' and msg.is_extended_id:
        try:
            return Packet(cid >> 8).name
        except ValueError:
            return f'packet {cid >> 8}'
    names = {0x080: 'SYNC 0x080', 0x201: 'RPDO1 cmd 0x201', 0x77F: 'master heartbeat 0x77F',
             0x181: 'TPDO1 0x181',
             0x281: 'TPDO2 0x281', 0x701: 'drive heartbeat 0x701'}
    return names.get(cid, f'0x{cid:X}')


def load_percent(fps: float, n: int, extended: bool) -> float:
    return 100.0 * fps * frame_bits(n, extended) / BITRATE


# in-process rig ------------------------------------------------------------------------------
def drive_config(protocol: str, mode: str | None = None):
    """Default feedback rates; only the supervision timeouts get room for this shared
    machine's stalls (as test/helpers/drive_rigs.py does), so a stall does not fault: a
    stall longer than 3 feedback periods (15 ms / 30 ms) would latch a stale-feedback fault
    (0 V, release) and end the measurement, so 50 periods here."""
    if protocol == 'cia402':
        return Cia402Config(drive_heartbeat_timeout=0.6, master_heartbeat_timeout=0.6,
                            command_timeout=0.8, connect_timeout=3.0, stale_periods=50.0,
                            sync_timeout=0.6, feedback_mode=mode or 'sync')
    return VescConfig(connect_timeout=3.0, stale_periods=50.0, **VESC_VARIANTS.get(mode, {}))


class Loop:
    """Backend + emulator in this process with the hooks the round trip needs."""

    def __init__(self, protocol: str, mode: str | None = None):
        self.protocol = protocol
        self.channel = f'can-timing-{protocol}-{mode}-{os.getpid()}'
        bus_config = BusConfig(interface='virtual', channel=self.channel)
        config = drive_config(protocol, mode)
        self.emulator = make_emulator(protocol, make_plant(), bus_config, config)
        self.backend = make_backend(protocol, bus_config, config)
        self.recoveries = 0
        self.feedback_ids = ({0x181, 0x281} if protocol == 'cia402' else
                             {vesc.can_id(p, config.controller_id)
                              for p in (Packet.STATUS, Packet.STATUS_4, Packet.STATUS_5)})
        self.status_id = None if protocol == 'cia402' else vesc.can_id(Packet.STATUS,
                                                                       config.controller_id)
        self.lock = threading.Lock()
        self.target = None  # volts the pending command should produce
        self.applied_wall = self.applied_mono = None
        self.answer = None  # (receive monotonic, echo ok)
        # emulator side: stamp the first status send after the power stage applied the target
        # (cia402 sync mode: the TPDOs sent right after each SYNC, `_send_sync_status`)
        for sender in ('_send_status', '_send_sync_status'):
            if hasattr(self.emulator, sender):
                setattr(self.emulator, sender, self._stamped(getattr(self.emulator, sender)))
        # master side: the first feedback frame sent after that stamp
        handle = self.backend.protocol.handle

        def observed(msg):
            accepted = handle(msg)
            now = time.monotonic()
            # under the lock: the measuring thread starts the next command under it (frames
            # come every millisecond at 1 kHz status: no answer may pair with the wrong one)
            with self.lock:
                if accepted and self.answer is None and self.target is not None \
                        and self.applied_wall is not None \
                        and msg.arbitration_id in self.feedback_ids \
                        and msg.timestamp >= self.applied_wall:
                    echo = True
                    if msg.arbitration_id == self.status_id:
                        echo = abs(vesc.decode_status(bytes(msg.data))[2] * VESC_BUS_VOLTAGE
                                   - self.target) < 0.05
                    elif self.status_id is not None:
                        echo = False  # a VESC frame other than STATUS came first
                    self.answer = (now, echo, self.applied_mono)
            return accepted
        self.backend.protocol.handle = observed  # DriveBus takes it in configure()

    def _stamped(self, send_status):
        def stamped(*args):
            with self.lock:  # the measuring thread starts the next command under it
                target = self.target
                if target is not None and self.applied_wall is None \
                        and abs(self.emulator.applied_voltage - target) < 0.01:
                    self.applied_mono, self.applied_wall = time.monotonic(), time.time()
            send_status(*args)
        return stamped

    def __enter__(self):
        self.emulator.open()
        self.emulator.start(RATE_HZ)
        self.backend.configure()
        self.backend.activate()
        return self

    def __exit__(self, *exc):
        try:
            self.backend.cleanup()
        finally:
            self.emulator.close()

    def cycle(self, volts: float) -> None:
        self.backend.write(volts)
        self.backend.update(PERIOD)
        self.backend.read()

    def run_cycles(self, volts: float, until, deadline: list) -> int:
        """1 kHz cycles at ``volts`` until ``until()``; ``deadline`` is the next cycle time."""
        n = 0
        while not until():
            now = time.monotonic()
            if now < deadline[0]:
                time.sleep(deadline[0] - now)
            deadline[0] = max(deadline[0] + PERIOD, time.monotonic() - 0.01)
            self.cycle(volts)
            n += 1
        return n

    def round_trips(self, count: int) -> dict:
        deadline = [time.monotonic()]
        self.run_cycles(0.0, lambda: False if self.backend.protocol.feedback() is None else True,
                        deadline)
        total, applied, received, echoes, lost = [], [], [], 0, 0
        rng = random.Random(1)
        for i in range(count):
            volts = VOLTS[i % 2]
            if self.backend.status().fault:  # should not happen; never measure a 0 V drive
                self.recoveries += self.backend.recover()[0]
            with self.lock:
                self.answer, self.applied_wall, self.applied_mono = None, None, None
                self.target = volts
            now = time.monotonic()
            if now < deadline[0]:
                time.sleep(deadline[0] - now)
            deadline[0] = time.monotonic() + PERIOD
            t0 = time.monotonic()
            self.cycle(volts)  # write(v); update(period): the frame is sent; read()
            give_up = t0 + 0.1
            self.run_cycles(volts, lambda give_up=give_up: self.answer is not None
                            or time.monotonic() > give_up, deadline)
            if self.answer is None:
                lost += 1
            else:
                t1, echo, applied_mono = self.answer
                total.append(t1 - t0)
                applied.append(applied_mono - t0)
                received.append(t1 - applied_mono)
                echoes += echo
            with self.lock:
                self.target = None
            hold_until = time.monotonic() + rng.randrange(10) * PERIOD
            self.run_cycles(volts, lambda hold_until=hold_until: time.monotonic() >= hold_until,
                            deadline)
        return dict(total=np.array(total), applied=np.array(applied),
                    received=np.array(received), echoes=echoes, lost=lost,
                    recoveries=self.recoveries)

    def count_frames(self, seconds: float) -> tuple[dict, float]:
        """Steady 1 kHz loop with a listening bus on the channel: frames per second per kind."""
        listener = can.Bus(interface='virtual', channel=self.channel)
        counts: dict = collections.Counter()
        sizes: dict = {}
        stop = threading.Event()

        def listen():
            while not stop.is_set():
                msg = listener.recv(0.05)
                if msg is not None and not msg.is_error_frame:
                    name = frame_name(self.protocol, msg)
                    counts[name] += 1
                    sizes[name] = (len(msg.data), msg.is_extended_id)
        thread = threading.Thread(target=listen, daemon=True)
        thread.start()
        time.sleep(0.1)
        counts.clear()
        start = time.monotonic()
        end = start + seconds
        deadline = [start]
        cycles = self.run_cycles(1.0, lambda: time.monotonic() >= end, deadline)
        wall = time.monotonic() - start
        snapshot = dict(counts)
        stop.set()
        thread.join(2)
        listener.shutdown()
        return {name: (n / wall, *sizes[name]) for name, n in snapshot.items()}, cycles / wall


# CPU ------------------------------------------------------------------------------------------
def cpu_seconds(pid: int, tid: int | None = None) -> float:
    path = f'/proc/{pid}/stat' if tid is None else f'/proc/{pid}/task/{tid}/stat'
    fields = open(path).read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


EMULATOR_ONLY = r'''
import json, os, sys, threading, time
import can
from conveyor_ros.drive.backend import make_backend
from conveyor_ros.drive.bus import BusConfig
from conveyor_ros.drive.emulation import make_emulator, make_plant

protocol, channel, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
drive = json.loads(sys.argv[4])  # drive settings beside the defaults (VESC status periods)
period = 1e-3

def cpu(path):
    f = open(path).read().rsplit(')', 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf('SC_CLK_TCK')

bus_config = BusConfig(interface='virtual', channel=channel)
# default config, as drive_rig.py, but for the status periods of a VESC variant
emulator = make_emulator(protocol, make_plant(), bus_config,
                         make_backend(protocol, bus_config, drive).protocol.config)
emulator.open()
emulator.start(1000.0)
# a backend brings the drive up (PDOs mapped, operational, enabled), then goes away
backend = make_backend(protocol, bus_config, {'connect_timeout': 5.0, **drive})
backend.configure()
backend.activate()
sent = []
raw_send = backend.bus.send
backend.bus.send = lambda msg, *a, **k: (sent.append(msg), raw_send(msg, *a, **k))[1]
backend.write(1.0)
before = len(sent)
backend.update(period)
commands = sent[before:]  # the command frame (cia402 sync mode: RPDO1, then SYNC)
if protocol == 'cia402':
    backend.protocol.stop_master_heartbeat()
backend.bus.close()
heartbeat = can.Message(arbitration_id=0x77F, is_extended_id=False, data=b'\x05')
feeder_bus = can.Bus(interface='virtual', channel=channel)
tid, stop = [], threading.Event()

def feed():  # what the driver puts on the bus: one command frame per period (+ heartbeat)
    tid.append(threading.get_native_id())
    next_time, n = time.monotonic(), 0
    while not stop.is_set():
        for command in commands:
            feeder_bus.send(command)
        if protocol == 'cia402' and n % 50 == 0:
            feeder_bus.send(heartbeat)
        n += 1
        next_time += period
        delay = next_time - time.monotonic()
        if delay < -0.01:
            next_time = time.monotonic()
        stop.wait(max(0.0, delay))

thread = threading.Thread(target=feed, daemon=True)
thread.start()
time.sleep(1.0)
task = f'/proc/self/task/{tid[0]}/stat'
c0, f0, w0 = cpu('/proc/self/stat'), cpu(task), time.monotonic()
time.sleep(seconds)
c1, f1, w1 = cpu('/proc/self/stat'), cpu(task), time.monotonic()
print(f'RESULT {c1 - c0} {f1 - f0} {w1 - w0} {emulator.steps} {emulator.commands_received}',
      flush=True)
stop.set()
thread.join(2)
emulator.close()
feeder_bus.shutdown()
'''


#: drive_rig.py with the emulated VESC's status periods set (argv[1], JSON) before the node starts
RIG_WITH_PERIODS = r'''
import json, os, sys
sys.path[:0] = [os.getcwd(), os.path.join('test', 'scenarios'), os.path.join('test', 'helpers')]
import drive_rig
from conveyor_ros.drive.vesc import VescConfig
periods = VescConfig(**json.loads(sys.argv[1])).status_periods()
drive_rig.main(['drive_rig.py', *sys.argv[2:]],
               on_emulator=lambda emulator: setattr(emulator, 'status_periods', periods))
'''


def rig_cpu(protocol: str, seconds: float, mode: str | None = None) -> dict:
    """drive_rig.py (driver node + emulator) at 1 kHz, default feedback rates (or a VESC
    variant's status periods, on both sides)."""
    channel = f'can-timing-rig-{protocol}-{os.getpid()}'
    if protocol == 'cia402':
        c = Cia402Config()
        rates = ['-p', f'drive.tpdo_period:={c.tpdo_period}']
        script = [os.path.join(ROOT, 'test', 'scenarios', 'drive_rig.py')]
    else:  # drive_rig.py sets 0.2 s for the driver: every period back to the emulator's
        c = VescConfig(**VESC_VARIANTS.get(mode, {}))
        rates = [arg for name in ('status_period', 'status4_period', 'status5_period')
                 for arg in ('-p', f'drive.{name}:={getattr(c, name)}')]
        script = ['-c', RIG_WITH_PERIODS, json.dumps(VESC_VARIANTS.get(mode, {}))]
    args = [sys.executable, *script, protocol, channel, '-p', f'rate_hz:={RATE_HZ}'] + rates
    process = subprocess.Popen(args, env=ros_env(new_domain_id()), cwd=ROOT,
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    running = threading.Event()
    threads: queue.Queue = queue.Queue()

    def read():
        for line in process.stdout:
            lines.append(line)
            if 'control loop running' in line:
                running.set()
            if line.startswith('THREAD_CPU '):
                threads.put(json.loads(line.split(' ', 1)[1]))
    reader = threading.Thread(target=read, daemon=True)
    reader.start()

    def thread_cpu() -> dict[str, float]:  # the rig's threads, by name: CPU s so far
        process.stdin.write('threads\n')
        process.stdin.flush()
        return threads.get(timeout=10)
    try:
        if not running.wait(60):
            raise RuntimeError('drive_rig.py did not start its control loop:\n' + ''.join(lines))
        time.sleep(1.0)
        t0 = thread_cpu()
        c0, w0 = cpu_seconds(process.pid), time.monotonic()
        time.sleep(seconds)
        c1, w1 = cpu_seconds(process.pid), time.monotonic()
        t1 = thread_cpu()
    finally:
        process.send_signal(2)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)
        reader.join(2)
    faults = sum('fault:' in line for line in lines)
    used = {name: t1.get(name, 0.0) - t0.get(name, 0.0) for name in t1}
    emulator = sum(v for name, v in used.items() if 'emulator' in name)
    return dict(cpu=(c1 - c0) / (w1 - w0), faults=faults,
                driver_threads=(sum(used.values()) - emulator) / (w1 - w0),
                emulator_threads=emulator / (w1 - w0))


def emulator_cpu(protocol: str, seconds: float, mode: str | None = None) -> dict:
    channel = f'can-timing-emu-{protocol}-{os.getpid()}'
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    with tempfile.NamedTemporaryFile('w', suffix='.py', delete=False) as script:
        script.write(EMULATOR_ONLY)
    try:
        drive = json.dumps(VESC_VARIANTS.get(mode, {}) if protocol == 'vesc' else {})
        out = subprocess.run([sys.executable, script.name, protocol, channel, str(seconds), drive],
                             env=env, cwd=ROOT, capture_output=True, text=True,
                             timeout=seconds + 60)
    finally:
        os.unlink(script.name)
    result = [line for line in out.stdout.splitlines() if line.startswith('RESULT')]
    if not result:
        raise RuntimeError(f'emulator-only run failed:\n{out.stdout}\n{out.stderr}')
    process, feeder, wall, steps, commands = map(float, result[0].split()[1:])
    return dict(cpu=(process - feeder) / wall, feeder=feeder / wall, process=process / wall)


# report ---------------------------------------------------------------------------------------
def ms(values, q) -> str:
    return f'{np.percentile(values, q) * 1e3:7.3f}' if len(values) else '    n/a'


def main() -> int:
    results, cpus = {}, {}
    for protocol, mode in VARIANTS if os.environ.get('CPU_ONLY') != '1' else ():
        label = protocol if mode is None else f'{protocol} {mode}'
        print(f'[{label}] round trip and frame count in process ...', flush=True)
        with Loop(protocol, mode) as loop:
            trips = loop.round_trips(ROUND_TRIPS)
            frames, cycle_rate = loop.count_frames(COUNT_SECONDS)
        results[label] = protocol, mode, trips, frames, cycle_rate
    # the driver node at its defaults (cia402: sync mode), and the VESC at 1 kHz status
    for protocol, mode in (*((protocol, None) for protocol in PROTOCOLS),
                           *(('vesc', name) for name in VESC_VARIANTS)):
        label = protocol if mode is None else f'{protocol} {mode}'
        print(f'[{label}] driver node rig CPU for {CPU_SECONDS:g} s ...', flush=True)
        rig = rig_cpu(protocol, CPU_SECONDS, mode)
        print(f'[{label}] emulator-only CPU for {CPU_SECONDS:g} s ...', flush=True)
        emu = emulator_cpu(protocol, CPU_SECONDS, mode)
        cpus[label] = rig, emu

    print()
    print('1. Command-to-feedback round trip (backend update -> first feedback frame the drive '
          'sent after applying the command), backend at 1 kHz')
    print(f'{"protocol":12} {"n":>4} {"lost":>4} | {"round trip ms":^17} | '
          f'{"send->applied ms":^17} | {"applied->rx ms":^17} | echo')
    print(f'{"":12} {"":>4} {"":>4} | {"median":>8} {"p99":>8} | {"median":>8} {"p99":>8} | '
          f'{"median":>8} {"p99":>8} |')
    for label, (protocol, _mode, trips, *_rest) in results.items():
        echo = (f'{trips["echoes"]}/{len(trips["total"])} STATUS duty echo' if protocol == 'vesc'
                else 'TPDO (no voltage echo)')
        print(f'{label:12} {len(trips["total"]):4d} {trips["lost"]:4d} | '
              f'{ms(trips["total"], 50)} {ms(trips["total"], 99)} | '
              f'{ms(trips["applied"], 50)} {ms(trips["applied"], 99)} | '
              f'{ms(trips["received"], 50)} {ms(trips["received"], 99)} | {echo}'
              + (f'; {trips["recoveries"]} fault recoveries' if trips['recoveries'] else ''))

    print()
    print(f'2. CPU at rate_hz {RATE_HZ:g}, {CPU_SECONDS:g} s (utime+stime / wall, 1.0 = one core)')
    print(f'{"protocol":12} {"rig (node+emu)":>15} {"emulator only":>14} {"driver ~":>9} '
          f'{"driver threads":>15} {"emulator threads":>17}  notes')
    for label, (rig, emu) in cpus.items():
        print(f'{label:12} {rig["cpu"] * 100:14.1f}% {emu["cpu"] * 100:13.1f}% '
              f'{(rig["cpu"] - emu["cpu"]) * 100:8.1f}% '
              f'{rig["driver_threads"] * 100:14.1f}% {rig["emulator_threads"] * 100:16.1f}%  '
              f'emulator-only excludes its 1 kHz feeder thread ({emu["feeder"] * 100:.1f}%); '
              f'rig logged {rig["faults"]} fault(s)')

    print()
    print('3. Bus load at 1 kHz, % of 1 Mbit/s, worst-case stuffed classical frames '
          '(std: 47+8n+floor((34+8n-1)/4), ext: 67+8n+floor((54+8n-1)/4) bits)')
    for label, (protocol, mode, _trips, frames, cycle_rate) in results.items():
        print(f'{label}  (measured over {COUNT_SECONDS:g} s; backend loop achieved '
              f'{cycle_rate:.0f} cycles/s)')
        print(f'  {"frame":24} {"from":6} {"n":>2} {"id":>3} {"bits":>4} | '
              f'{"cfg /s":>7} {"/cycle":>6} {"load %":>7} | {"meas /s":>7} {"/cycle":>6} '
              f'{"load %":>7}')
        cfg_total = meas_total = cfg_fpc = meas_fpc = 0.0
        seen = set()
        for name, n, extended, fps, sender in configured_frames(protocol, mode):
            seen.add(name)
            meas = frames.get(name, (0.0, n, extended))[0]
            cfg_load, meas_load = load_percent(fps, n, extended), load_percent(meas, n, extended)
            cfg_total += cfg_load
            meas_total += meas_load
            cfg_fpc += fps / RATE_HZ
            meas_fpc += meas / RATE_HZ
            print(f'  {name:24} {sender:6} {n:2d} {"ext" if extended else "std":>3} '
                  f'{frame_bits(n, extended):4d} | {fps:7.1f} {fps / RATE_HZ:6.3f} '
                  f'{cfg_load:7.2f} | {meas:7.1f} {meas / RATE_HZ:6.3f} {meas_load:7.2f}')
        for name, (meas, n, extended) in sorted(frames.items()):
            if name not in seen:
                meas_load = load_percent(meas, n, extended)
                meas_total += meas_load
                meas_fpc += meas / RATE_HZ
                print(f'  {name:24} {"?":6} {n:2d} {"ext" if extended else "std":>3} '
                      f'{frame_bits(n, extended):4d} | {"-":>7} {"-":>6} {"-":>7} | '
                      f'{meas:7.1f} {meas / RATE_HZ:6.3f} {meas_load:7.2f}')
        print(f'  {"total":24} {"":6} {"":2} {"":3} {"":4} | {"":7} {cfg_fpc:6.3f} '
              f'{cfg_total:7.2f} | {"":7} {meas_fpc:6.3f} {meas_total:7.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
