"""What a job's caller hands it and gets back: stop requests (`StopSignal`) and the report of
each completed round (`RoundReport`). `fedhub.job.driver` takes and gives both."""

from __future__ import annotations

import dataclasses
import threading


class StopSignal:
    """Stop requests from signal handlers and UI events (e.g. the monitor's 'q').

    `request()` is safe to call from a signal handler. One request stops after the round in
    flight; two abandon it.
    """

    def __init__(self, *events: threading.Event):
        self._n = 0
        self.events = list(events)
        #: How many requests the requester has already told the user about (the driver says
        #: the rest, so each is said once).
        self.said = 0

    def request(self) -> None:
        self._n += 1

    def count(self) -> int:
        return self._n + sum(1 for e in self.events if e.is_set())

    def is_set(self) -> bool:
        return self.count() > 0


@dataclasses.dataclass
class RoundReport:
    """What `on_round` receives after each completed round."""

    round: int
    rounds_total: int
    global_row: dict
    cluster_rows: list[dict]
    events: list[dict]
