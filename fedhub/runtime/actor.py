"""The actor process: import the class, construct it, serve calls in order, one at a time.

Runs in a child started by the supervisor (forkserver or spawn, never a plain fork). Besides the
serving loop (main thread) there is one heartbeat thread; it also watches the supervisor's
liveness through the multiprocessing parent sentinel and ends the process when the supervisor
is gone (even by SIGKILL): no orphans.
"""

from __future__ import annotations

import inspect
import multiprocessing
import os
import select
import signal
import socket
import sys
import threading
import time
import traceback

import msgpack
import zmq
from zmq.utils import z85

from fedhub.runtime import allocator, codec, protocol
from fedhub.runtime import client as client_mod
from fedhub.runtime.errors import CodecError, ProtocolError, root_type_of
from fedhub.runtime.handle import resolve_class

ZAP_ENDPOINT = "inproc://zeromq.zap.01"
_REJECT_EVENT_EVERY_S = 1.0  # rate limit of rejected_input events (the count is exact)
# Plain flag values; more parts are detected with `Frame.more` (see client.py).
_NOBLOCK = zmq.NOBLOCK
_SNDMORE = zmq.SNDMORE
_is_call_header = protocol.is_call_header
_authenticated = protocol.authenticated
_COPY_HEADER_BELOW = 64 * 1024  # bytes: a header frame up to this is copied out before the token check
_FRAMES_CAP = codec.MAX_FRAMES + 2  # routing id + header + array frames


def _limit_threads(n: int) -> None:
    """One compute thread per actor unless configured: many actors must not oversubscribe cores."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)


def _redirect_output(path: str | None) -> None:
    if not path:
        return
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)  # logs are the run's own
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _heartbeat(ctx: zmq.Context, spec: dict, stop: threading.Event, stop_fd: int,
               stats: dict) -> None:
    s = ctx.socket(zmq.PUSH)
    s.linger = 0
    s.sndhwm = 16
    s.connect(spec["supervisor"])
    parent = multiprocessing.parent_process()
    fds = [parent.sentinel] if parent is not None else []
    watch = [*fds, stop_fd]
    sup_pid = spec["supervisor_pid"]
    base = {"kind": "hb", "name": spec["name"], "inc": spec["incarnation"], "pid": os.getpid()}
    interval = spec["heartbeat_interval"]
    token = spec.get("token", b"")
    while not stop.is_set():
        msg = token + msgpack.packb({**base, "rejected": stats.get("rejected", 0)})
        try:
            s.send(msg, zmq.NOBLOCK)
        except zmq.Again:
            pass
        ready = select.select(watch, [], [], interval)[0]
        if stop_fd in ready:
            break
        if ready or (not fds and not _pid_alive(sup_pid)):
            os._exit(70)  # supervisor gone: leave no orphan behind
    s.close(0)


def _pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class ActorServer:
    def __init__(self, spec: dict, ctx: zmq.Context, push: zmq.Socket):
        self.spec = spec
        self.name = spec["name"]
        self.ctx = ctx
        self.push = push
        self.max_bytes = spec["max_message_bytes"]
        self.max_header = codec.header_limit(self.max_bytes)
        self.rejected = 0
        self.stats: dict = {}
        self._last_reject_event = 0.0
        self._unreported = 0
        self._last_reason = ""
        self.stopping = False
        self.obj = None
        self._sigs: dict[str, inspect.Signature | None] = {}
        self.zap = None
        self.authorized: set[bytes] = set()
        self.pid = os.getpid()
        self.incarnation = spec["incarnation"]
        self.token = spec.get("token", b"")  # the run's secret (protocol.py); b"": no check

    # -- events to the supervisor ------------------------------------------------------
    def send_sup(self, msg: dict) -> None:
        try:
            self.push.send(self.token + msgpack.packb(msg, use_bin_type=True), zmq.NOBLOCK)
        except zmq.Again:
            pass

    def reject(self, reason: str) -> None:
        """Count bad input and report it (rate-limited; `count` is the exact running total)."""
        self.rejected += 1
        self.stats["rejected"] = self.rejected
        self._unreported += 1
        self._last_reason = reason[:300]
        self.flush_rejects()

    def flush_rejects(self) -> None:
        """Emit a `rejected_input` event unless one went out in the last second (then the
        serving loop flushes the total once the second is over)."""
        now = time.monotonic()
        if self._unreported and now - self._last_reject_event >= _REJECT_EVENT_EVERY_S:
            self._last_reject_event = now
            self.send_sup({"kind": "event", "event": {
                "kind": "rejected_input", "name": self.name, "reason": self._last_reason,
                "count": self.rejected, "since_last": self._unreported}})
            self._unreported = 0

    def reject_flush_timeout_ms(self) -> int | None:
        if not self._unreported:
            return None
        left = self._last_reject_event + _REJECT_EVENT_EVERY_S - time.monotonic()
        return max(1, int(left * 1000) + 1)

    # -- sockets -----------------------------------------------------------------------
    def bind(self) -> str:
        spec = self.spec
        curve = spec.get("curve")
        self.router = r = self.ctx.socket(zmq.ROUTER)
        r.linger = 0
        r.maxmsgsize = 2 * self.max_bytes  # hard memory guard; above max_bytes we reply an error
        r.router_mandatory = False
        if curve:
            self.zap = self.ctx.socket(zmq.REP)
            self.zap.linger = 0
            self.zap.bind(ZAP_ENDPOINT)
            # ZAP hands over the client's key in binary; key files hold it in Z85.
            self.authorized = {z85.decode(k) if len(k) == 40 else k for k in curve["authorized"]}
            r.zap_domain = b"fedhub"
            r.curve_server = True
            r.curve_secretkey = curve["server_secret"]
            r.curve_publickey = curve["server_public"]
        addr = spec["address"]
        if addr.startswith("ipc://"):
            try:
                os.unlink(addr[len("ipc://"):])  # stale socket file of a dead incarnation
            except FileNotFoundError:
                pass
        r.bind(addr)
        return r.last_endpoint.decode()

    def answer_zap(self) -> None:
        frames = self.zap.recv_multipart()
        version, rid, _domain, address, _identity, mechanism = frames[:6]
        creds = frames[6:]
        ok = mechanism == b"CURVE" and len(creds) == 1 and creds[0] in self.authorized
        if not ok:
            self.reject(f"unauthenticated {mechanism.decode(errors='replace')} client from "
                        f"{address.decode(errors='replace')}")
        self.zap.send_multipart([version, rid, b"200" if ok else b"400",
                                 b"OK" if ok else b"not authorized", b"", b""])

    def reply_error(self, ident, mid, type_name: str, message: str, tb: str = "",
                    root: str = "") -> None:
        hdr, _ = codec.encode(protocol.ErrorReply(mid, type_name, message, tb, root).to_wire())
        self.router.send_multipart([ident, hdr])

    # -- serving -----------------------------------------------------------------------
    def handle(self, frames: list) -> None:
        ident = frames[0]
        # Bounded before any decoding: the run's token, frame count, sizes, envelope prefix.
        if not self._admit(frames):
            return
        head = frames[1]
        if len(frames) >= _FRAMES_CAP:
            self.reject(f"message of more than {codec.MAX_FRAMES} array frames")
            self.reply_error(ident, None, "MessageTooLarge",
                             f"more than {codec.MAX_FRAMES} array frames")
            return
        size = len(head) if len(frames) == 2 else sum(len(f) for f in frames[1:])
        if size > self.max_bytes or len(head) > self.max_header:
            what = (f"message of {size} bytes exceeds max_message_bytes={self.max_bytes}"
                    if size > self.max_bytes else f"header of {len(head)} bytes exceeds "
                    f"{self.max_header} (max_message_bytes/{codec.HEADER_AMPLIFICATION})")
            self.reject(what)
            self.reply_error(ident, None, "MessageTooLarge", what)
            return
        if not isinstance(head, bytes):
            head = frames[1] = bytes(head)  # within max_header: small
        if not _is_call_header(head):
            self.reject("envelope does not start with v and kind='call'")
            self.reply_error(ident, None, "ProtocolError", "an actor accepts only calls: the "
                             f"header must start with v={protocol.VERSION}, kind='call'")
            return
        env = None
        try:
            env = codec.decode(frames[1], frames[2:])
            msg = protocol.parse(env)
            if not isinstance(msg, protocol.Call):
                raise ProtocolError(f"an actor accepts calls only, got {env.get('kind')!r}")
        except (CodecError, ProtocolError) as exc:
            mid = env.get("id") if isinstance(env, dict) else None  # answer it if we can
            self.reject(f"{type(exc).__name__}: {exc}")
            self.reply_error(ident, mid if isinstance(mid, int) else None, type(exc).__name__,
                             str(exc))
            return
        mid = msg.id
        if msg.inc < self.incarnation:
            if msg.reply:
                hdr, _ = codec.encode({**protocol.ErrorReply(
                    mid, protocol.STALE, f"call for incarnation {msg.inc}, this is "
                    f"{self.incarnation}").to_wire(), "incarnation": self.incarnation})
                self.router.send_multipart([ident, hdr])
            return
        fn = None
        if not msg.method.startswith("_"):
            fn = getattr(self.obj, msg.method, None)
        if fn is None or not callable(fn):
            self.reject(f"unknown method {msg.method!r}")
            if msg.reply:
                self.reply_error(ident, mid, "AttributeError",
                                 f"{type(self.obj).__qualname__} has no public method "
                                 f"{msg.method!r}")
            return
        try:
            value = fn(*msg.args, **msg.kwargs)
        except Exception as exc:
            if isinstance(exc, TypeError) and self._bad_args(msg):
                self.reject(f"wrong arguments for {msg.method}: {exc}")
            if not msg.reply:
                traceback.print_exc()
                return
            self.reply_error(ident, mid, type(exc).__name__, str(exc), traceback.format_exc(),
                             root_type_of(exc))
            return
        if not msg.reply:
            return
        try:
            hdr, bufs = codec.encode(protocol.reply_envelope(mid, value))
        except CodecError as exc:
            self.reply_error(ident, mid, "CodecError", f"result of {msg.method}: {exc}")
            return
        router = self.router
        if bufs:
            router.send_multipart([ident, hdr, *bufs], copy=False)
        else:
            router.send(ident, _SNDMORE)
            router.send(hdr)

    def _admit(self, frames: list) -> bool:
        """Has the message a header that carries the run's token? It is then stripped off the
        header; a call without it (a process that merely can open the socket) is refused before
        anything is decoded, and counted."""
        if len(frames) < 2:
            self.reject("message without a header frame")
            return False
        head = frames[1]
        # A large header is compared in place (an outsider's 2 GB frame is never copied); a
        # small one, the common call, is cheaper copied out at once.
        buf = (head.buffer if len(head) > _COPY_HEADER_BELOW else head.bytes) \
            if hasattr(head, "buffer") else head
        token = self.token
        if token and not _authenticated(buf, token):
            self.reject("call without this run's token (not from the run)")
            self.reply_error(frames[0], None, protocol.UNAUTHENTICATED,
                             "this actor serves only its own run (call without the run's token)")
            return False
        # The header without the token, still a view: copied out (`handle`) only once its size
        # is known to be within the limit.
        frames[1] = buf[len(token):] if token else buf
        return True

    def _bad_args(self, msg: protocol.Call) -> bool:
        """Did the TypeError come from calling with wrong arguments (not from inside)?"""
        if msg.method not in self._sigs:
            try:
                self._sigs[msg.method] = inspect.signature(getattr(self.obj, msg.method))
            except (TypeError, ValueError):
                self._sigs[msg.method] = None
        sig = self._sigs[msg.method]
        if sig is None:
            return False
        try:
            sig.bind(*msg.args, **msg.kwargs)
        except TypeError:
            return True
        return False

    def serve(self, wake_fd: int) -> None:
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(wake_fd, zmq.POLLIN)
        if self.zap is not None:
            poller.register(self.zap, zmq.POLLIN)
        router = self.router
        items = poller.sockets  # zmq_poll on them directly: Poller.poll minus its wrapper
        handle = self.handle
        while not self.stopping:
            unreported = self._unreported
            ready = zmq.zmq_poll(items, self.reject_flush_timeout_ms() if unreported else -1)
            if unreported:
                self.flush_rejects()
            if len(ready) != 1 or ready[0][0] is not router:  # not just a call: the rare path
                ready = dict(ready)
                if wake_fd in ready:
                    try:
                        os.read(wake_fd, 512)
                    except BlockingIOError:
                        pass
                if self.zap is not None and self.zap in ready:
                    self.answer_zap()
                if router not in ready:
                    continue
            # One message per wake-up: poll returns at once if more wait.
            try:
                ident = router.recv(_NOBLOCK)
                head = router.recv(copy=False)
            except zmq.Again:
                continue
            except zmq.ZMQError:  # a routing id without a body: nothing to answer
                continue
            frames = [ident, head]  # identity, header (copied out once admitted: `_admit`)
            more = head.more
            while more:  # array frames: zero-copy; past the cap drained, not kept
                f = router.recv(copy=False)
                if len(frames) < _FRAMES_CAP:
                    frames.append(f)
                more = f.more
            handle(frames)


def child_main(spec_bytes: bytes) -> None:
    """Entry point of an actor process (target of multiprocessing.Process)."""
    spec = msgpack.unpackb(spec_bytes, raw=False)
    os.umask(0o077)  # what an actor writes (logs, state, its output) is the run's alone
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the supervisor's to handle
    _redirect_output(spec.get("log"))
    _limit_threads(spec["threads"])
    allocator.tune(spec.get("allocator", "reuse"))
    ctx = zmq.Context()
    stop_hb = threading.Event()
    stop_r, stop_w = os.pipe()
    stats: dict = {}
    hb = threading.Thread(target=_heartbeat, args=(ctx, spec, stop_hb, stop_r, stats),
                          name="fedhub-heartbeat", daemon=True)
    hb.start()
    push = ctx.socket(zmq.PUSH)
    push.linger = 2000
    push.connect(spec["supervisor"])
    server = ActorServer(spec, ctx, push)
    server.stats = stats
    base = {"name": spec["name"], "inc": spec["incarnation"], "pid": os.getpid()}

    global _current
    _current = server

    def fail(stage: str) -> None:
        client_mod.get_client().close()
        server.send_sup({**base, "kind": "start_failed", "stage": stage,
                         "error": "".join(traceback.format_exception_only(*sys.exc_info()[:2])),
                         "traceback": traceback.format_exc()})
        push.close()
        stop_hb.set()
        os.write(stop_w, b"x")
        hb.join(timeout=5)
        ctx.term()
        sys.exit(3)

    # Calls made from inside this actor (to other actors) use this process's own client.
    client_mod.set_client(client_mod.Client(ctx, spec["events"], spec.get("client_curve"),
                                            spec["max_message_bytes"], spec.get("token", b""),
                                            spec.get("actors_at")))
    try:
        cls = resolve_class(spec["cls"])
    except Exception:
        fail("import")
    try:
        args = codec.decode(spec["args"][0], spec["args"][1:])
        server.obj = cls(*args[0], **args[1])
        hook = spec.get("on_restart")
        if spec["incarnation"] > 0 and hook:
            getattr(server.obj, hook)(spec["restarts"])
    except Exception:
        fail("constructor")
    try:
        address = server.bind()
    except Exception:
        fail("bind")

    r, w = socket.socketpair()
    r.setblocking(False)
    w.setblocking(False)
    signal.set_wakeup_fd(w.fileno())

    def on_term(signum, frame):
        server.stopping = True

    signal.signal(signal.SIGTERM, on_term)
    server.send_sup({**base, "kind": "ready", "address": address})
    try:
        server.serve(r.fileno())
    finally:
        client_mod.get_client().close()
        server.router.close(0)
        if server.zap is not None:
            server.zap.close(0)
        stop_hb.set()
        os.write(stop_w, b"x")
        push.close()
        hb.join(timeout=5)
        ctx.term()


_current: ActorServer | None = None


def emit_from_actor(kind: str, fields: dict) -> bool:
    """Send an application event to the supervisor if this process is an actor (main thread)."""
    server = _current
    if server is None or server.pid != os.getpid():
        return False
    server.send_sup({"kind": "event", "event": {"kind": kind, "actor": server.name, **fields}})
    return True
