"""The monitor's live loop: the full-screen refresh, key presses, and the session that runs
the view in a background thread of `fedhub up` (a 'q' there becomes `session.stop_requested`)."""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from rich.console import Console
from rich.live import Live

from fedhub.monitor.state import Health
from fedhub.monitor.view import Monitor


def watch(mon: Monitor, stop_event: threading.Event | None = None) -> Health:
    """Blocking full-screen loop of `fedhub monitor` until 'q', Ctrl-C or `stop_event`; '?'
    toggles the legend. Returns the last health."""
    stop_event = stop_event or threading.Event()
    keys = _KeyReader(stop_event, on_key=mon.key)
    stop = StopOrCtrlC(stop_event)
    with sigint_stops(stop), keys, Live(
        console=mon.console, screen=True, auto_refresh=False,
        redirect_stdout=False, redirect_stderr=False,
    ) as live:
        _refresh_loop(mon, live, stop)
    return mon.health()


class StopOrCtrlC:
    """The refresh loop's stop: the event ('q', the caller) or a Ctrl-C seen by the handler of
    `sigint_stops`, which only sets `hit`. Easy to overlook: a handler that sets the Event takes
    the Event's lock, and when SIGINT lands while this thread holds that lock (entering or
    leaving `Event.wait`) the handler waits for it forever: the monitor then never exits."""

    def __init__(self, event: threading.Event):
        self.event = event
        self.hit = False

    def wait(self, timeout: float) -> bool:
        """True once stopped; waits at most `timeout`, noticing a Ctrl-C within 0.1 s."""
        end = time.monotonic() + timeout
        while not self.hit:
            left = end - time.monotonic()
            if left <= 0:
                return self.event.is_set()
            if self.event.wait(min(left, 0.1)):
                return True
        return True


@contextlib.contextmanager
def sigint_stops(stop: StopOrCtrlC) -> Iterator[None]:
    """Ctrl-C ends the loop at its next tick instead of raising mid-frame (which would cut a
    write in half); the handler takes no lock (see `StopOrCtrlC`)."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda *_: setattr(stop, "hit", True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _refresh_loop(mon: Monitor, live: Live, stop) -> None:
    """Re-render when a file changed, the terminal was resized, or a second passed (ages, clock),
    until `stop.wait(period)` (`StopOrCtrlC`, `_SessionWait`) says stop."""
    period = 1.0 / max(mon.refresh_per_second, 0.1)
    last_draw, last_key = 0.0, None
    while True:
        changed = mon.poll()
        key = (mon.console.size, mon.state.stop_requested, mon.show_legend)  # resized, q or ?
        now = time.monotonic()
        if changed or key != last_key or now - last_draw >= 1.0:
            live.update(mon.render(poll=False), refresh=True)
            last_draw, last_key = now, key
        if stop.wait(period):
            live.update(mon.render(), refresh=True)  # the final state, e.g. "stopping"
            return


# --------------------------------------------------------------------------------------------
# Keys and the session inside `fedhub up`
# --------------------------------------------------------------------------------------------


class _KeyReader:
    """Reads single key presses from the terminal in cbreak mode; 'q' sets `event`, every other
    key goes to `on_key` (e.g. '?' for the legend).

    The terminal mode is restored on exit, whatever happens. cbreak keeps ISIG, so Ctrl-C
    still raises KeyboardInterrupt in the main thread (the caller's business).
    """

    def __init__(self, event: threading.Event, stream: Any = None,
                 on_key: Callable[[str], None] | None = None):
        self.event = event
        self.on_key = on_key
        self.stream = stream if stream is not None else sys.stdin
        self._saved: Any = None
        self._fd: int | None = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> _KeyReader:
        try:
            fd = self.stream.fileno()
        except (AttributeError, OSError, ValueError):
            return self
        if not os.isatty(fd):
            return self
        import termios
        import tty

        self._fd = fd
        self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
        self._thread = threading.Thread(target=self._loop, name="fedhub-monitor-keys", daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        import select

        assert self._fd is not None
        while not self._done.is_set():
            try:
                ready, _, _ = select.select([self._fd], [], [], 0.1)
                if not ready:
                    continue
                data = os.read(self._fd, 64)
            except (OSError, ValueError):
                return
            if not data:
                return
            if b"q" in data or b"Q" in data:
                self.event.set()
            elif self.on_key is not None:
                for ch in data.decode(errors="replace"):
                    self.on_key(ch)

    def __exit__(self, *exc: Any) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._saved is not None and self._fd is not None:
            import termios

            with contextlib.suppress(OSError, ValueError):
                termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
            self._saved = None


class LiveSession:
    """The monitor running in a background thread of `fedhub up` (see `live_session`)."""

    def __init__(self, monitor: Monitor):
        self.monitor = monitor
        self.stop_requested = threading.Event()  # set by 'q' here, or by `fedhub up` on Ctrl-C
        self.error: BaseException | None = None  # why the view died, if it did (training goes on)
        self.cpu_s = 0.0  # CPU time the view's thread used (set when it ends): its cost to training
        self._closing = threading.Event()
        self._stopping = False
        self._keys = _KeyReader(self.stop_requested, on_key=monitor.key)
        self._thread = threading.Thread(target=self._main, name="fedhub-monitor", daemon=True)

    def log(self, message: str) -> None:
        """Show a line from the supervisor in the event log (the screen is ours while live).

        Safe to call from a signal handler (it only puts on a `queue.SimpleQueue`)."""
        self.monitor.note(message)

    def mark_stopping(self, message: str | None = None) -> None:
        """Show STOPPING, e.g. after Ctrl-C; safe to call from a signal handler (sets a flag)."""
        self._stopping = True
        if message:
            self.log(message)

    def _main(self) -> None:
        mon = self.monitor
        t0 = time.thread_time()
        try:
            with Live(console=mon.console, screen=True, auto_refresh=False,
                      redirect_stdout=False, redirect_stderr=False) as live:
                _refresh_loop(mon, live, _SessionWait(self))
        except BaseException as exc:  # the view must never take the training job down
            self.error = exc
        finally:
            self.cpu_s = time.thread_time() - t0

    def start(self) -> LiveSession:
        self._keys.__enter__()
        try:
            self._thread.start()
        except BaseException:
            self._keys.__exit__(None, None, None)
            raise
        return self

    def close(self) -> None:
        self._closing.set()
        # The job is over: the lines left on the screen say how it ended, not "stopping".
        self.monitor.state.stop_requested = False
        try:
            self._thread.join(timeout=3.0)
        finally:
            self._keys.__exit__(None, None, None)
        # The alternate screen is gone: leave the final state on the normal screen (without the
        # summary: `fedhub up` prints that once, after the job).
        with contextlib.suppress(Exception):
            self.monitor.console.print(self.monitor.final_lines(with_summary=False))


class _SessionWait:
    """The refresh loop's stop event in a session: it ends when the session closes; a stop
    request ('q', or `mark_stopping` after Ctrl-C) only turns the view to 'stopping'."""

    def __init__(self, session: LiveSession):
        self.session = session

    def wait(self, timeout: float) -> bool:
        # In slices, so that a stop request is drawn within 50 ms (the flags are plain: a
        # signal handler sets them; waking an Event from a handler could deadlock).
        s = self.session
        deadline = time.monotonic() + timeout
        while True:
            asked = s.stop_requested.is_set() or s._stopping
            if asked and not s.monitor.state.stop_requested and not s._closing.is_set():
                s.monitor.state.stop_requested = True
                return False  # draw STOPPING now
            left = deadline - time.monotonic()
            if left <= 0:
                return s._closing.is_set()
            if s._closing.wait(min(left, 0.05)):
                return True


@contextlib.contextmanager
def live_session(run_dir: str | os.PathLike[str], console: Console | None = None,
                 refresh_per_second: float = 4) -> Iterator[LiveSession]:
    """Show the monitor full-screen while the block runs; 'q' sets `session.stop_requested`.

    Used by `fedhub up` when stdout is a terminal. The terminal is restored on exit, also
    when the block raises.
    """
    session = LiveSession(Monitor(run_dir, console=console, refresh_per_second=refresh_per_second,
                                  read_only=False)).start()
    try:
        yield session
    finally:
        session.close()
