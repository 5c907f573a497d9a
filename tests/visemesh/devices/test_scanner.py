"""devices.scanner: one conversation per serial port, across processes."""

from __future__ import annotations

import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor

import pytest

from pipeline import DeviceError
from visemesh.devices.scanner import port_lock, port_lock_path


def _hold_port(job: tuple[str, float]) -> tuple[float, float]:
    """In a worker process: hold the port's lock for ``seconds``; (acquired, released) times."""
    port, seconds = job
    with port_lock(port, wait_s=30):
        start = time.monotonic()  # CLOCK_MONOTONIC: one clock for every process
        time.sleep(seconds)
        end = time.monotonic()
    return start, end


def test_port_lock_serialises_processes(tmp_path):
    # Under --scheduler processes each capture item runs in its own process: an in-process
    # lock would let two talk over one serial line at once.
    port = f"socket://lock-test-{tmp_path.name}:1"
    with ProcessPoolExecutor(max_workers=3, mp_context=mp.get_context("spawn")) as pool:
        spans = sorted(pool.map(_hold_port, [(port, 0.3)] * 3))
    for (_, end), (start, _) in zip(spans, spans[1:]):
        assert start >= end  # one holder at a time
    other = f"socket://lock-test-{tmp_path.name}:2"
    assert port_lock_path(port) != port_lock_path(other)


def test_port_lock_held_elsewhere_times_out_with_a_device_error(tmp_path):
    port = str(tmp_path / "ttyUSB3")
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
        held = pool.submit(_hold_port, (port, 1.5))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # wait until the worker holds the lock
            try:
                with port_lock(port, wait_s=0):
                    pass
                time.sleep(0.02)
            except DeviceError:
                break
        with pytest.raises(DeviceError, match="still in use by another capture"):
            with port_lock(port, wait_s=0.2):
                pass
        held.result()
    with port_lock(port, wait_s=1):  # free again once released
        pass
