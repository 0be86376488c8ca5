"""Shared by every test: no cell node process outlives the test that started it."""

import multiprocessing as mp

from servocell.drivers.realtime import single_threaded_blas

single_threaded_blas()  # as the servocell command does, before numpy loads (drivers.realtime says why)

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _no_node_process_left():
    """Whatever happens in a test (a timeout in the middle of a close), no node process survives it:
    a live non-daemon child would keep pytest from exiting."""
    yield
    for p in mp.active_children():
        if p.name.startswith("servocell-"):
            p.kill()
            p.join(2.0)
