"""The supervisor thread of process mode (a part of `ProcessSystem`, kept in its own file):
deaths by the process sentinel, liveness (heartbeats, /proc CPU progress, the supervisor's own
stalls), restarts by policy, the supervisor channel (the run's token checked on every message),
and the rule that this thread never dies silently (an exception ends the job)."""

from __future__ import annotations

import signal
import time
import traceback

import msgpack
import zmq

from fedhub.runtime import protocol, runlog
from fedhub.runtime.errors import SupervisorError
from fedhub.runtime.procs import kill_pid, proc_state
from fedhub.runtime.system import ActorRecord

#: Messages the supervisor thread takes off its socket in one pass before it looks at deaths
#: and liveness again.
MESSAGES_PER_PASS = 256
#: The largest message the supervisor's socket accepts (libzmq drops the connection of a peer
#: that sends more, before anything is read): events, heartbeats and start-up reports are
#: small, a start failure's traceback the largest.
MAX_MESSAGE_BYTES = 1 << 20


def describe_exit(code: int | None) -> str:
    if code is None:
        return "exited"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class Supervision:
    """The supervisor thread's methods of `ProcessSystem` (which holds the state they use)."""

    # -- the supervisor thread ---------------------------------------------------------
    def _supervise(self) -> None:
        """The supervisor thread. It must never die silently: if anything in it raises (e.g. the
        run dir's disk is full), the job is ended: every pending and later call fails with a
        `SupervisorError` naming the cause, so the driver stops with that message."""
        try:
            self._supervise_loop()
        except BaseException as exc:
            self._failed(exc)

    def _failed(self, exc: BaseException) -> None:
        msg = f"the supervisor thread failed: {type(exc).__name__}: {exc}"
        self.failure = msg
        traceback.print_exception(exc)
        try:
            self.log.event("supervisor_failed", error=msg)  # may fail too (disk full)
        except Exception:
            pass
        self.client.fail_all(SupervisorError(msg))

    failure: str | None = None

    def _supervise_loop(self) -> None:
        poller = zmq.Poller()
        poller.register(self._pull, zmq.POLLIN)
        poller.register(self._wake_r.fileno(), zmq.POLLIN)
        watched: dict[int, ActorRecord] = {}
        tick = max(0.01, min(0.25, self.heartbeat_interval / 2))
        # A pass that comes later than this after the previous one means this thread itself was
        # stalled (the process stopped, descheduled, the GIL held elsewhere): what it did not
        # watch it must not judge (`_on_own_stall`).
        stall_after = tick + 1.5 * self.heartbeat_interval
        last_table = last_liveness = 0.0
        last_pass = time.monotonic()
        seen_procs = -1
        # Work over all actors happens only when a process started (the sentinels to watch) or
        # once per tick (liveness), never per message: with N actors beating every interval the
        # loop wakes ~N times as often, so per-message O(N) work grew as N² (docs/scale.md).
        while True:
            if seen_procs != self._procs_started:
                seen_procs = self._procs_started
                with self._lock:
                    # Not `proc.exitcode`: reading it here could consume the exit status and the
                    # death would go unhandled; a sentinel stays readable until `_on_exit`.
                    want = {r.proc.sentinel: r for r in self._records.values()
                            if r.proc is not None and not r.exited}
                for fd in list(watched):
                    if fd not in want or want[fd] is not watched[fd]:
                        poller.unregister(fd)
                        del watched[fd]
                for fd, r in want.items():
                    if fd not in watched:
                        poller.register(fd, zmq.POLLIN)
                        watched[fd] = r
            ready = poller.poll(int(tick * 1000))
            now = time.monotonic()
            if now - last_pass > stall_after:
                self._on_own_stall(now, now - last_pass)
            stop = False
            for sock, _ in ready:
                if sock is self._pull:
                    # At most a batch a pass: a flood of messages (anyone's: unauthenticated
                    # ones are refused one by one) must not keep the deaths and the liveness
                    # check below waiting.
                    for _ in range(MESSAGES_PER_PASS):
                        if not self._pull.get(zmq.EVENTS) & zmq.POLLIN:
                            break
                        self._on_message(self._pull.recv(copy=False).buffer)
                elif sock == self._wake_r.fileno():
                    try:
                        stop = b"q" in self._wake_r.recv(4096)
                    except BlockingIOError:
                        pass
                else:
                    rec = watched.pop(sock)
                    poller.unregister(sock)
                    self._on_exit(rec)
            with self._lock:
                evs, self._pending_events = self._pending_events, []
            for ev in evs:
                self._publish(ev)
            if time.monotonic() - last_liveness >= tick:
                last_liveness = time.monotonic()
                self._check_liveness()
                self._flush_sup_rejects()
            now = last_pass = time.monotonic()
            if self._table_dirty and (now - last_table >= 1.0 or self._state_changed):
                self._table_dirty = self._state_changed = False
                last_table = now
                self._write_table()
            if stop:
                return

    _state_changed = False
    _procs_started = 0  # bumped by `_start`: the set of sentinels to watch changed

    def _on_message(self, raw: bytes) -> None:
        token = self.token
        if token:
            if not protocol.authenticated(raw, token):
                self._reject_sup("supervisor message without this run's token")
                return
            raw = raw[len(token):]
        try:
            msg = msgpack.unpackb(raw, raw=False)
            kind, name = msg["kind"], msg.get("name")
        except Exception:
            self._reject_sup("undecodable supervisor message")
            return
        try:
            self._dispatch(kind, name, msg)
        except (TypeError, ValueError, KeyError, AttributeError):
            self._reject_sup(f"malformed supervisor message of kind {str(kind)[:40]!r}")

    def _dispatch(self, kind, name, msg: dict) -> None:
        """One authenticated message (an event, a heartbeat, `ready`, `start_failed`); a field of
        the wrong type raises (TypeError, ValueError, KeyError) and the message is refused."""
        if kind == "event":
            try:
                k, ev = runlog.actor_event(msg["event"])
            except ValueError as exc:
                self._reject_sup(str(exc))
                return
            if k == "rejected_input":
                count = int(ev.get("count", 0))
                if ev.get("name") not in self._records:
                    raise ValueError("rejected_input names no actor of the run")
                self._records[ev["name"]].rejected = count
                self._table_dirty = True
            self._event(k, **ev)
            return
        rec = self._records.get(name) if isinstance(name, str) else None
        if rec is None or msg.get("inc") != rec.incarnation:
            return
        if kind == "hb":
            rejected = int(msg.get("rejected", 0))
            rec.last_seen = time.monotonic()
            rec.cpu_seen = rec.busy_since = None
            rec.last_heartbeat = time.time()
            rec.rejected = max(rec.rejected, rejected)
            self._table_dirty = True
        elif kind == "ready":
            if not isinstance(msg["address"], str):
                raise TypeError("an address is a string")
            with self._lock:
                if self._closing:
                    return
                rec.address = msg["address"]
                rec.last_seen = time.monotonic()
                rec.cpu_seen = rec.busy_since = None
                rec.last_heartbeat = time.time()
                restarted = rec.state == "restarting"
                rec.state = "alive"
                self._mark_changed()
            if restarted:
                self._event("actor_restarted", name=name, pid=rec.pid, incarnation=rec.incarnation,
                            restarts=rec.restarts,
                            downtime_s=round(time.monotonic() - (rec.died_at or 0), 4))
            else:
                self._event("actor_started", name=name, pid=rec.pid, incarnation=0)
            rec.ready.set()
        elif kind == "start_failed":
            rec.start_error = f"{msg.get('stage')}: {str(msg.get('error', '')).strip()}\n" \
                              f"{msg.get('traceback', '')}"

    def _reject_sup(self, reason: str) -> None:
        """Count a message on the supervisor channel that is not from the run or not well formed
        (one `rejected_input` event a second at most, with the exact running count; the loop
        reports the rest once the second is over: `_flush_sup_rejects`)."""
        self._sup_rejected += 1
        self._sup_reject_reason = reason
        self._flush_sup_rejects()

    def _flush_sup_rejects(self) -> None:
        now = time.monotonic()
        if self._sup_rejected > self._sup_reject_told and now - self._sup_reject_reported >= 1.0:
            self._sup_reject_reported = now
            self._event("rejected_input", name="supervisor", reason=self._sup_reject_reason,
                        count=self._sup_rejected,
                        since_last=self._sup_rejected - self._sup_reject_told)
            self._sup_reject_told = self._sup_rejected

    def _mark_changed(self) -> None:
        self._table_dirty = self._state_changed = True

    def _on_exit(self, rec: ActorRecord) -> None:
        died_at = time.monotonic()
        rec.exited = True
        rec.proc.join(timeout=1.0)
        code = rec.proc.exitcode
        kill_pid(rec.pid)  # the sentinel may also fire if only the forkserver died
        with self._lock:
            self._mark_changed()
            if self._closing:
                rec.state = "stopped"
                return
            reason = rec.kill_reason or describe_exit(code)
            if rec.start_error:
                reason += f" during start ({rec.start_error.splitlines()[0]})"
            rec.kill_reason = None
            first_start = rec.state == "starting"
        self._event("actor_died", name=rec.name, pid=rec.pid, incarnation=rec.incarnation,
                    reason=reason, exitcode=code)
        with self._lock:
            if first_start:  # spawn() reports it; no restarts of an actor that never served
                if not rec.start_error:
                    rec.start_error = f"its process {reason} before it was ready"
                rec.state = "dead"
                rec.ready.set()
                return
            if self._closing:
                rec.state = "stopped"
                return
            rec.died_at = died_at
            why = self._give_up_reason(rec, died_at)
            if why is None:
                try:
                    self._start(rec)
                    return
                except Exception as exc:
                    why = f"restart failed: {exc}"
            rec.state = "gave_up"
        self._event("actor_gave_up", name=rec.name, restarts=rec.restarts, reason=why,
                    died=reason)

    def _on_own_stall(self, now: float, stalled: float) -> None:
        """After a stall of the supervisor's own, every judgement starts afresh: silence and CPU
        progress are measured again from now, so an actor is killed only after a whole liveness
        window the supervisor really watched (a frozen one still is, once that window passed)."""
        with self._lock:
            self._watch_from = now
            for rec in self._records.values():
                rec.cpu_seen = rec.busy_since = None
        self._event("supervisor_stalled", stalled_s=round(stalled, 3))

    _watch_from = 0.0

    def _check_liveness(self) -> None:
        now = time.monotonic()
        limit = self.heartbeat_interval * self.heartbeat_liveness
        late = 1.5 * self.heartbeat_interval  # a beat is late: sample progress from here on
        busy = []
        with self._lock:
            if self._closing:
                return
            for rec in self._records.values():
                if rec.proc is None or rec.exited or rec.kill_reason:
                    continue
                if rec.state in ("starting", "restarting"):
                    limit = (rec.start_budget if rec.incarnation == 0 and rec.start_budget
                             else self.start_timeout)
                    if now - rec.started_at > limit:
                        rec.kill_reason = (f"no ready signal within "
                                           f"start_timeout={self.start_timeout}s")
                        kill_pid(rec.pid)
                    continue
                silent = now - max(rec.last_seen, rec.progress_at, self._watch_from)
                if rec.state != "alive" or silent <= late:
                    continue
                state, cpu = proc_state(rec.pid)
                if state in ("T", "t"):
                    if silent > limit:
                        rec.kill_reason = (f"stopped (process state {state}) and silent for "
                                           f"{silent:.2f} s (> {limit:.2f} s)")
                        kill_pid(rec.pid)
                    continue
                if cpu is not None and rec.cpu_seen is not None and cpu > rec.cpu_seen:
                    # Silent but computing (e.g. a C call holding the GIL): progress, not a hang.
                    if rec.busy_since is None:
                        rec.busy_since = now
                        busy.append((rec.name, rec.pid, round(silent, 3)))
                    rec.progress_at = now
                rec.cpu_seen = cpu
                if silent > limit:
                    rec.kill_reason = (f"no heartbeat and no CPU progress for {silent:.2f} s "
                                       f"(> {limit:.2f} s: stopped or hung)")
                    kill_pid(rec.pid)
        for name, pid, silent in busy:
            self._event("actor_busy", name=name, pid=pid, silent_s=silent)
