"""The caller side: futures, and the per-process client that owns the DEALER sockets.

The caller polls its own sockets inside `get`/`wait` (no background thread on the call path:
a thread hop costs more than the call here). One DEALER per actor address; a SUB socket on the
supervisor's events stream turns `actor_died`/`actor_gave_up` into `ActorDiedError` for every
pending call to that actor, in whichever process made it.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence

import msgpack
import zmq

from fedhub.runtime import codec, pending, protocol
from fedhub.runtime.errors import ActorDiedError, ActorGaveUp, GetTimeout, RemoteError

_PENDING = object()
# Hold the client lock at most this long in one poll, so other threads of the process can send.
_POLL_SLICE_MS = 50
# A caller that polled its events within this many seconds does not re-check before a call:
# a tight call loop (tens of us between calls) skips the check. It must stay well below the
# quickest kill -> actor_died/actor_gave_up path (~1-2 ms; 5 ms let a call sent right after a
# give-up fail as "died" instead of "gave up").
_EVENTS_FRESH_S = 0.00025
_DEATH_TOPICS = (b"actor_died", b"actor_gave_up", b"actor_started", b"actor_restarted")
# Plain flag values (module attribute lookups of enum members cost on the hot path). Whether
# more parts follow is read from `Frame.more`: `sock.rcvmore` costs ~5 us and
# `sock.get(RCVMORE)` ~2.5 us (an enum conversion per call); a header received as a Frame and
# copied out with `.bytes` is ~1.5 us cheaper than bytes plus that check, even at ~100 B.
_NOBLOCK = zmq.NOBLOCK
_call_envelope = protocol.call_envelope
_zmq_poll = zmq.zmq_poll


class Future:
    """The eventual result of `handle.method.remote(...)`; read it with `rt.get`."""

    __slots__ = ("id", "actor", "inc", "_client", "_value", "_error")

    def __init__(self, id: int, actor: str, client: Client | None, inc: int = 0):
        self.id = id
        self.actor = actor
        self.inc = inc
        self._client = client
        self._value = _PENDING
        self._error: BaseException | None = None

    def done(self) -> bool:
        """True once a value or an error has arrived (does not poll)."""
        return self._value is not _PENDING or self._error is not None

    def set_value(self, value) -> None:
        """Complete the call with `value` (the client, or a backend, that received the reply)."""
        self._value = value

    def set_error(self, error: BaseException) -> None:
        """Complete the call with `error` (raised by `rt.get`)."""
        self._error = error

    def result(self, timeout: float | None = None):
        """Same as `rt.get(self, timeout)`."""
        return get(self, timeout=timeout)

    def __repr__(self) -> str:
        state = "done" if self.done() else "pending"
        return f"<Future {self.actor}#{self.id} {state}>"


def resolved(actor: str, value=_PENDING, error: BaseException | None = None) -> Future:
    """A future that is already done: `value`, or `error` (for calls answered without a trip)."""
    f = Future(0, actor, None)
    if error is not None:
        f.set_error(error)
    else:
        f.set_value(value)
    return f


class Client(pending.PendingCalls):
    """Per-process caller state (thread-safe; calls from several threads are serialised)."""

    def __init__(self, ctx: zmq.Context, events_address: str | None, curve: dict | None = None,
                 max_message_bytes: int = 1 << 30, token: bytes = b"", actors_at: str | None = None):
        self.pid = os.getpid()
        self.token = token  # the run's secret: prefixes every call header (protocol.py)
        self.ctx = ctx
        self.curve = curve
        self.max_message_bytes = max_message_bytes
        self.lock = threading.RLock()
        self.socks: dict[str, zmq.Socket] = {}
        self.poller = zmq.Poller()
        self.pending: dict[int, Future] = {}
        self.ids = itertools.count(1)
        self.down: set[str] = set()       # died, restart not yet seen
        self.known: dict[str, int] = {}   # newest incarnation of each actor this process knows
        self.gave_up: set[str] = set()
        self.sub = None
        self._sub_fd = None
        if events_address:
            self.sub = ctx.socket(zmq.SUB)
            self.sub.linger = 0
            for t in _DEATH_TOPICS:
                self.sub.subscribe(t)
            self.sub.connect(events_address)
            # Watched through its ZMQ_FD (a 0MQ socket in zmq_poll costs a syscall a pass, ~6 us
            # a round trip). Edge-triggered: it signals new messages once the socket was read to
            # EAGAIN, as `_drain_events` does (first here: an unread pipe never signals).
            self._sub_fd = self.sub.get(zmq.FD)
            self.poller.register(self._sub_fd, zmq.POLLIN)
        # Where the run's actors are (`ipc://<sock dir>/` or `tcp://<host>:`): a handle naming
        # an address elsewhere is refused, so no message can point a caller at a listener
        # outside the run (which would get the run's token with every call).
        self.actors_at = actors_at
        self.closed = False
        self.failed: BaseException | None = None  # the supervisor failed: every call fails
        self._events_seen = 0.0
        if self.sub is not None:
            self._drain_events()

    # -- sockets ------------------------------------------------------------------------
    def _check_address(self, address: str) -> None:
        at = self.actors_at
        if at is None:
            return
        rest = address[len(at):] if address.startswith(at) else None
        if not rest or "/" in rest:  # ipc: not in a folder below the run's socket folder
            raise ValueError(f"actor address {address!r} is not one of this run's ({at}...)")

    def _socket(self, address: str) -> zmq.Socket:
        s = self.socks.get(address)
        if s is None:
            self._check_address(address)
            s = self.ctx.socket(zmq.DEALER)
            s.linger = 0
            s.reconnect_ivl = 20          # ms: a restarted actor is reached quickly
            s.reconnect_ivl_max = 200
            s.maxmsgsize = 2 * self.max_message_bytes
            if address.startswith("tcp://") and self.curve:
                s.curve_secretkey = self.curve["secret"]
                s.curve_publickey = self.curve["public"]
                s.curve_serverkey = self.curve["server"]
            s.connect(address)
            self.socks[address] = s
            self.poller.register(s, zmq.POLLIN)
        return s

    # -- calls --------------------------------------------------------------------------
    def call(self, handle, method: str, args, kwargs, reply: bool):
        name, address = handle.name, handle.address
        if self.closed:
            raise RuntimeError("the runtime system of this process is closed")
        with self.lock:
            if self.sub is not None and time.monotonic() - self._events_seen > _EVENTS_FRESH_S:
                # An idle caller may hold a death notice from long ago: read it before sending,
                # so it does not fail this new call (a busy caller polls events all the time).
                self._drain_events()
            if self.failed is not None:
                return resolved(name, error=self.failed) if reply else None
            if name in self.gave_up:
                if not reply:
                    return None
                return resolved(name, error=ActorGaveUp(name))
            cid = next(self.ids)
            inc = self.known.get(name, 0)
            if handle.incarnation > inc:
                inc = self.known[name] = handle.incarnation
            header, buffers = codec.encode(_call_envelope(cid, method, args, kwargs, reply, inc))
            header = self.token + header
            sock = self._socket(address)
            if reply:
                fut = Future(cid, name, self, inc)
                self.pending[cid] = fut
            else:
                fut = None
            if buffers:
                sock.send_multipart([header, *buffers], copy=False)
            else:
                sock.send(header)
            return fut

    # -- receiving ----------------------------------------------------------------------
    def poll(self, timeout_ms: int) -> None:
        """Wait up to `timeout_ms` for replies/events and dispatch them (caller holds the lock)."""
        if self.fail_pending():
            return
        ready = _zmq_poll(self.poller.sockets, timeout_ms)  # (Poller.poll minus its wrapper)
        got_events = False
        for sock, _ in ready:
            if sock.__class__ is int:  # the events fd (the only plain fd registered)
                got_events = True
                continue
            self._take_reply(sock)  # one per wake-up: poll returns at once if more are queued
        if got_events or (not ready and self.sub is not None):
            # After replies: an answer that beat the death notice is kept. On a timeout too
            # (one cheap recv), as a safety net for the edge-triggered fd.
            self._drain_events()
        else:
            self._events_seen = time.monotonic()

    def _take_reply(self, sock: zmq.Socket) -> None:
        try:
            head = sock.recv(_NOBLOCK, copy=False)
        except zmq.Again:
            return
        frames = []
        more = head.more
        while more:  # array frames: zero-copy
            f = sock.recv(copy=False)
            frames.append(f)
            more = f.more
        try:
            env = codec.decode(head.bytes, frames)
            msg = protocol.parse(env)
        except Exception:
            return  # a garbled reply cannot be matched to a call
        fut = self.pending.pop(msg.id, None) if isinstance(msg.id, int) else None
        if fut is None:
            return  # late reply to a call already failed (actor died) or a tell
        if isinstance(msg, protocol.Reply):
            fut._value = msg.value
        elif msg.type == protocol.STALE:
            # Sent before this process knew of a restart; never run by the new incarnation.
            inc = env.get("incarnation")
            if isinstance(inc, int) and inc > self.known.get(fut.actor, 0):
                self.known[fut.actor] = inc
            fut.set_error(ActorDiedError(fut.actor, "died before the call was delivered"))
        else:
            fut.set_error(RemoteError(msg.type, msg.message, msg.traceback, fut.actor, msg.root))

    def _drain_events(self) -> None:
        self._events_seen = time.monotonic()
        batch = []
        while True:
            try:
                topic, body = self.sub.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                break
            except ValueError:
                continue
            try:
                ev = msgpack.unpackb(body, raw=False)
                batch.append((topic, ev["name"], ev))
            except Exception:
                continue
        # A death followed by giving up, read together: the pending calls fail as "gave up" (the
        # final word), not as a death that a caller would wait out.
        gave_up_now = {name for topic, name, _ in batch if topic == b"actor_gave_up"}
        for topic, name, ev in batch:
            inc = ev.get("incarnation")
            if topic in (b"actor_died", b"actor_gave_up"):
                if topic == b"actor_gave_up" or name in gave_up_now:
                    if topic == b"actor_gave_up":
                        self.gave_up.add(name)
                    error = ActorGaveUp
                    reason = "gave up (restart budget spent)"
                else:
                    error = ActorDiedError
                    reason = f"died ({ev.get('reason', 'unknown')})"
                if topic == b"actor_died" and isinstance(inc, int):
                    # calls from now on are for the next incarnation
                    self.known[name] = max(self.known.get(name, 0), inc + 1)
                self.down.add(name)
                for cid in [c for c, f in self.pending.items() if f.actor == name and
                            (not isinstance(inc, int) or f.inc <= inc)]:
                    self.pending.pop(cid).set_error(error(name, reason))
            else:  # started / restarted
                if isinstance(inc, int):
                    self.known[name] = max(self.known.get(name, 0), inc)
                self.down.discard(name)
                self.gave_up.discard(name)

    def wait_alive(self, name: str, deadline: float | None) -> None:
        """Block until `name` is known to serve again (after a death); ActorDiedError if it gave up."""
        while True:
            with self.lock:
                if self.failed is not None:  # nothing watches the actors: none comes back
                    raise self.failed
                if self.sub is not None:
                    self._drain_events()
                if name in self.gave_up:
                    raise ActorGaveUp(name)
                if name not in self.down:
                    return
                self.poll(_slice(deadline))
            if deadline is not None and time.monotonic() >= deadline:
                raise GetTimeout(f"actor {name!r} did not come back in time")

    def close(self) -> None:
        with self.lock:
            self._close_pending()
            for s in self.socks.values():
                s.close(0)
            self.socks.clear()
            if self._sub_fd is not None:
                self.poller.unregister(self._sub_fd)
                self._sub_fd = None
            if self.sub is not None:
                self.sub.close(0)


def _slice(deadline: float | None) -> int:
    if deadline is None:
        return _POLL_SLICE_MS
    return max(0, min(_POLL_SLICE_MS, int((deadline - time.monotonic()) * 1000) + 1))


# -- local mode: systems of this process by id (a `local://<id>/<name>` handle routes here) ----
local_systems: dict = {}


def call_local(handle, method: str, args, kwargs, reply: bool):
    """Run a call on a `local://` handle in the local-mode system that owns the actor."""
    system_id, _, name = handle.address[len("local://"):].partition("/")
    system = local_systems.get(system_id)
    if system is None:
        err = ActorDiedError(handle.name, "is not running (its local system is closed)")
        return resolved(handle.name, error=err) if reply else None
    return system.call(name, method, args, kwargs, reply)


# -- the process-wide client -------------------------------------------------------------
_client: Client | None = None
_client_lock = threading.Lock()


def set_client(client: Client | None) -> None:
    global _client
    with _client_lock:
        _client = client


def known_incarnation(handle) -> int:
    """The newest incarnation of `handle`'s actor known in this process (for handle encoding)."""
    c = _client
    return handle.incarnation if c is None else max(handle.incarnation, c.known.get(handle.name, 0))


def _forget_client_after_fork() -> None:
    global _client
    _client = None  # a forked child must not use its parent's sockets (no lock: just forked)


os.register_at_fork(after_in_child=_forget_client_after_fork)


def current_client():
    """This process's client, or None before `rt.init` (or in a freshly forked child)."""
    return _client


def get_client() -> Client:
    c = _client
    if c is None:  # (reset in a forked child, so no getpid() per call)
        raise RuntimeError("no fedhub runtime in this process: call rt.init(...) first (or call "
                           "from an actor)")
    return c


# -- get / wait / retry ---------------------------------------------------------------
def _result(f: Future):
    if f._error is not None:
        raise f._error
    return f._value


def _deadline(timeout: float | None) -> float | None:
    return None if timeout is None else time.monotonic() + timeout


def _wait_done(futs: list[Future], deadline: float | None, need: int) -> None:
    """Poll until at least `need` of `futs` are done or the deadline passes."""
    clients = {f._client for f in futs if f._client is not None}
    while sum(f.done() for f in futs) < need:
        remaining = None if deadline is None else deadline - time.monotonic()
        if remaining is not None and remaining <= 0:
            return
        for c in clients:  # in practice one client per process
            with c.lock:
                if sum(f.done() for f in futs) >= need:
                    return
                ms = _POLL_SLICE_MS if len(clients) > 1 else _slice(deadline)
                c.poll(ms)


def get(futures, timeout: float | None = None):
    """The value of a future, or a list of values for a list of futures.

    Raises the call's `RemoteError`, `ActorDiedError` if the actor died first, or `GetTimeout`.
    """
    if isinstance(futures, Future):
        f = futures
        c = f._client
        if c is not None and f._value is _PENDING and f._error is None:
            # The lean path (done() inlined): poll this process's own sockets.
            deadline = None if timeout is None else time.monotonic() + timeout
            lock, poll = c.lock, c.poll
            while True:
                with lock:
                    if f._value is not _PENDING or f._error is not None:
                        break
                    poll(_slice(deadline))
                if f._value is not _PENDING or f._error is not None:
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    break
            if not f.done():
                raise GetTimeout(f"call to {f.actor!r} (#{f.id}) not done after {timeout} s")
        if f._error is not None:
            raise f._error
        return f._value
    futs = list(futures)
    for f in futs:
        if not isinstance(f, Future):
            raise TypeError(f"rt.get expects Futures, got {type(f).__name__}")
    _wait_done(futs, _deadline(timeout), len(futs))
    late = [f for f in futs if not f.done()]
    if late:
        raise GetTimeout(f"{len(late)} of {len(futs)} calls not done after {timeout} s")
    return [_result(f) for f in futs]


def wait(futures: Iterable[Future], timeout: float | None = None,
         num_returns: int | None = None) -> tuple[list[Future], list[Future]]:
    """Split futures into (ready, not_ready) once `num_returns` are ready or at the timeout."""
    futs = list(futures)
    need = len(futs) if num_returns is None else num_returns
    if not 0 <= need <= len(futs):
        raise ValueError(f"num_returns={num_returns} but {len(futs)} futures were given")
    _wait_done(futs, _deadline(timeout), need)
    ready = [f for f in futs if f.done()]
    return ready, [f for f in futs if not f.done()]


def retry(make_call, timeout: float | None = None, attempts: int | None = None):
    """Run `make_call()` (returns a Future) and get it; on ActorDiedError wait for the actor's
    restart and call again. The actor's restart policy (given at spawn) decides how long: the
    re-sends end with `ActorGaveUp` once it spends its budget, or at the deadline (`timeout`
    for the whole). `attempts` caps the calls in all (None: no cap). The call may run more
    than once."""
    if attempts is not None and attempts < 1:
        raise ValueError("attempts must be >= 1 (or None)")
    deadline = _deadline(timeout)
    n = 0
    while True:
        n += 1
        fut = make_call()
        if not isinstance(fut, Future):
            raise TypeError("rt.retry(make_call): make_call must return h.method.remote(...)")
        try:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            return get(fut, timeout=left)
        except ActorGaveUp:
            raise
        except ActorDiedError:
            if attempts is not None and n >= attempts:
                raise
            if fut._client is None:
                # local mode: a restart is synchronous, so one re-send tells whether it is back
                if n >= 2 and attempts is None:
                    raise
                continue
            fut._client.wait_alive(fut.actor, deadline)



def gather(calls: Sequence[Callable[[], Future]], timeout: float | None,
           attempts: int | None = 0,
           on_retry: Callable[[int, BaseException], None] | None = None) -> list:
    """Fan out: send every call at once, then collect the replies in order.

    `calls[i]()` must send the i-th call and return its future (e.g. `lambda: h.m.remote(x)`),
    so it can be re-sent. A call whose actor died (`ActorDiedError`) is re-sent once the actor
    restarted (`retry`, with `attempts` more tries; 0: raise at once; None: as long as the
    actor's restart policy brings it back); the dead incarnation's
    reply never reached us, so nothing is counted twice. `on_retry(i, error)` is told about
    every such retry. `timeout` applies to each reply (and to each retry)."""
    c = _client
    scope = getattr(c, "broadcast", None)  # ray mode: the fan-out's shared arrays put once
    if scope is None:
        futures = [call() for call in calls]
    else:
        with scope():
            futures = [call() for call in calls]
    out = []
    for i, fut in enumerate(futures):
        try:
            out.append(get(fut, timeout=timeout))
        except ActorDiedError as exc:
            if isinstance(exc, ActorGaveUp) or (attempts is not None and attempts <= 0):
                raise
            if on_retry is not None:
                on_retry(i, exc)
            out.append(retry(calls[i], timeout=timeout, attempts=attempts))
    return out
