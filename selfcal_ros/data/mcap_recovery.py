"""The readable part of an mcap file that was cut mid-write (a power loss while recording).

rosbags refuses such a file whole ("File end magic is invalid": the summary and footer were never written). mcap's
own stream reader reads the records in file order, decompressing each complete chunk, until the cut; this module
turns that into the small part of a rosbags Reader that `data/bags.py` uses (`connections`, `messages`, `close`),
and says how much was lost against the bag's metadata.yaml when there is one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import yaml


@dataclass(frozen=True)
class RecoveredConnection:
    """A channel of the cut file, named as rosbags names its connections."""
    id: int
    topic: str
    msgtype: str


def mcap_file(path: Path) -> Path | None:
    """The .mcap file of a bag path (the file itself, or the only .mcap in a bag folder), else None."""
    if path.is_file():
        return path if path.suffix == ".mcap" else None
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    return files[0] if len(files) == 1 else None


class RecoveredMcap:
    """Messages of the complete chunks (and loose message records) before the cut, in file order.

    Opening reads the file once for its channels; each `messages()` call streams it again (nothing is held in
    memory but one chunk)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.connections: list[RecoveredConnection] = []
        self.counts: dict[str, int] = {}          # readable messages per topic
        self.stop_reason = ""                     # why the stream ended early ("" if it did not)
        schemas: dict[int, str] = {}
        for rec in self._records():
            name = type(rec).__name__
            if name == "Schema":
                schemas[rec.id] = rec.name
            elif name == "Channel" and all(c.id != rec.id for c in self.connections):
                self.connections.append(RecoveredConnection(rec.id, rec.topic, schemas.get(rec.schema_id, "")))
            elif name == "Message":
                topic = self._topic(rec.channel_id)
                if topic is not None:
                    self.counts[topic] = self.counts.get(topic, 0) + 1
        if not self.counts:
            raise ValueError(f"no complete message before the cut ({self.stop_reason or 'empty file'})")

    def _topic(self, channel_id: int) -> str | None:
        return next((c.topic for c in self.connections if c.id == channel_id), None)

    def _records(self) -> Iterator[Any]:
        """Every record up to the first incomplete one; `stop_reason` says what ended the stream."""
        from mcap.stream_reader import StreamReader

        with open(self.path, "rb") as f:
            it = iter(StreamReader(f, emit_chunks=False).records)
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    return
                except Exception as e:  # EndOfFile mid-record, a chunk cut short, a bad CRC: the cut
                    self.stop_reason = f"{type(e).__name__}: {e}".strip(": ")
                    return
                yield rec

    def messages(self, connections: list | None = None) -> Iterator[tuple[RecoveredConnection, int, bytes]]:
        """(connection, log time ns, CDR bytes) of the readable messages on `connections` (all when None)."""
        wanted = {c.id: c for c in (connections if connections is not None else self.connections)}
        for rec in self._records():
            if type(rec).__name__ == "Message" and rec.channel_id in wanted:
                yield wanted[rec.channel_id], int(rec.log_time), bytes(rec.data)

    def open(self) -> None:
        """Already open (the rosbags Reader interface)."""

    def close(self) -> None:
        """Nothing to release (each pass opens the file itself)."""


def recorded_counts(bag: Path) -> dict[str, int] | None:
    """Messages per topic that metadata.yaml says were recorded, or None without one (or an unreadable one)."""
    meta = bag / "metadata.yaml" if bag.is_dir() else bag.parent / "metadata.yaml"
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        return {t["topic_metadata"]["name"]: int(t["message_count"]) for t in info["topics_with_message_count"]}
    except Exception:
        return None


def damage_note(bag: Path, reader: RecoveredMcap, topic: str) -> str:
    """One line for the user: the bag was cut, how many `topic` messages were read and how many were lost."""
    read = reader.counts.get(topic, 0)
    recorded = (recorded_counts(bag) or {}).get(topic)
    lost = (f"{recorded - read} of {recorded} lost" if recorded is not None and recorded >= read
            else "how many were lost is unknown (no metadata.yaml count)")
    return (f"bag {bag} was cut mid-file ({reader.stop_reason or 'no summary'}): read {read} {topic} messages from "
            f"its complete chunks, {lost}")
