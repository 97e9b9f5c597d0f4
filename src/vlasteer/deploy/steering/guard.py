"""The guarded call: the one place a slow or failing gate or LFP is turned into a logged fall-back.

A ``CallGuard`` holds the per-request time budget and the fall-back policy of a ``SteeredSource``.
Each request opens a budget (``with guard.budget(): ...``); every call made under it (the gate at o_0,
then the LFP) runs through ``guard.call`` and shares what is left of it. When a call raises or overruns:

- with ``fallback`` the caller's ``fallback(why)`` answers instead (the original instruction), and
  ``why`` says what happened (``"timeout (...)"`` or ``"ExceptionType: message"``);
- without it the error is raised for the rollout engine; an overrun becomes ``LanguageSourceError``.

Calls run in one daemon worker thread at a time and are abandoned, not waited on, when they overrun;
``concurrent.futures`` would also bound the wait, but its executor joins its threads at exit, and a hung
LFP must never keep the robot's process from exiting.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from collections.abc import Iterator
from typing import Any
from typing import TypeVar

from vlasteer.rollouts.language_sources import LanguageSourceError

T = TypeVar("T")


class OverrunError(Exception):
    """The call did not finish within the budget (or an earlier overrunning call still holds the worker)."""


class BoundedCaller:
    """Runs one call at a time in a daemon thread and waits at most ``timeout_s`` for it.

    A call that overruns keeps the thread; later calls fail fast with ``OverrunError`` until it returns,
    so a hung LFP costs each request nothing beyond the check, never a pile of blocked threads.
    """

    def __init__(self, name: str) -> None:
        self._name = name
        self._busy: threading.Event | None = None

    def call(self, fn: Callable[[], T], timeout_s: float | None) -> T:
        if timeout_s is None:
            return fn()
        if self._busy is not None and not self._busy.is_set():
            raise OverrunError("still running an earlier call that overran its budget")
        if timeout_s <= 0:
            raise OverrunError("no budget left")
        done = threading.Event()
        box: dict[str, Any] = {}

        def run() -> None:
            try:
                box["value"] = fn()
            except BaseException as err:  # handed to the caller
                box["error"] = err
            finally:
                done.set()

        self._busy = done
        threading.Thread(target=run, name=self._name, daemon=True).start()
        if not done.wait(timeout_s):
            raise OverrunError(f"did not answer within {timeout_s * 1000:.0f} ms")
        if "error" in box:
            raise box["error"]
        return box["value"]


def why(err: BaseException) -> str:
    """The reason logged beside a fall-back."""
    if isinstance(err, OverrunError):
        return f"timeout ({err})"
    return f"{type(err).__name__}: {err}"


class CallGuard:
    """A time budget per request, shared by the calls made under it, and the fall-back policy."""

    def __init__(
        self, budget_ms: float | None = None, *, fallback: bool = False, name: str = "vlasteer-steer"
    ) -> None:
        self.budget_ms = budget_ms
        self.fallback = fallback
        self._caller = BoundedCaller(name)
        self._deadline: float | None = None

    @contextlib.contextmanager
    def budget(self) -> Iterator[None]:
        """Open the budget of one request: calls inside share ``budget_ms`` from now."""
        self._deadline = None if self.budget_ms is None else time.perf_counter() + self.budget_ms / 1e3
        try:
            yield
        finally:
            self._deadline = None

    def remaining_s(self) -> float | None:
        """Seconds left of the open budget (None: no limit)."""
        if self._deadline is None:
            return None
        return self._deadline - time.perf_counter()

    def call(self, what: str, fn: Callable[[], T], fallback: Callable[[str], T]) -> T:
        """``fn()`` within the budget; on an error or overrun ``fallback(why)`` (or raise, without fallbacks).

        ``what`` names the callee in the error raised for an overrun (``"gate"``, ``"LFP"``).
        """
        try:
            return self._caller.call(fn, self.remaining_s())
        except Exception as err:
            if not self.fallback:
                if isinstance(err, OverrunError):
                    raise LanguageSourceError(f"{what} {err}") from None
                raise
            return fallback(why(err))
