"""Small helpers shared by the tests (importable: pytest puts tests/ on sys.path)."""

import time


def wait_for(pred, timeout: float, step: float = 0.01):
    """Poll pred() until it is truthy or timeout seconds pass; returns its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()


def emulator():
    """Generator for a fixture: a UR controller emulator process on a fresh loopback address, always closed."""
    from sim.ur_controller import EmulatorProcess

    e = EmulatorProcess()
    try:
        yield e
    finally:
        e.close()
