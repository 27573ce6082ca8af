"""Signal handling shared by the process commands: SIGTERM and SIGINT end the loop cleanly.

The parent watch (``--parent-pid PID``, :func:`watch_parent`) gives the same clean stop when
the process that started us is gone, however it died. ``cbfmix swarm`` passes its own pid to
every child: a launcher killed with SIGKILL cannot signal its children, and without the watch
they ran on as orphans. A daemon thread polls every :data:`PARENT_POLL` seconds and, once the
parent is gone, calls the same stop function the SIGTERM handler calls (``Event.set``,
``ZenohAgent.stop``), so the loop ends, the zero command and the token undeclare go out and
the session is closed on the normal exit path. If the process is still running
:data:`PARENT_GRACE` seconds later (a hung close), the watch exits it hard, as the launcher's
own SIGKILL after its grace period would have.

Why polling and not ``prctl(PR_SET_PDEATHSIG)``: the death signal must be set between fork
and exec (``preexec_fn``), which is unsafe in a launcher that has threads (its Zenoh session
has several); it is Linux only; and it fires when the forking *thread* exits, not the process.
A 0.2 s poll of ``getppid()`` costs nothing measurable. Without ``--parent-pid`` nothing is
started and a process behaves exactly as before. POSIX only (as the launcher).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

PARENT_POLL = 0.2  # [s] how often the parent watch looks
PARENT_GRACE = 3.0  # [s] after the stop was triggered, a process still running exits hard
EXIT_PARENT_GONE = 1  # exit code of that hard exit (a clean stop still exits 0)


@contextmanager
def stop_on_signals(
    parent_pid: int | None = None, *, name: str = "cbfmix"
) -> Iterator[threading.Event]:
    """An event set by SIGTERM or SIGINT (handlers restored on exit; :func:`on_signals`).

    With ``parent_pid`` the event is also set once that process is gone (:func:`watch_parent`,
    with the hard exit :data:`PARENT_GRACE` seconds later); ``name`` prefixes its messages.
    """
    ev = threading.Event()
    with on_signals(ev.set):
        watch = watch_parent(parent_pid, ev.set, exit_after=PARENT_GRACE, name=name)
        try:
            yield ev
        finally:
            if watch is not None:
                watch.cancel()


@contextmanager
def on_signals(handler: Callable[[], object]) -> Iterator[bool]:
    """``handler()`` on SIGTERM or SIGINT while inside (the old handlers restored on exit).

    Python installs signal handlers from the main thread only: elsewhere nothing is installed.
    Yields whether the handlers were installed.
    """
    if threading.current_thread() is not threading.main_thread():
        yield False
        return
    old = {sig: signal.signal(sig, lambda *_: handler()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield True
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and has not exited (a zombie counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        pass
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no /proc (or it just went away: the next poll sees it)
    return state not in (b"Z", b"X")


class ParentWatch:
    """A daemon thread that calls ``on_gone()`` once, when process ``pid`` is gone.

    If ``pid`` is our parent when the watch starts, "gone" is ``os.getppid() != pid``: the
    kernel re-parents an orphan the moment its parent dies (zombie or not), and that cannot be
    fooled by the pid being reused. Otherwise (a grandparent, a supervisor, or a parent that
    died before the watch started) it is :func:`pid_alive`. ``exit_after``: seconds after
    ``on_gone`` to ``os._exit(EXIT_PARENT_GONE)`` if the process still runs (None: never);
    :meth:`cancel` stops a watch that has not fired, but not a pending hard exit.
    """

    def __init__(
        self,
        pid: int,
        on_gone: Callable[[], object],
        *,
        interval: float = PARENT_POLL,
        exit_after: float | None = None,
        name: str = "cbfmix",
    ):
        if int(pid) <= 0:
            raise ValueError(f"parent pid must be > 0, got {pid}")
        self.pid = int(pid)
        self.on_gone = on_gone
        self.interval = float(interval)
        self.exit_after = exit_after
        self.name = name
        self.fired = threading.Event()  # set once on_gone was called
        self._cancel = threading.Event()
        self._direct = os.getppid() == self.pid
        self._thread = threading.Thread(target=self._run, name="cbfmix-parent-watch", daemon=True)

    def gone(self) -> bool:
        if self._direct:
            return os.getppid() != self.pid
        return not pid_alive(self.pid)

    def start(self) -> ParentWatch:
        self._thread.start()
        return self

    def cancel(self) -> None:
        self._cancel.set()

    def _run(self) -> None:
        while not self.gone():
            if self._cancel.wait(self.interval):
                return
        if self._cancel.is_set():
            return
        _say(f"{self.name}: parent process {self.pid} is gone: stopping")
        self.fired.set()
        try:
            self.on_gone()
        except Exception as exc:  # noqa: BLE001 - the hard exit below still applies
            _say(f"{self.name}: stopping after the parent's exit failed: {exc!r}")
        if self.exit_after is None:
            return
        threading.Event().wait(self.exit_after)  # (cancel() does not stop this: we must go)
        _say(f"{self.name}: still running {self.exit_after:g} s after the parent's exit: exiting")
        os._exit(EXIT_PARENT_GONE)


def watch_parent(
    pid: int | None,
    on_gone: Callable[[], object],
    *,
    interval: float = PARENT_POLL,
    exit_after: float | None = None,
    name: str = "cbfmix",
) -> ParentWatch | None:
    """Start a :class:`ParentWatch` on ``pid``; None (and nothing started) when pid is None."""
    if pid is None:
        return None
    return ParentWatch(pid, on_gone, interval=interval, exit_after=exit_after, name=name).start()


def _say(msg: str) -> None:
    try:
        print(msg, file=sys.stderr, flush=True)
    except Exception:  # noqa: BLE001 - stderr may be closed
        pass
