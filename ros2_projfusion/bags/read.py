"""Reading a bag: :func:`open_bag` gives one interface over rosbag2, ROS 1 and MCAP bags.

* rosbag2 directories (``metadata.yaml`` + sqlite3 ``.db3`` or ``.mcap`` storage), raw ``.db3``
  / ``.mcap`` storage files inside such a directory, and ROS 1 ``.bag`` files, all through
  rosbags' ``AnyReader`` (with the ROS 2 Jazzy typestore for bags that embed no types);
* plain ``.mcap`` files (no ``metadata.yaml`` beside them) through ``mcap`` +
  ``mcap-ros2-support``.

Message types are reported in the ROS 2 form ``pkg/msg/Type`` whatever the bag's own spelling
(``pkg/Type`` in ROS 1 and some MCAP writers). Messages come in log-time order (file order on
the fallback path below) as duck-typed objects that ``conversions`` accepts.

A truncated MCAP storage (no summary / footer) is read linearly up to the cut: what precedes it
is yielded, then :class:`BagError` is raised. Every problem with a bag surfaces as
:class:`BagError` with a one-line message (never a library traceback).

Each reader turns its library's message iterator into :class:`BagMessage` objects with the
one loop :func:`_read_messages` (errors while reading or decoding, the log time of the last
message read for the error text).
"""
from __future__ import annotations

from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence, TypeVar
import warnings

from .errors import BagError, one_line
from .messages import jazzy_typestore, normalize_msgtype

__all__ = ["BagMessage", "BagReader", "open_bag", "bag_kind"]


@dataclass(frozen=True)
class BagMessage:
    """One message of a bag: topic, normalised type, log time and the decoded message."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


class BagReader:
    """An open bag (see :func:`open_bag`). Use as a context manager or call :meth:`close`.

    Attributes:
        path: what was opened.
        kind: ``"rosbag2"``, ``"rosbag1"`` or ``"mcap"`` (plain MCAP file).
        topics: ``{topic: msgtype}`` (ROS 2 spelling).
        counts: ``{topic: number of messages}`` (``None`` where the bag does not say).
        truncated: the bag has no usable index (an MCAP file cut short, or written without a
            summary); its messages are read linearly, in file order, up to the cut.
    """

    path: Path
    kind: str
    topics: dict[str, str]
    counts: dict[str, int | None]
    truncated: bool = False

    def messages(self, topics: Iterable[str]) -> Iterator[BagMessage]:  # pragma: no cover
        """Yield the messages on ``topics``, in log-time order (file order if truncated)."""
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover
        pass

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def describe(self) -> str:
        """Return ``"<kind> <path>"``, the bag as error messages name it."""
        return f"{self.kind} {self.path}"


# --------------------------------------------------------------------------- the reading loop
# The bag libraries raise a zoo of exception types for damaged files (their own reader errors,
# apsw / sqlite3 errors, struct.error, EOFError, zstd / lz4 errors, KeyError, ...): every
# Exception raised while opening or reading a bag is reported as a BagError.
_READ_ERRORS = (Exception,)

_Record = TypeVar("_Record")


def _read_messages(records: Iterator[_Record], to_message: Callable[[_Record], BagMessage],
                   read_failed: str, decode_failed: Callable[[_Record], str] | None = None,
                   before_first: str = "") -> Iterator[BagMessage]:
    """Yield ``to_message(record)`` for each record of a bag library's message iterator.

    Both formats' readers use this loop. Every failure is a one-line :class:`BagError`:

    * reading the next record: ``"{read_failed}{where}: {error}"``, ``where`` being
      ``" after {t:.3f} s"`` (``t``: log time of the last message yielded, in s) or, before
      the first message, ``before_first``;
    * ``to_message`` (decoding one record): ``"{decode_failed(record)}: {error}"``; without
      ``decode_failed``, its exceptions pass through unchanged.
    """
    last_t = None
    while True:
        try:
            record = next(records)
        except StopIteration:  # the stream ended (cleanly, also for a file without summary)
            return
        except _READ_ERRORS as exc:
            where = f" after {last_t * 1e-9:.3f} s" if last_t is not None else before_first
            raise BagError(f"{read_failed}{where}: {one_line(exc)}") from None
        if decode_failed is None:
            message = to_message(record)
        else:
            try:
                message = to_message(record)
            except _READ_ERRORS as exc:
                raise BagError(f"{decode_failed(record)}: {one_line(exc)}") from None
        last_t = message.log_time_ns
        yield message


# --------------------------------------------------------------------------- rosbags path
class _RosbagsBag(BagReader):
    """rosbag2 (directory or storage file) and ROS 1 bags through rosbags' AnyReader."""

    def __init__(self, path: Path, kind: str, default_typestore: Any = None) -> None:
        from rosbags.highlevel import AnyReader
        self.path, self.kind = path, kind
        self._errors = _READ_ERRORS
        try:
            self._reader = AnyReader([path], default_typestore=default_typestore
                                     or jazzy_typestore())
            self._reader.open()
        except self._errors as exc:
            raise BagError(f"cannot open {kind} {path}: {one_line(exc)}") from None
        self.topics, self.counts = {}, {}
        for conn in self._reader.connections:
            self.topics.setdefault(conn.topic, normalize_msgtype(conn.msgtype))
            n = getattr(conn, "msgcount", None)
            prev = self.counts.get(conn.topic)
            self.counts[conn.topic] = None if n is None else int(n) + (prev or 0)

    def messages(self, topics: Iterable[str]) -> Iterator[BagMessage]:
        wanted = set(topics)
        conns = [c for c in self._reader.connections if c.topic in wanted]
        if not conns:
            return
        yield from _read_messages(self._reader.messages(connections=conns), self._to_message,
                                  f"{self.describe()} is corrupt or truncated",
                                  decode_failed=self._decode_failed)

    def _to_message(self, record: tuple[Any, int, bytes]) -> BagMessage:
        conn, t, raw = record
        msg = self._reader.deserialize(raw, conn.msgtype)
        return BagMessage(conn.topic, normalize_msgtype(conn.msgtype), int(t), msg)

    def _decode_failed(self, record: tuple[Any, int, bytes]) -> str:
        conn, t, _ = record
        return (f"{self.describe()}: cannot decode a {conn.msgtype} message on {conn.topic} at "
                f"{t * 1e-9:.3f} s (corrupt bag?)")

    def close(self) -> None:
        with suppress(Exception):
            self._reader.close()


# --------------------------------------------------------------------------- mcap path
def _read_ros2_messages():
    with warnings.catch_warnings():  # mcap_ros2.reader warns on import (a copied docstring)
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    return read_ros2_messages


def _decoded_mcap_message(m: Any) -> BagMessage:
    """Return the :class:`BagMessage` of one ``mcap_ros2.reader.McapROS2Message``."""
    return BagMessage(m.channel.topic, normalize_msgtype(m.schema.name), int(m.log_time_ns),
                      m.ros_msg)


class _McapFiles(BagReader):
    """MCAP files with the ros2 profile through ``mcap`` + ``mcap-ros2-support``.

    Files with an index (summary) are read with ``mcap_ros2.reader.read_ros2_messages`` in log
    time order; files without one (cut short) linearly, in file order, up to the cut.
    """

    def __init__(self, files: Sequence[Path], kind: str, shown: Path) -> None:
        from mcap.reader import SeekingReader
        self.path, self.kind = shown, kind
        self._files = list(files)
        self._errors = _READ_ERRORS
        self.topics, self.counts = {}, {}
        self._indexed: dict[Path, bool] = {}
        for f in self._files:
            try:
                with open(f, "rb") as fh:
                    reader = SeekingReader(fh)
                    try:
                        summary = reader.get_summary()
                    except self._errors:
                        summary = None
                    if summary is not None and summary.chunk_indexes:
                        self._indexed[f] = True
                        stats = summary.statistics
                        counts = dict(stats.channel_message_counts) if stats else {}
                        for cid, ch in summary.channels.items():
                            schema = summary.schemas.get(ch.schema_id)
                            self.topics.setdefault(ch.topic, normalize_msgtype(
                                schema.name if schema else ""))
                            n = counts.get(cid) if stats else None
                            prev = self.counts.get(ch.topic)
                            self.counts[ch.topic] = None if n is None else n + (prev or 0)
                        continue
            except self._errors as exc:
                raise BagError(f"cannot open MCAP file {f}: {one_line(exc)}") from None
            # no usable index: scan the channels linearly (up to the cut, if any)
            self._indexed[f] = False
            self.truncated = True
            for ch, schema in self._scan_channels(f):
                self.topics.setdefault(ch.topic, normalize_msgtype(schema.name if schema else ""))
                self.counts[ch.topic] = None

    def _scan_channels(self, f: Path):
        from mcap.records import Channel, Schema
        from mcap.stream_reader import StreamReader
        schemas: dict[int, Any] = {}
        out = []
        try:
            with open(f, "rb") as fh:
                for record in StreamReader(fh, skip_magic=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        out.append((record, schemas.get(record.schema_id)))
        except self._errors as exc:
            if not out:
                raise BagError(f"cannot read MCAP file {f} (corrupt or truncated): "
                               f"{one_line(exc)}") from None
        return out

    def messages(self, topics: Iterable[str]) -> Iterator[BagMessage]:
        wanted = sorted(set(topics))
        for f in self._files:
            if self._indexed[f]:
                yield from self._indexed_messages(f, wanted)
            else:
                yield from self._linear_messages(f, wanted)

    def _indexed_messages(self, f: Path, wanted: list[str]) -> Iterator[BagMessage]:
        read_ros2_messages = _read_ros2_messages()
        yield from _read_messages(read_ros2_messages(str(f), topics=wanted, log_time_order=True),
                                  _decoded_mcap_message, f"MCAP file {f} is corrupt or truncated")

    def _linear_messages(self, f: Path, wanted: list[str]) -> Iterator[BagMessage]:
        from mcap.reader import NonSeekingReader
        from mcap_ros2.decoder import DecoderFactory
        factory = DecoderFactory()
        decoders: dict[int, Any] = {}

        def to_message(record: tuple[Any, Any, Any]) -> BagMessage:
            schema, channel, message = record
            dec = decoders.get(schema.id)
            if dec is None:
                dec = decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
            msg = dec(message.data)
            return BagMessage(channel.topic, normalize_msgtype(schema.name),
                              int(message.log_time), msg)

        def decode_failed(record: tuple[Any, Any, Any]) -> str:
            return f"MCAP file {f}: cannot decode a message on {record[1].topic}"

        with open(f, "rb") as fh:
            yield from _read_messages(
                NonSeekingReader(fh).iter_messages(wanted, log_time_order=False), to_message,
                f"MCAP file {f} is truncated or corrupt", decode_failed=decode_failed,
                before_first=" before its first message")


# --------------------------------------------------------------------------- opening
def bag_kind(path: str | Path) -> str:
    """``"rosbag2"``, ``"rosbag1"`` or ``"mcap"`` (plain MCAP file); BagError if neither."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag {p} does not exist")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "rosbag2"
        if sorted(p.glob("*.mcap")):
            return "mcap"
        raise BagError(f"{p} is a directory without metadata.yaml (not a rosbag2 bag)")
    suffix = p.suffix.lower()
    if suffix == ".bag":
        return "rosbag1"
    if suffix == ".db3":
        return "rosbag2"
    if suffix == ".mcap":
        return "rosbag2" if (p.parent / "metadata.yaml").is_file() else "mcap"
    raise BagError(f"{p}: unknown bag format {p.suffix!r}; expected a rosbag2 directory, a "
                   ".db3 or .mcap file, or a ROS 1 .bag file")


def _mcap_storage_files(path: Path) -> list[Path]:
    """List the MCAP storage files of a rosbag2 bag (directory or file), in metadata order."""
    if path.is_file():
        return [path] if path.suffix.lower() == ".mcap" else []
    import yaml
    with suppress(Exception):
        meta = yaml.safe_load((path / "metadata.yaml").read_text())
        info = meta["rosbag2_bagfile_information"]
        if str(info.get("storage_identifier", "")) == "mcap":
            return [path / f for f in info.get("relative_file_paths", [])
                    if (path / f).is_file()]
        return []
    return sorted(path.glob("*.mcap"))


def open_bag(path: str | Path, default_typestore: Any = None) -> BagReader:
    """Open a bag (see the module docstring). Raises :class:`BagError` with one line."""
    p = Path(path)
    kind = bag_kind(p)
    if kind == "mcap":
        files = [p] if p.is_file() else sorted(p.glob("*.mcap"))
        return _McapFiles(files, "mcap", p)
    try:
        return _RosbagsBag(p, kind, default_typestore)
    except BagError as first:
        # a rosbag2 MCAP storage cut short has no summary: read it linearly up to the cut
        files = _mcap_storage_files(p) if kind == "rosbag2" else []
        if not files:
            raise
        try:
            bag = _McapFiles(files, "rosbag2", p)
        except BagError:
            raise first from None
        if not bag.topics:
            raise first from None
        return bag
