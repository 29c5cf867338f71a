"""Test-suite wide settings: which tests run alone.

`make test` runs the suite in two phases: everything not marked `serial` on two worker processes
(pytest-xdist, whole files per worker), then the `serial` tests in one process with the machine to
themselves. `serial` marks the tests that measure or depend on wall-clock timing (the 100 Hz
real-time loop and its watchdogs against the pty Dobot and the stub Touch library, the webcam's
frame timing, the app's paced sessions, the real browser): on a 2-core machine they must not share
a core with a training run. A plain `pytest` runs everything in one process, as before."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from protocol_kit import PG_ADMIN_URL
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from tahsc.rig.realtime import hold_realtime_process, release_realtime_process

SERIAL_FILES = frozenset(
    {
        "browser/test_browser.py",
        "test_app_runner.py",
        "test_app_settings.py",
        "test_camera_webcam.py",
        "test_dobot_emulator.py",
        "test_dobot_independent_client.py",
        "test_dobot_protocol.py",
        "test_dobot_slave.py",
        "test_realtime_clock.py",
        "test_realtime_watchdog.py",
        "test_rig_check.py",
        "test_rig_emulated.py",
        "test_rig_emulated_app.py",
        "test_rig_participant_engine.py",
        "test_rig_participant_runner.py",
        "test_rig_real.py",
        "test_subjects_wal.py",
        "test_touch_device.py",
        "test_touch_servo.py",
    }
)
"""Test files (relative to tests/) whose tests are all `serial`."""

_TESTS = Path(__file__).resolve().parent


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "serial: depends on wall-clock timing; `make test` runs it alone")
    missing = sorted(f for f in SERIAL_FILES if not (_TESTS / f).is_file())
    if missing:
        raise pytest.UsageError(f"tests/conftest.py SERIAL_FILES names missing files: {missing}")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        try:
            rel = Path(str(item.fspath)).resolve().relative_to(_TESTS).as_posix()
        except ValueError:
            continue
        if rel in SERIAL_FILES:
            item.add_marker(pytest.mark.serial)


@pytest.fixture
def pg_url() -> Iterator[str]:
    """The URL of a fresh scratch database on the TAHSC_TEST_PG_URL server, dropped after."""
    if not PG_ADMIN_URL:
        pytest.skip("set TAHSC_TEST_PG_URL (make test-postgres starts a local server)")
    name = f"tahsc_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(PG_ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def realtime_process() -> Iterator[None]:
    """For the device drivers' real-time tests: the process held as an open rig holds it
    (`rig.realtime.hold_realtime_process`, docs/rig.md: a short GIL switch interval and a frozen
    heap), the only way the product runs a driver. Without it a full collection of the heap the
    serial phase's earlier files leave (torch, pandas, streamlit loaded: about 180 ms, measured)
    stalls a driver's thread past what it tolerates: the Dobot's I/O thread keeps 40 ms of path
    queued, the Touch's watchdog trips after 50 ms without a setpoint. The likely cause of the
    one failure seen beside a CPU-bound process (the Dobot's queue drained, the arm at 50 of
    70 mm/s at the hold timeout)."""
    hold_realtime_process()
    try:
        yield
    finally:
        release_realtime_process()
