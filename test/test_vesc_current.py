"""The VESC in current mode (``drive.command_mode: current``): the master commands a torque as
SET_CURRENT (torque / torque_constant, within max_current) and the emulated VESC holds that
current with its own current loop. Master and emulated VESC on a private virtual bus, the real
plant behind it. Where timing matters the emulator is stepped by hand, so the checks read the
emulator's and the plant's own records, never the machine's speed."""
import math

import can
import pytest
from drive_rigs import make_rig, vesc_test_config, wait_until

from conveyor_ros.backend import BackendError
from conveyor_ros.config import ParameterError
from conveyor_ros.drive.vesc import (
    Packet,
    VescConfig,
    VescProtocol,
    can_id,
    decode_int32_command,
    decode_status,
)

pytestmark = pytest.mark.timeout(120)

STEP = 0.001  # s, one plant step (the emulator's step by hand)
COMMAND_PERIOD = 0.01  # s of plant time between two torque commands: a 100 Hz control loop


def current_config(**changes) -> VescConfig:
    return vesc_test_config(command_mode='current', **changes)


@pytest.fixture
def rig(request):
    changes = getattr(request, 'param', {})  # drive settings of an indirect parametrize
    # a generous app timeout: a stalled test process must not release the motor mid-check
    rig = make_rig('vesc', current_config(**changes), name=request.node.name,
                   command_timeout=5.0)
    listener = can.Bus(interface='virtual', channel=rig.emulator.bus.config.channel)
    rig.listener = listener
    yield rig
    listener.shutdown()
    rig.close()


def frames(listener, packet: Packet) -> list[bytes]:
    """Payloads of every ``packet`` frame the bus carried since the last call, in order."""
    out = []
    while (msg := listener.recv(0.05)) is not None:
        if msg.arbitration_id == can_id(packet, 1):
            out.append(bytes(msg.data))
    return out


def command_and_step(rig, torque: float, seconds: float) -> list[float]:
    """Command ``torque`` once per COMMAND_PERIOD of plant time for ``seconds`` of it (the
    emulator stepped by hand, each command received before the steps it governs): what
    command_torque returned each time."""
    protocol, emulator = rig.backend.protocol, rig.emulator
    returned = []
    for _ in range(round(seconds / COMMAND_PERIOD)):
        received = emulator.commands_received
        returned.append(protocol.command_torque(torque))
        wait_until(lambda received=received: emulator.commands_received > received)
        for _ in range(round(COMMAND_PERIOD / STEP)):
            emulator.step(STEP)
    return returned


@pytest.mark.parametrize('sign', [1.0, -1.0], ids=['positive', 'negative'])
def test_torque_is_set_current_and_the_motor_follows(rig, sign):
    """command_torque(+-0.2 N m) with torque_constant 2: every frame is SET_CURRENT +-0.1 A,
    the emulated VESC's current loop holds the plant's current there (the plant's and the
    STATUS frames' account, within 25 % after 0.5 s) and the motor turns with the sign."""
    protocol, emulator, plant = rig.backend.protocol, rig.emulator, rig.plant
    assert protocol.command_interface == 'torque'
    protocol.enable()
    # enabling sends the mode's zero: SET_CURRENT 0, which leaves the motor released
    wait_until(lambda: emulator.last_command_packet == Packet.SET_CURRENT)
    assert emulator.mode == 'released' and emulator.last_command_current == 0.0
    emulator.stop()  # from here on the plant moves only when stepped
    frames(rig.listener, Packet.SET_CURRENT)
    start_angle, start_time = plant.motor_angle, plant.time

    returned = command_and_step(rig, sign * 0.2, 0.5)

    assert returned == [pytest.approx(sign * 0.2)] * len(returned)
    sent = [decode_int32_command(data, 1e3) for data in frames(rig.listener, Packet.SET_CURRENT)]
    assert sent == [pytest.approx(sign * 0.1)] * len(returned), sent
    assert emulator.mode == 'current' and emulator.target_current == pytest.approx(sign * 0.1)
    assert plant.time - start_time == pytest.approx(0.5, abs=2 * STEP)
    assert plant.armature_current == pytest.approx(sign * 0.1, rel=0.25)
    assert emulator.last_command_torque == pytest.approx(sign * 0.2)
    # one more command period: its STATUS frame is the latest the master decodes
    command_and_step(rig, sign * 0.2, COMMAND_PERIOD)
    status = [decode_status(data) for data in frames(rig.listener, Packet.STATUS)]
    assert status, 'no STATUS frame in the last command period'
    erpm, current, _duty = status[-1]
    assert current == pytest.approx(sign * 0.1, rel=0.25) and math.copysign(1, erpm) == sign
    wait_until(lambda: protocol.feedback().motor_current == pytest.approx(current))
    feedback = protocol.feedback()
    assert feedback.motor_velocity * sign > 0.5 and plant.motor_velocity * sign > 0.5
    assert (plant.motor_angle - start_angle) * sign > 0.5
    values = protocol.diagnostics()
    assert values['command_mode'] == 'current'
    assert values['commanded_current'] == pytest.approx(sign * 0.1)


@pytest.mark.parametrize('rig', [{'max_current': 0.5}], indirect=True, ids=['max-0.5A'])
def test_the_torque_is_clamped_by_max_current(rig):
    """max_current 0.5 A, torque_constant 2 N m/A: a torque beyond 1 N m is commanded as
    +-0.5 A and command_torque says so (+-1 N m); within it, as asked."""
    protocol, emulator = rig.backend.protocol, rig.emulator
    protocol.enable()
    for asked, amps in ((5.0, 0.5), (-5.0, -0.5), (0.6, 0.3), (-1.0, -0.5)):
        assert protocol.command_torque(asked) == pytest.approx(amps * 2.0)
        wait_until(lambda amps=amps: emulator.last_command_current == pytest.approx(amps))
        assert protocol.diagnostics()['commanded_current'] == pytest.approx(amps)


@pytest.mark.parametrize('torque', [math.nan, math.inf, -math.inf])
def test_a_non_finite_torque_raises_and_releases_the_motor(rig, torque):
    """The node never passes one on; should a caller do it, command_torque raises BackendError
    and its one frame releases the motor (SET_CURRENT 0), so the last current does not stay on
    until the VESC's timeout. The next finite torque drives again."""
    protocol, emulator = rig.backend.protocol, rig.emulator
    protocol.enable()
    protocol.command_torque(0.4)
    wait_until(lambda: emulator.mode == 'current')
    received = emulator.commands_received
    with pytest.raises(BackendError, match='not finite'):
        protocol.command_torque(torque)
    wait_until(lambda: emulator.commands_received == received + 1)
    assert emulator.last_command_packet == Packet.SET_CURRENT and emulator.mode == 'released'
    wait_until(lambda: emulator.applied_voltage == 0.0)  # its power stage applies none
    assert protocol.enabled
    assert protocol.command_torque(0.4) == pytest.approx(0.4)
    wait_until(lambda: emulator.mode == 'current')


def test_the_zero_paths_send_set_current_0_and_a_voltage_is_refused(rig):
    """In current mode the old 0 V paths send the mode's zero (SET_CURRENT 0: released);
    a non-zero voltage raises BackendError and sends nothing; disable releases, quick stop
    brakes (every command then is the brake), enable drives again."""
    protocol, emulator = rig.backend.protocol, rig.emulator
    protocol.enable()
    protocol.command_torque(0.4)
    wait_until(lambda: emulator.mode == 'current')
    assert protocol.command_voltage(0.0) == 0.0
    wait_until(lambda: emulator.mode == 'released')
    assert emulator.last_command_current == 0.0
    received = emulator.commands_received
    with pytest.raises(BackendError, match='takes a torque'):
        protocol.command_voltage(3.0)
    protocol.command_torque(0.4)  # the bus keeps the order: this is the next frame received
    wait_until(lambda: emulator.mode == 'current')
    assert emulator.commands_received == received + 1

    assert protocol.disable(wait=True)
    wait_until(lambda: emulator.mode == 'released')
    assert not protocol.enabled and protocol.command_torque(0.4) == 0.0
    protocol.enable()
    assert protocol.command_torque(0.4) == pytest.approx(0.4)
    wait_until(lambda: emulator.mode == 'current')
    protocol.quick_stop()
    wait_until(lambda: emulator.last_command_packet == Packet.SET_CURRENT_BRAKE)
    assert protocol.command_torque(0.4) == 0.0 and protocol.command_zero() == 0.0
    # every frame since `received`: 3 torque, 1 disable, 1 enable, 1 brake, 2 while braked
    wait_until(lambda: emulator.commands_received >= received + 8)
    assert emulator.commands_received == received + 8
    assert emulator.mode == 'brake' and emulator.last_command_packet == Packet.SET_CURRENT_BRAKE
    protocol.enable()
    wait_until(lambda: emulator.mode == 'released')
    assert protocol.command_torque(0.4) == pytest.approx(0.4)
    wait_until(lambda: emulator.mode == 'current')


def test_a_released_motor_gets_no_voltage(rig):
    """SET_CURRENT exactly 0 releases the motor: the emulated power stage applies 0 V from the
    next step on (no loop holding 0 A; the current falls through its diodes, below)."""
    protocol, emulator, plant = rig.backend.protocol, rig.emulator, rig.plant
    protocol.enable()
    emulator.stop()
    command_and_step(rig, 0.4, 0.1)
    assert emulator.applied_voltage != 0.0 and plant.armature_current > 0.1
    received = emulator.commands_received
    assert protocol.command_zero() == 0.0
    wait_until(lambda received=received: emulator.commands_received > received)
    voltages = []
    for _ in range(5):
        emulator.step(STEP)
        voltages.append(emulator.applied_voltage)
    assert voltages == [0.0] * 5 and emulator.mode == 'released'


def test_a_released_motor_coasts(rig):
    """A released motor is not driven, not shorted: once its current has fallen through the
    bridge's diodes (within the 24 V supply: 4 A through L = 0.5 H in under 0.1 s) it stays at
    0 A while the motor turns on, as the driver reports it (voltage_applied: the back-emf
    K_b w). 0 V at its terminals would brake it with K_b w / R (-1.6 A at 164 rad/s)."""
    protocol, emulator, plant = rig.backend.protocol, rig.emulator, rig.plant
    protocol.enable()
    emulator.stop()
    command_and_step(rig, 8.0, 0.5)  # 4 A: the motor spins up
    assert plant.armature_current > 2.0 and plant.motor_velocity > 10.0
    received = emulator.commands_received
    assert protocol.command_zero() == 0.0
    wait_until(lambda received=received: emulator.commands_received > received)
    for _ in range(100):
        emulator.step(STEP)
    currents, speeds = [], []
    for _ in range(200):
        emulator.step(STEP)
        currents.append(plant.armature_current)
        speeds.append(plant.motor_velocity)
    assert emulator.mode == 'released' and emulator.applied_voltage == 0.0
    assert min(speeds) > 1.0, 'the motor still turns'
    assert max(abs(i) for i in currents) < 0.01, (min(currents), max(currents))


def test_a_low_supply_is_a_fault_and_no_current_is_commanded(rig):
    """The bus voltage scales nothing in current mode, but a VESC on a sagging supply cannot
    deliver the current: outside [min_bus_voltage, max_bus_voltage] is a fault, and the frame
    is SET_CURRENT 0 (released) until the supply is back."""
    protocol, emulator = rig.backend.protocol, rig.emulator
    protocol.enable()
    protocol.command_torque(0.4)
    wait_until(lambda: emulator.mode == 'current')
    emulator.bus_voltage = 3.0
    wait_until(lambda: any('below min_bus_voltage' in fault for fault in protocol.faults()))
    assert protocol.command_torque(0.4) == 0.0
    wait_until(lambda: emulator.mode == 'released')
    assert protocol.diagnostics()['commanded_current'] == 0.0
    emulator.bus_voltage = 24.0
    wait_until(lambda: protocol.recover()[0])
    assert protocol.command_torque(0.4) == pytest.approx(0.4)
    wait_until(lambda: emulator.mode == 'current')


def test_the_vesc_timeout_releases_a_current_too(request):
    """The emulated VESC's app timeout watches SET_CURRENT as it watches SET_DUTY: no command
    for its timeout and the motor is released (0 V)."""
    rig = make_rig('vesc', current_config(), name=request.node.name, command_timeout=0.3)
    try:
        rig.backend.protocol.enable()
        rig.backend.protocol.command_torque(0.4)
        wait_until(lambda: rig.emulator.mode == 'current')
        wait_until(lambda: rig.emulator.mode == 'timeout')
        wait_until(lambda: rig.emulator.applied_voltage == 0.0)
        assert rig.emulator.fault_log[-1]['reason'] == 'command timeout'
    finally:
        rig.close()


def test_the_modes_take_their_own_command():
    """Duty mode takes a voltage and refuses a torque; current mode the other way round; both
    report their mode; current mode needs a torque constant to divide by."""
    duty = VescProtocol(VescConfig())
    assert duty.command_interface == 'voltage'
    with pytest.raises(BackendError, match='takes a voltage'):
        duty.command_torque(0.1)
    current = VescProtocol(VescConfig(command_mode='current'))
    assert current.command_interface == 'torque'
    for protocol, mode in ((duty, 'duty'), (current, 'current')):
        values = protocol.diagnostics()
        assert values['command_mode'] == mode and values['commanded_current'] == 0.0
    with pytest.raises(ParameterError, match="'torque_constant' = 0.0"):
        VescConfig(command_mode='current', torque_constant=0.0)
    VescConfig(command_mode='duty', torque_constant=0.0)  # duty mode does not use it


# supervision limits of seconds: a stalled test process must not fault the backend mid-check
@pytest.mark.parametrize('rig', [{'stale_min_time': 5.0}], indirect=True, ids=['slack'])
def test_the_backend_commands_the_torque_every_update(rig):
    """Through CanDriveBackend as the driver node runs it: activate, then write_torque and
    update each period; the VESC receives SET_CURRENT of torque / torque_constant and holds
    that current, the backend reports that torque as applied and the drive's limit
    (max_current * torque_constant, 20 N m here) as its torque limit, the motor turns. A
    voltage written to the torque drive is its zero; deactivate leaves the motor released."""
    backend, emulator, plant = rig.backend, rig.emulator, rig.plant
    assert backend.command_interface == 'torque'
    assert backend.torque_limit() == pytest.approx(10.0 * 2.0)
    backend.activate()
    start = plant.motor_angle

    def tick():
        backend.write_torque(0.3)
        backend.update(0.02)

    wait_until(lambda: plant.motor_angle > start + 0.5, timeout=20.0, interval=0.02,
               on_tick=tick)
    assert backend.applied_torque() == pytest.approx(0.3)
    assert emulator.mode == 'current' and emulator.last_command_current == pytest.approx(0.15)
    assert plant.armature_current == pytest.approx(0.15, rel=0.25)
    backend.write(4.0)  # a voltage: this drive takes a torque, so the backend sends its zero
    backend.update(0.02)
    wait_until(lambda: emulator.mode == 'released')
    assert backend.applied_torque() == 0.0
    backend.write_torque(0.3)
    backend.update(0.02)
    wait_until(lambda: emulator.mode == 'current')
    backend.deactivate()
    wait_until(lambda: emulator.mode == 'released')
    assert emulator.last_command_packet == Packet.SET_CURRENT
    assert emulator.last_command_current == 0.0 and backend.applied_torque() == 0.0


@pytest.fixture
def duty_rig(request):
    rig = make_rig('vesc', vesc_test_config(), name=request.node.name, command_timeout=5.0)
    yield rig
    rig.close()


@pytest.mark.parametrize('volts', [math.nan, math.inf, -math.inf])
def test_a_non_finite_voltage_in_duty_mode_releases_the_motor_not_full_duty(duty_rig, volts):
    """Clamping a NaN to +-max_duty gave the duty limit (95 % of the supply): a non-finite
    voltage releases the motor in its frame and raises BackendError; the next finite one
    drives again."""
    protocol, emulator = duty_rig.backend.protocol, duty_rig.emulator
    protocol.enable()
    wait_until(lambda: protocol.bus_voltage)
    assert protocol.command_voltage(3.0) == pytest.approx(3.0, abs=0.01)
    wait_until(lambda: emulator.mode == 'duty' and emulator.duty > 0)
    received = emulator.commands_received
    with pytest.raises(BackendError, match='not finite'):
        protocol.command_voltage(volts)
    wait_until(lambda: emulator.commands_received == received + 1)
    assert emulator.mode == 'released' and emulator.duty == 0.0, (emulator.mode, emulator.duty)
    assert protocol.command_voltage(3.0) == pytest.approx(3.0, abs=0.01)
