"""Environment variables that set the defaults of :func:`pagtm.kernels.policy.resolve` ("auto"),
and a context manager to set one for a block (tests, benchmarks)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

OFF_VALUES = ("0", "false", "off", "no")


def env_enabled(name: str) -> bool:
    """False when the variable ``name`` is 0, false, off or no (any case); True when unset."""
    return os.environ.get(name, "1").strip().lower() not in OFF_VALUES


@contextmanager
def env_turned_off(name: str) -> Iterator[None]:
    """``with env_turned_off(name):`` the variable is "0", restored (or removed) afterwards."""
    before = os.environ.get(name)
    os.environ[name] = "0"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before
