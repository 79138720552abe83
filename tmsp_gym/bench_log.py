"""The benchmark's episode log: one JSON line per finished episode, appended as each one ends, so a
killed run loses at most the episode it was in and the same command continues from the log.

The first line is the run's header (its config); every later line is one episode record, keyed by
(task, policy, mode, seed). A line is written, flushed and fsync'd before the next episode is
counted; a torn last line (the process killed mid-write) is cut off on opening and that episode
runs again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

EpisodeKey = tuple[str, str, str, int]  # (task, policy, mode, seed)


def episode_key(record: dict[str, Any]) -> EpisodeKey:
    """The key of an episode record or job: (task, policy, mode, seed)."""
    return (record["task"], record["policy"], record["mode"], int(record["seed"]))


def log_path_for(json_path: str | Path) -> Path:
    """The episode log beside a result JSON: ``OUT.episodes.jsonl``."""
    json_path = Path(json_path)
    return json_path.with_name(json_path.name + ".episodes.jsonl")


class EpisodeLog:
    """An append-only JSONL file of episode records behind a header line.

    Opening an existing log checks that its header equals ``header`` (a ValueError shows the keys
    that differ) and reads its records; a new log gets ``header`` as its first line.
    """

    def __init__(self, path: str | Path, header: dict[str, Any]):
        self.path = Path(path)
        header = json.loads(json.dumps(header, sort_keys=True, default=str))  # as it reads back (tuples as lists)
        self.records: list[dict[str, Any]] = []
        if self.path.exists() and self.path.stat().st_size > 0:
            self._read(header)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_bytes(b"")
            self._append_line(dict(header=header))

    def _read(self, header: dict[str, Any]) -> None:
        raw = self.path.read_bytes()
        complete = raw[: raw.rfind(b"\n") + 1]  # a last line without its newline is torn
        if len(complete) < len(raw):
            with open(self.path, "r+b") as f:
                f.truncate(len(complete))
                os.fsync(f.fileno())
        lines = complete.decode().splitlines()
        if not lines:
            raise ValueError(f"episode log {self.path} has no complete header line: delete it to start over")
        found = json.loads(lines[0]).get("header")
        if found != header:
            differ = sorted(k for k in set(found or {}) | set(header) if (found or {}).get(k) != header.get(k))
            raise ValueError(f"episode log {self.path} was written by another run (its header differs in {differ}): "
                             f"rerun with that run's options and code, give another --json, or delete {self.path} "
                             "to start over")
        for number, line in enumerate(lines[1:], start=2):
            try:
                self.records.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"episode log {self.path}: line {number} is not JSON ({e})") from e

    def _append_line(self, data: dict[str, Any]) -> None:
        with open(self.path, "ab") as f:
            f.write((json.dumps(data, sort_keys=True) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())

    def append(self, record: dict[str, Any]) -> None:
        """Write one episode record durably and keep it."""
        self._append_line(record)
        self.records.append(record)

    def finished(self, retry_errors: bool = False) -> dict[EpisodeKey, dict[str, Any]]:
        """The latest record of each episode; error records left out with ``retry_errors``."""
        latest = {episode_key(r): r for r in self.records}
        return {k: r for k, r in latest.items() if not (retry_errors and "error" in r)}
