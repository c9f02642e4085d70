"""A reader of Server-Sent Events (the WHATWG ``text/event-stream`` format) over lines."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Event:
    """One event of a run's stream (``GET /v1/runs/{id}/events``)."""

    event: str
    """``snapshot`` (the whole run, first), ``state``, ``progress``, or a kind newer than this
    client (passed on as it comes)."""
    data: Any
    """The payload, decoded from JSON (the raw text if it is not JSON)."""
    id: str | None = None
    """The event's id in the run's log; the stream resumes after it."""

    @property
    def state(self) -> str | None:
        """The run's state this event carries, if it carries one."""
        if isinstance(self.data, dict):
            value = self.data.get("state")
            return value if isinstance(value, str) else None
        return None


def parse_events(lines: Iterable[str]) -> Iterator[Event]:
    """Events from the lines of a stream (line ends already removed).

    Comments (keep-alives) are skipped; an event is dispatched at its blank line, so an event cut
    off by a dropped connection is never yielded half-read.
    """
    name = ""
    data: list[str] = []
    event_id: str | None = None
    for line in lines:
        if line == "":
            if data:
                text = "\n".join(data)
                try:
                    payload: Any = json.loads(text)
                except ValueError:
                    payload = text
                yield Event(event=name or "message", data=payload, id=event_id)
            name, data, event_id = "", [], None
            continue
        if line.startswith(":"):
            continue
        field, _, value = line.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if field == "event":
            name = value
        elif field == "data":
            data.append(value)
        elif field == "id" and "\0" not in value:
            event_id = value
        # `retry` and unknown fields change nothing this client does.
