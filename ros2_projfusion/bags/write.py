"""Writing a bag: :class:`BagWriter` wraps rosbags' ``rosbag2.Writer`` (MCAP or sqlite3).

The messages to write are made by the ``build_*`` helpers of :mod:`.messages`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import BagError, one_line
from .messages import jazzy_typestore

__all__ = ["STORAGE_CHOICES", "BagWriter"]

STORAGE_CHOICES = ("mcap", "sqlite3")


class BagWriter:
    """A rosbag2 bag written with rosbags (``storage``: ``"mcap"`` or ``"sqlite3"``).

    ``write(topic, msgtype, stamp_ns, msg)`` adds the connection on first use. The output
    directory must not exist (BagError otherwise).
    """

    def __init__(self, path: str | Path, storage: str = "mcap", typestore: Any = None,
                 version: int = 9) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        if storage not in STORAGE_CHOICES:
            raise BagError(f"storage {storage!r}: expected one of {', '.join(STORAGE_CHOICES)}")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"output {self.path} already exists; remove it or choose another path")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BagError(f"output folder {self.path.parent} cannot be created: {exc}") from None
        self.ts = typestore or jazzy_typestore()
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=version, storage_plugin=plugin)
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        try:
            self._writer.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises its own WriterError
            raise BagError(f"cannot create bag {self.path}: {one_line(exc)}") from None

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        """Write ``msg`` (a ``msgtype`` of ``ts``) on ``topic``, logged at ``stamp_ns`` (ns)."""
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self._writer.add_connection(topic, msgtype,
                                                                    typestore=self.ts)
        self._writer.write(conn, int(stamp_ns), self.ts.serialize_cdr(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
