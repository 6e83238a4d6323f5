"""A drive and its driver started at the same moment, as two terminals or a launch file start
them: the CiA 402 master waits for a drive that boots while it configures and configures it
after its boot; a drive that reboots while enabled is a fault, as before."""
import pathlib
import threading
import time

import pytest
from drive_rigs import cia402_test_config, make_rig, wait_until

from conveyor_ros.backend import Health

pytestmark = pytest.mark.timeout(120)


def _reboot_on_first_write(emulator, index):
    """Power-cycle the emulated drive right after the master's first write to ``index``."""
    done = threading.Event()

    def on_write(**kwargs):  # canopen calls back with index=, subindex=, od=, data=
        if kwargs['index'] == index and not done.is_set():
            done.set()
            threading.Thread(target=emulator.reboot, daemon=True).start()
    emulator.node.add_write_callback(on_write)  # called after the drive's own
    return done


@pytest.mark.parametrize('index', [0x1017, 0x1A00], ids=['heartbeat', 'tpdo_mapping'])
def test_a_drive_that_boots_while_being_configured_is_configured_after_its_boot(
        request, caplog, index):
    rig = make_rig('cia402', cia402_test_config(), name=request.node.name, configure=False)
    try:
        rebooted = _reboot_on_first_write(rig.emulator, index)
        rig.backend.configure()
        assert rebooted.is_set()
        assert 'booted while being configured' in caplog.text
        rig.backend.activate()
        rig.wait(lambda: abs(rig.emulator.applied_voltage - 2.0) < 1e-9, voltage=2.0)
        assert rig.backend.status().health == Health.OK, rig.backend.status().message
        assert rig.emulator.fault_log == []
    finally:
        rig.close()


def test_a_drive_that_reboots_while_enabled_is_a_fault_with_0_V(request):
    rig = make_rig('cia402', cia402_test_config(), name=request.node.name)
    try:
        rig.backend.activate()
        rig.wait(lambda: rig.emulator.applied_voltage == 2.0, voltage=2.0)
        rig.emulator.reboot()
        status = rig.wait(lambda: (s := rig.backend.status()).health == Health.ERROR and s,
                          voltage=2.0)
        assert 'NMT state' in status.fault or 'OPERATIONAL' in status.fault, status.fault
        assert rig.backend.applied_voltage() == 0.0
        time.sleep(0.1)
        rig.tick(2.0)
        assert rig.emulator.applied_voltage == 0.0  # the drive's own account
    finally:
        rig.close()


def test_a_drive_that_never_confirms_operational_is_a_one_line_error(request, monkeypatch):
    rig = make_rig('cia402', cia402_test_config(connect_timeout=1.0), name=request.node.name,
                   configure=False)
    try:
        # its heartbeat stays PRE-OPERATIONAL whatever the NMT start says
        nmt = rig.emulator.node.nmt
        monkeypatch.setattr(nmt, 'update_heartbeat', lambda: None)
        with pytest.raises(Exception) as info:
            rig.backend.configure()
        message = str(info.value)
        assert '\n' not in message
        assert 'did not confirm NMT OPERATIONAL' in message, message
        assert 'PRE-OPERATIONAL' in message, message
    finally:
        rig.close()


def test_waiting_for_a_drive_that_comes_up_later(request):
    """The driver first, the drive a second later (within connect_timeout): found, configured."""
    rig = make_rig('cia402', cia402_test_config(connect_timeout=5.0), name=request.node.name,
                   configure=False, real_time=False)
    try:
        rig.emulator.close()  # not powered yet
        from conveyor_ros.drive.emulation import make_emulator
        late = make_emulator('cia402', rig.plant, rig.backend.bus_config,
                             rig.backend.protocol.config)
        timer = threading.Timer(1.0, lambda: (late.open(), late.start(200.0)))
        timer.start()
        try:
            rig.backend.configure()
            rig.emulator = late
            rig.backend.activate()
            wait_until(lambda: rig.backend.status().health == Health.OK, timeout=5.0,
                       on_tick=lambda: rig.tick(0.0))
        finally:
            timer.join()
    finally:
        rig.close()
        late.close()


def test_an_sdo_abort_at_configure_names_the_object_and_the_parameter(request, tmp_path):
    """A CiA 402 drive without the vendor voltage object (0x2000 here): the error names the
    object and the parameter that chose it, in one line."""
    from drive_rigs import unique_channel

    from conveyor_ros.backend import BackendError
    from conveyor_ros.drive.backend import make_backend
    from conveyor_ros.drive.bus import BusConfig
    from conveyor_ros.drive.emulation import make_emulator, make_plant

    eds = (pathlib.Path(__file__).resolve().parents[1] / 'config' / 'cia402_drive.eds').read_text()
    start = eds.index('[2000]')
    without = eds[:start] + eds[eds.index('[2001]'):]  # the drive lacks 0x2000
    without = without.replace('\n1=0x2000\n', '\n1=0x2001\n', 1)
    (tmp_path / 'no_voltage.eds').write_text(without)
    bus = BusConfig(interface='virtual', channel=unique_channel(request.node.name))
    # the emulated drive takes its voltage at 0x2002 (a drive of another make)
    emulator = make_emulator('cia402', make_plant(), bus,
                             cia402_test_config(eds_file=str(tmp_path / 'no_voltage.eds'),
                                                voltage_index=0x2002))
    emulator.open()
    emulator.start(200.0)
    backend = make_backend('cia402', bus, cia402_test_config(), period=0.005)
    try:
        with pytest.raises(BackendError) as info:
            backend.configure()
        message = str(info.value)
        assert '\n' not in message
        assert '0x2000:00' in message and 'drive.voltage_index' in message, message
        assert 'does not exist' in message, message
        assert emulator.applied_voltage == 0.0
    finally:
        backend.cleanup()
        emulator.close()
