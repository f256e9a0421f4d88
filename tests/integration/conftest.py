"""vcan integration plumbing: run `vcan`-marked tests inside User-Mode Linux, and their fixtures.

On a machine with a vcan0 (inside the UML of tools/vcan.py, or a Linux host with SocketCAN) the
vcan tests run directly. Elsewhere each of them is replaced by a proxy item: the first proxy boots
UML once and runs all selected vcan tests inside (`python -m pytest NODEIDS -m vcan --junitxml`),
then every proxy reports its own test's outcome from the junit XML, so a failure inside fails the
host run. Where no harness can run the proxies skip with the reason, except with
CELLGATE_REQUIRE_VCAN=1 (CI), where they fail.

Fixtures for vcan tests (reusable by every tests/integration/test_*_vcan.py):
  vcan_config      the default cell on socketcan:vcan0 at an 8 ms cycle
  start_drives     factory: start_drives(*extra_args) -> DrivesProcess (`cellgate drives` on vcan0)
  drives_process   one running `cellgate drives` process (default config, all axes)
  candump          a `candump -L vcan0` capture running for the test (start it before the drives)
  master           a python canopen Network on vcan0 with a BaseNode402 per axis (not started)
"""

from __future__ import annotations

import contextlib
import os

import pytest

from .harness import (
    CYCLE_MS,
    DRIVES_FIFO,
    UML_TIMEOUT_S,
    Candump,
    DrivesProcess,
    summary_key,
    try_fifo,
    uml_session_results,
    vcan_present,
)


def _required() -> bool:
    return os.environ.get("CELLGATE_REQUIRE_VCAN", "") not in ("", "0")


class UmlProxy(pytest.Item):
    """Stands for one vcan test on a host without vcan0: reports its outcome from the UML run."""

    def __init__(self, *, inner: str, **kwargs) -> None:
        super().__init__(**kwargs)
        self.inner = inner
        self.add_marker("vcan")
        self.add_marker(pytest.mark.timeout(UML_TIMEOUT_S + 60))  # the first proxy runs them all

    def runtest(self) -> None:
        selected = [it.inner for it in self.session.items if isinstance(it, UmlProxy)]  # after -k/-m
        results = uml_session_results(self.config, selected)
        outcome, text = results.get(self.inner, ("missing", "the test did not run inside UML"))
        if outcome == "passed":
            return
        if outcome == "xfailed":
            pytest.xfail(f"inside UML on vcan0: {text}")
        if outcome == "skipped" and not _required():
            pytest.skip(f"skipped inside UML: {text}")
        if outcome == "unavailable":
            if _required():
                pytest.fail(f"CELLGATE_REQUIRE_VCAN=1 but the vcan harness cannot run: {text}", pytrace=False)
            pytest.skip(f"no vcan harness here: {text}")
        pytest.fail(f"inside UML on vcan0: {outcome}: {text}", pytrace=False)

    def reportinfo(self):
        return self.path, None, f"{self.name} [in UML on vcan0]"


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list) -> None:
    if vcan_present():
        # Inside UML every clock read is a trapped system call and all processes share one virtual
        # CPU: a stall of a few hundred ms now and then fails a CANopen timeout. A vcan test that
        # fails is run again (twice at most, pytest-rerunfailures); the report shows each rerun.
        for item in items:
            if item.get_closest_marker("vcan") is not None:
                item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))
        return
    for i, item in enumerate(items):
        if item.get_closest_marker("vcan") is not None and not isinstance(item, UmlProxy):
            items[i] = UmlProxy.from_parent(item.parent, name=item.name, inner=item.nodeid)


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    for line in config.stash.get(summary_key, []):
        terminalreporter.write_line(f"vcan: {line}")


# ----- fixtures (used inside UML, where vcan0 exists) --------------------------------------------


@pytest.fixture(scope="session")
def vcan_config():
    from gateway.config import load_config

    return load_config(
        overrides={"can": {"interface": "socketcan", "channel": "vcan0"}, "cycle_ms": CYCLE_MS}
    )


@pytest.fixture
def candump(tmp_path):
    dump = Candump(tmp_path / "candump.log").start()
    yield dump
    dump.stop()


@pytest.fixture
def start_drives(tmp_path):
    procs: list[DrivesProcess] = []

    def start(*args: str) -> DrivesProcess:
        proc = DrivesProcess(list(args), log=tmp_path / f"drives{len(procs)}.err").start()
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        proc.stop()
        errors = proc.log.read_text().strip()
        if errors:
            print(f"cellgate drives stderr:\n{errors[-4000:]}")


@pytest.fixture
def drives_process(start_drives):
    return start_drives()


@pytest.fixture
def master(vcan_config):
    import can
    import canopen
    from canopen.profiles.p402 import BaseNode402

    from drives import eds_path
    from gateway.canbus import open_bus

    # The gateway's SocketCAN bus (one system call per frame, gateway.canbus): python-can's own
    # makes three, and inside UML the test's receiving thread then took two thirds of the CPU.
    bus = open_bus(vcan_config.can)
    # Only what a master reads: EMCY (and SYNC), TPDO1-4, SDO responses, heartbeats; not the RPDOs
    # its own broadcast manager sends, which the socket would otherwise hear (half its frames).
    bus.set_filters(
        [{"can_id": base, "can_mask": 0x780} for base in (0x80, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)]
    )
    net = canopen.Network(bus)
    # As the gateway's CAN threads: the master's receiving thread (canopen's notifier, started by
    # connect, inherits its creator's policy) runs SCHED_FIFO above the drives. Under the normal
    # scheduler, below the drives, it fell behind the bus and canopen's state changes timed out.
    normal = os.sched_getparam(0)
    realtime = try_fifo(DRIVES_FIFO + 5)
    try:
        net.connect()
    finally:
        if realtime:
            os.sched_setscheduler(0, os.SCHED_OTHER, normal)
    eds = str(eds_path(vcan_config))
    net.axes = {}
    for name, axis in vcan_config.axes.items():
        node = BaseNode402(axis.node_id, eds)
        # Inside UML one virtual CPU serves the drives, the master and candump: timer hiccups of
        # 100-1000 ms occur, so the library's sub-second state-machine timeouts are relaxed.
        node.TIMEOUT_CHECK_TPDO = 3.0
        node.TIMEOUT_SWITCH_STATE_SINGLE = 5.0
        node.TIMEOUT_SWITCH_STATE_FINAL = 10.0
        node.TIMEOUT_RESET_FAULT = 1.0
        node.sdo.RESPONSE_TIMEOUT = 2.0
        net.add_node(node)
        net.axes[name] = node
    yield net
    for stop in [net.sync.stop, *(node.rpdo.stop for node in net.axes.values())]:
        with contextlib.suppress(can.CanError):  # a test may have stopped it already
            stop()
    net.disconnect()
