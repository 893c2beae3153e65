"""Waits on a condition with a timeout, instead of fixed sleeps (zenoh declarations, child processes).

Matching status (publishers and queriers) is in eclipse-zenoh's Python API from 1.5 (the ``[test]`` extra's
floor). Each returns whether the condition held; callers assert it, so a wait that times out fails its test with
a message instead of a later, stranger assert.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

#: seconds before a wait gives up: far above the ~10 ms zenoh takes on loopback, and above the 100+ ms
#: host stalls of this shared machine
TIMEOUT_S = 20.0


def until(predicate: Callable[[], object], timeout: float = TIMEOUT_S, interval: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` s passed; its last value, as a bool."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def _matched(entity, timeout: float) -> bool:
    """``entity`` (a publisher or querier) sees a match within ``timeout``; undeclared after."""
    def matching() -> bool:
        status = entity.matching_status  # a MatchingStatus (its stub in 1.5 says bool)
        return bool(getattr(status, "matching", status))

    try:
        return until(matching, timeout)
    finally:
        entity.undeclare()


def subscribed(session: zenoh.Session, key_expr: str, timeout: float = TIMEOUT_S) -> bool:
    """Some subscriber matches a put on ``key_expr`` from ``session`` (its declaration has propagated)."""
    return _matched(session.declare_publisher(key_expr), timeout)


def answering(session: zenoh.Session, key_expr: str, timeout: float = TIMEOUT_S) -> bool:
    """Some queryable matches a query on ``key_expr`` from ``session`` (its declaration has propagated)."""
    return _matched(session.declare_querier(key_expr), timeout)
