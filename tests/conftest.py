"""Shared fixtures: presets, drives, a drive process on a free loopback port.

Also two suite-wide rules:

* BLAS/OpenMP pools are one thread each (set before numpy is imported, inherited by every process a test
  starts): on this 2-core machine the suite's processes (drive, service, router, pytest) otherwise each
  spin a pool per core and fight over the cores.
* A test that starts another process (``subprocess``, ``os.fork``, ``os.posix_spawn``) must carry the
  ``slow`` marker, so that ``python -m pytest -q -m "not slow"`` is the in-process quick subset; one that
  does not fails at teardown, naming what it started.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import logging  # noqa: E402 - after the thread limits, before numpy
import sys  # noqa: E402
import warnings  # noqa: E402

import pytest  # noqa: E402
import zenoh  # noqa: E402

from firmware_sim.preset import load_preset  # noqa: E402
from hil.telemetry.zenoh_config import free_endpoint, session_config  # noqa: E402

warnings.filterwarnings("ignore", module="scipy.signal")
logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)

# ---- the slow marker on every test that starts a process ----------------------------------------------
_SPAWN_EVENTS = {"subprocess.Popen", "os.fork", "os.forkpty", "os.posix_spawn", "os.spawn", "os.system"}
_started: dict[str, list[str]] = {}  # test id -> processes started during its setup or call
_current: list[str | None] = [None]


def _audit(event: str, args: tuple) -> None:
    if event in _SPAWN_EVENTS and _current[0] is not None:
        what = args[1] if event == "subprocess.Popen" and len(args) > 1 else args[:1]
        _started.setdefault(_current[0], []).append(f"{event} {str(what)[:120]}")


sys.addaudithook(_audit)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    _current[0] = item.nodeid
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    _current[0] = item.nodeid
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item):
    _current[0] = None  # processes a fixture's teardown starts (none should) are not the test's
    yield


@pytest.fixture(autouse=True)
def _slow_if_multiprocess(request):
    yield
    started = _started.pop(request.node.nodeid, [])
    if started and request.node.get_closest_marker("slow") is None:
        pytest.fail(f"this test starts other processes but is not marked slow (@pytest.mark.slow): {started[0]}",
                    pytrace=False)


# ---- fixtures ------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def graham():
    return load_preset("graham2006")


@pytest.fixture(scope="module")
def router():
    """A Zenoh router on a free loopback port (multicast scouting off, as every shipped config)."""
    endpoint = free_endpoint()
    with zenoh.open(session_config("router", listen=[endpoint])):
        yield endpoint


@pytest.fixture
def sessions(router):
    """Two client sessions through the router: (service side, operator/observer side)."""
    with zenoh.open(session_config("client", connect=[router])) as a, \
            zenoh.open(session_config("client", connect=[router])) as b:
        yield a, b
