"""What happened in a flight, in one place: every event (to the list, the flight log, the
live view and the console), the supervisor's interventions, the alarms that fail a flight,
and why it was aborted."""

from __future__ import annotations

from typing import Any

from ...ui import console
from .logwriter import FlightLogWriter


class Journal:
    """The flight's events (``events``: (t [s], vehicle, what, value)), the safety
    interventions ((t, vehicle, cause): any marks the flight not completed), the alarms
    ((t, vehicle, text): an autopilot's critical STATUSTEXT or a hard touchdown) and the
    abort reason ("" if not aborted)."""

    def __init__(self, feed: Any = None) -> None:
        self.events: list[tuple[float, str, str, object]] = []
        self.interventions: list[tuple[float, str, str]] = []
        self.alarms: list[tuple[float, str, str]] = []
        self.aborted = ""
        self.writer: FlightLogWriter | None = None
        #: a live view (``studies.live.LiveFeed``: ``offer(t, rows)``, ``event(...)``, never
        #: blocking), or None
        self.feed = feed

    def event(self, t: float, vehicle: str, what: str, value: object = "") -> None:
        """Record one event at flight time ``t`` [s] everywhere it is shown."""
        self.events.append((t, vehicle, what, value))
        if self.writer is not None:
            self.writer.event(t, vehicle, what, value)
        if self.feed is not None:
            self.feed.event(t, vehicle, what, value)
        console.print(f"[{t:7.2f} s] {vehicle}: {what} {value}")

    def intervene(self, t: float, vehicle: str, cause: str) -> None:
        self.interventions.append((t, vehicle, cause))

    def alarm(self, t: float, vehicle: str, text: str) -> None:
        self.alarms.append((t, vehicle, text))

    def outcome(self, reason: str, clean: bool) -> tuple[bool, str]:
        """(completed, reason as reported): completed only when the loop ended with every
        vehicle landed (``reason``), ``clean`` (none lost or killed), no rule acted, no abort
        and no alarm; the reason names the first of what went wrong."""
        completed = (
            reason == "all vehicles landed"
            and clean
            and not self.interventions
            and not self.aborted
            and not self.alarms
        )
        if self.aborted:
            reason += f" (aborted: {self.aborted})"
        elif self.alarms:
            _, who, text = self.alarms[0]
            reason += f" (failed: {who}: {text})"
        elif self.interventions:
            _, who, cause = self.interventions[0]
            reason += f" (first safety action: {who} land, {cause})"
        return completed, reason
