"""A session's ledger (``session.json``): what happened, as an append-only list of entries,
and the head, what the session stands at.

Every command that changes the session appends entries and never edits one: ``record`` (a
logged trial: its log, alignment, metrics, the gates' decisions on the input learned from
it), ``reject`` and ``accept`` (a trial taken out of learning, or back in), ``refusal`` (a
gate refused the next input), ``extend`` (more trials planned), ``end`` (the operator ended
the session: aborted or failed). Each entry has a ``uid`` and the UTC ``time``, as lab data
frameworks such as Bluesky keep their documents. Which trials are accepted is replayed
from the entries; the head holds the plan (``planned``: accepted trials wanted), the
``pending`` input (the file the session wrote and its SHA-256), the standing ``refused``
decision, and the ``status`` with its ``reason``: ``open``, ``completed`` (the planned trials
accepted), ``aborted`` or ``failed``.

A ledger written by an earlier version (a ``trials`` list whose entries were edited in
place) is read as the entries it stands for.
"""

from __future__ import annotations

import copy
import datetime as dt
import uuid
from pathlib import Path

from ..errors import EnvironmentFailure

KINDS = ("record", "reject", "accept", "refusal", "extend", "end")
ENDED = ("aborted", "failed")
# what a record entry must carry (checked before it is used), and its alignment record
RECORD = ("trial", "input", "input_sha256", "log", "log_sha256", "metrics", "alignment",
          "gates", "note", "recorded_at", "basis")
ALIGNMENT = ("t0", "alignment", "resampling")


def now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")


class Ledger:
    """The ledger as data: ``head`` (planned, pending, refused, status, reason) and
    ``entries``; :attr:`trials` replays them."""

    def __init__(self, head: dict, entries: list[dict]):
        self.head = head
        self.entries = entries

    # --- making and reading -----------------------------------------------------------------
    @classmethod
    def new(cls, planned: int, pending: dict, schema_version: int) -> Ledger:
        return cls({"schema_version": schema_version, "planned": planned, "pending": pending,
                    "refused": None, "status": "open", "reason": "", "created": now()}, [])

    @classmethod
    def from_dict(cls, data: dict, where: Path) -> Ledger:
        """The ledger of ``session.json``'s data; :class:`EnvironmentFailure` naming
        ``where`` for one that is not of a ledger's shape."""
        if not isinstance(data, dict):
            raise EnvironmentFailure(f"{where}: damaged (not a JSON object)")
        data = copy.deepcopy(data)
        if "entries" not in data and isinstance(data.get("trials"), list):
            data = _from_trials(data)
        problem = _problem(data)
        if problem:
            raise EnvironmentFailure(f"{where}: damaged ({problem})")
        entries = data.pop("entries")
        data.setdefault("status", "open")
        data.setdefault("reason", "")
        return cls(data, entries)

    def to_dict(self) -> dict:
        return self.head | {"entries": self.entries}

    def view(self) -> dict:
        """The head with ``trials`` replayed: what the commands, the CLI and analysis read."""
        return copy.deepcopy(self.head) | {"trials": self.trials,
                                           "entries": copy.deepcopy(self.entries)}

    # --- the entries ------------------------------------------------------------------------
    def append(self, kind: str, **fields) -> dict:
        assert kind in KINDS, kind
        entry = {"uid": uuid.uuid4().hex, "time": now(), "kind": kind} | fields
        self.entries.append(entry)
        self.head["updated"] = entry["time"]
        return entry

    @property
    def records(self) -> list[dict]:
        return [e for e in self.entries if e["kind"] == "record"]

    @property
    def trials(self) -> list[dict]:
        """Each recorded trial with ``accepted`` and ``rejected_why`` as the rejects and
        accepts after it left them (copies: the entries are never edited)."""
        state: dict[int, tuple[bool, str]] = {}
        for e in self.entries:
            if e["kind"] == "record":
                state[e["trial"]] = (bool(e.get("accepted", True)), e.get("rejected_why", ""))
            elif e["kind"] == "reject":
                state[e["trial"]] = (False, e["why"])
            elif e["kind"] == "accept":
                state[e["trial"]] = (True, "")
        out = []
        for e in self.records:
            t = copy.deepcopy(e)
            t["accepted"], t["rejected_why"] = state[e["trial"]]
            out.append(t)
        return out

    def trial(self, number: int) -> dict | None:
        return next((t for t in self.trials if t["trial"] == number), None)

    def accepted(self) -> list[dict]:
        return [t for t in self.trials if t["accepted"]]

    def last_accepted(self) -> dict | None:
        accepted = self.accepted()
        return accepted[-1] if accepted else None

    def next_trial(self) -> int:
        """The number the next recorded trial takes."""
        return len(self.records)

    # --- the head ---------------------------------------------------------------------------
    @property
    def planned(self) -> int:
        return int(self.head["planned"])

    @property
    def pending(self) -> dict | None:
        return self.head["pending"]

    @property
    def status(self) -> str:
        return self.head["status"]

    @property
    def ended(self) -> bool:
        return self.head["status"] in ENDED

    @property
    def complete(self) -> bool:
        return len(self.accepted()) >= self.planned

    def describe(self) -> str:
        """The status a run directory's meta.json shows."""
        if self.ended:
            return self.status
        pending = self.pending
        return "completed" if pending is None else f"waiting for trial {pending['trial']}"


def _problem(data: dict) -> str:
    """What is wrong with a ledger's shape, or ''."""
    for key, kind in (("planned", int), ("entries", list), ("pending", (dict, type(None))),
                      ("refused", (dict, type(None)))):
        if key not in data:
            return f"no '{key}'"
        if not isinstance(data[key], kind) or isinstance(data[key], bool):
            return f"'{key}' is {type(data[key]).__name__}"
    for entry in data["entries"]:
        if not isinstance(entry, dict) or entry.get("kind") not in KINDS:
            return "an entry is not a ledger entry"
        if entry["kind"] == "record":
            what = f"trial {entry.get('trial', '?')}'s entry"
            missing = [k for k in RECORD if k not in entry]
            if missing:
                return f"{what} is incomplete: no {', '.join(missing)}"
            metrics, alignment = entry["metrics"], entry["alignment"]
            if not isinstance(entry["trial"], int) or isinstance(entry["trial"], bool):
                return f"{what}: its trial number is not a whole number"
            if not isinstance(metrics, dict) or not all(
                    isinstance(metrics.get(k), int | float) for k in ("max_error", "rms_error")):
                return f"{what}: its metrics are not numbers (max_error, rms_error)"
            if not isinstance(alignment, dict) or any(k not in alignment for k in ALIGNMENT):
                return f"{what}: its alignment record is incomplete"
            if not isinstance(entry["gates"], list) or not all(
                    isinstance(g, dict) and "text" in g for g in entry["gates"]):
                return f"{what}: its gates' decisions are damaged"
        elif entry["kind"] in ("reject", "accept") and not isinstance(entry.get("trial"), int):
            return f"a {entry['kind']} entry names no trial"
    pending = data["pending"]
    if pending is not None and not isinstance(pending.get("input"), str):
        return "the pending input is not named"
    return ""


def _from_trials(data: dict) -> dict:
    """An earlier version's ledger (trials edited in place) as entries."""
    entries = []
    for t in data.pop("trials"):
        if not isinstance(t, dict):
            entries.append(t)                         # left for _problem to name
            continue
        accepted, why = t.get("accepted", True), t.get("rejected_why", "")
        record = {k: v for k, v in t.items() if k not in ("accepted", "rejected_why")}
        entries.append({"uid": uuid.uuid4().hex, "time": t.get("recorded_at", ""),
                        "kind": "record"} | record)
        if not accepted:
            entries.append({"uid": uuid.uuid4().hex, "time": t.get("recorded_at", ""),
                            "kind": "reject", "trial": t.get("trial"), "why": why})
    return data | {"entries": entries}
