"""A helper process: it imports modules while its caller works, then runs calls for it.

A command that ends by drawing (``microservo run``'s PNGs) would otherwise import matplotlib
(about half a second) and draw after its own work, on one core. :class:`Helper` starts a spawned
process at once, which imports the modules named (on the other core, while the command imports
and simulates) and then runs the calls :meth:`Helper.submit` sends it, in order, each answered
by its value or its exception. The calls and their arguments are pickled: module-level functions
and plain data. The process ends as soon as it is told to or its caller is gone (its end of the
pipe closes), without tearing its modules down one by one (which costs more than a PNG).

The module imports the standard library only, so a helper can be started before the caller
imports numpy, OpenCV and the rest.
"""
from __future__ import annotations

import contextlib
import importlib
import multiprocessing
import os
import sys
from collections import deque

__all__ = ["Helper", "HelperLost", "worth_a_helper"]


class HelperLost(RuntimeError):
    """The helper process ended before it answered (killed, or it could not start): run the call here."""


def worth_a_helper() -> bool:
    """Whether this process may use a second core (a helper on the only core would only slow it)."""
    try:
        return len(os.sched_getaffinity(0)) >= 2
    except AttributeError:  # pragma: no cover - not on Linux
        return (os.cpu_count() or 1) >= 2


def _serve(conn, modules) -> None:
    """The helper's main: import ``modules``, then answer each ``(fn, args)`` until told to stop."""
    for name in modules:
        with contextlib.suppress(Exception):  # a call that needs it will say why
            importlib.import_module(name)
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):  # the caller is gone
                break
            if msg is None:
                break
            fn, args = msg
            try:
                reply = (True, fn(*args))
            except Exception as exc:  # noqa: BLE001 - sent back to be raised in the caller
                reply = (False, exc)
            try:
                conn.send(reply)
            except Exception as exc:  # noqa: BLE001 - the value or the exception does not pickle
                conn.send((False, RuntimeError(f"{type(exc).__name__}: {exc}")))
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(0)


class _Pending:
    """The answer to one :meth:`Helper.submit` (:meth:`result`, like a future's)."""

    def __init__(self, helper: Helper):
        self._helper = helper
        self._answer: tuple | None = None  # (True, value) or (False, exception)

    def result(self):
        """The call's value; raises its exception, or :class:`HelperLost`."""
        while self._answer is None:
            self._helper._receive()
        ok, value = self._answer
        if not ok:
            raise value
        return value


class Helper:
    """One spawned process that imports ``modules`` now and runs :meth:`submit`'s calls later."""

    def __init__(self, *modules: str):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._waiting: deque[_Pending] = deque()
        self._lost: str | None = None
        try:
            self._proc = ctx.Process(target=_serve, args=(child, modules), daemon=True, name="microservo-helper")
            self._proc.start()
        except (OSError, RuntimeError) as exc:  # e.g. no processes left, or called while a spawned child imports
            self._proc = None
            self._lost = f"it could not start ({type(exc).__name__}: {exc})"
        finally:
            child.close()

    def submit(self, fn, *args) -> _Pending:
        """Send ``fn(*args)`` to the helper; its answer comes with the returned object's ``result()``."""
        p = _Pending(self)
        if self._lost is None:
            try:
                self._conn.send((fn, args))
            except (OSError, EOFError) as exc:
                self._lost = f"its pipe closed ({exc})"
        if self._lost is not None:
            p._answer = (False, HelperLost(f"the helper process is gone: {self._lost}"))
            return p
        self._waiting.append(p)
        return p

    def _receive(self) -> None:
        """The next answer, to the oldest call waiting for one (every waiting call lost with the helper)."""
        p = self._waiting.popleft()
        try:
            p._answer = self._conn.recv()
        except (OSError, EOFError) as exc:
            self._lost = f"it ended before answering ({type(exc).__name__})"
            lost = (False, HelperLost(f"the helper process is gone: {self._lost}"))
            p._answer = lost
            for q in self._waiting:
                q._answer = lost
            self._waiting.clear()

    def close(self) -> None:
        """Tell the helper to stop (it ends by itself; nothing waits for it)."""
        if self._lost is None:
            try:
                self._conn.send(None)
            except (OSError, EOFError):
                pass
        self._conn.close()
        self._lost = self._lost or "closed"

    def __enter__(self) -> Helper:  # noqa: PYI034 - a plain class, not subclassed
        return self

    def __exit__(self, *exc) -> None:
        self.close()
