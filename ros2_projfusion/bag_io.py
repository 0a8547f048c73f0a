"""Reading and writing the bags of the offline tools (``replay``, ``make_bag``); no ROS install.

Reading (:func:`open_bag`) gives one interface over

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

Writing: :class:`BagWriter` wraps rosbags' ``rosbag2.Writer`` (MCAP by default, sqlite3 on
request) and the ``build_*`` helpers make the messages of the calibration node's inputs from
numpy arrays.

Ground truth: :class:`StaticTfBuffer` keeps the ``/tf_static`` transforms of a bag and answers
``T_target_source`` for any two frames of the tree (direct, inverse or chained).
"""
from __future__ import annotations

from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence
import warnings

import numpy as np

from .conversions import (make_pointcloud2_dict, matrix_to_transform_fields, rgb_to_image_fields,
                          stamp_from_ns, transform_to_matrix)

__all__ = [
    "BagError", "BagMessage", "BagReader", "open_bag", "normalize_msgtype", "bag_kind",
    "IMAGE", "COMPRESSED_IMAGE", "CAMERA_INFO", "POINTCLOUD2", "TF_MESSAGE",
    "STORAGE_CHOICES", "BagWriter", "jazzy_typestore", "build_header", "build_image",
    "build_camera_info", "build_pointcloud2", "build_tf_message", "StaticTfBuffer",
]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

STORAGE_CHOICES = ("mcap", "sqlite3")


class BagError(Exception):
    """A bag that cannot be read (missing, corrupt, truncated, unknown format). One line."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def normalize_msgtype(name: str) -> str:
    """``sensor_msgs/Image`` → ``sensor_msgs/msg/Image`` (ROS 2 names are kept)."""
    name = str(name or "").strip()
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def jazzy_typestore():
    """Return the rosbags typestore of ROS 2 Jazzy's standard messages."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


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
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover
        pass

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def describe(self) -> str:
        return f"{self.kind} {self.path}"


# --------------------------------------------------------------------------- rosbags path
# The bag libraries raise a zoo of exception types for damaged files (their own reader errors,
# apsw / sqlite3 errors, struct.error, EOFError, zstd / lz4 errors, KeyError, ...): every
# Exception raised while opening or reading a bag is reported as a BagError.
_READ_ERRORS = (Exception,)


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
            raise BagError(f"cannot open {kind} {path}: {_one_line(exc)}") from None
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
        it = self._reader.messages(connections=conns)
        last_t = None
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except self._errors as exc:
                where = f" after {last_t * 1e-9:.3f} s" if last_t is not None else ""
                raise BagError(f"{self.describe()} is corrupt or truncated{where}: "
                               f"{_one_line(exc)}") from None
            try:
                msg = self._reader.deserialize(raw, conn.msgtype)
            except self._errors as exc:
                raise BagError(f"{self.describe()}: cannot decode a {conn.msgtype} message on "
                               f"{conn.topic} at {t * 1e-9:.3f} s (corrupt bag?): "
                               f"{_one_line(exc)}") from None
            last_t = t
            yield BagMessage(conn.topic, normalize_msgtype(conn.msgtype), int(t), msg)

    def close(self) -> None:
        with suppress(Exception):
            self._reader.close()


# --------------------------------------------------------------------------- mcap path
def _read_ros2_messages():
    with warnings.catch_warnings():  # mcap_ros2.reader warns on import (a copied docstring)
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages
    return read_ros2_messages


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
                raise BagError(f"cannot open MCAP file {f}: {_one_line(exc)}") from None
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
                               f"{_one_line(exc)}") from None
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
        it = read_ros2_messages(str(f), topics=wanted, log_time_order=True)
        last_t = None
        while True:
            try:
                m = next(it)
            except StopIteration:
                return
            except self._errors as exc:
                where = f" after {last_t * 1e-9:.3f} s" if last_t is not None else ""
                raise BagError(f"MCAP file {f} is corrupt or truncated{where}: "
                               f"{_one_line(exc)}") from None
            last_t = m.log_time_ns
            yield BagMessage(m.channel.topic, normalize_msgtype(m.schema.name), int(m.log_time_ns),
                             m.ros_msg)

    def _linear_messages(self, f: Path, wanted: list[str]) -> Iterator[BagMessage]:
        from mcap.reader import NonSeekingReader
        from mcap_ros2.decoder import DecoderFactory
        factory = DecoderFactory()
        decoders: dict[int, Any] = {}
        last_t = None
        with open(f, "rb") as fh:
            it = NonSeekingReader(fh).iter_messages(wanted, log_time_order=False)
            while True:
                try:
                    schema, channel, message = next(it)
                except StopIteration:  # the stream ended cleanly (a file without summary)
                    return
                except self._errors as exc:
                    where = (f" after {last_t * 1e-9:.3f} s" if last_t is not None
                             else " before its first message")
                    raise BagError(f"MCAP file {f} is truncated or corrupt{where}: "
                                   f"{_one_line(exc)}") from None
                try:
                    dec = decoders.get(schema.id)
                    if dec is None:
                        dec = decoders[schema.id] = factory.decoder_for(channel.message_encoding,
                                                                        schema)
                    msg = dec(message.data)
                except self._errors as exc:
                    raise BagError(f"MCAP file {f}: cannot decode a message on {channel.topic}: "
                                   f"{_one_line(exc)}") from None
                last_t = message.log_time
                yield BagMessage(channel.topic, normalize_msgtype(schema.name),
                                 int(message.log_time), msg)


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


# --------------------------------------------------------------------------- writing
def build_header(ts: Any, frame_id: str, stamp_ns: int) -> Any:
    sec, nanosec = stamp_from_ns(int(stamp_ns))
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=str(frame_id))


def build_image(ts: Any, rgb: np.ndarray, frame_id: str, stamp_ns: int,
                encoding: str = "rgb8") -> Any:
    """``sensor_msgs/msg/Image`` of an H×W×3 uint8 RGB array."""
    f = rgb_to_image_fields(rgb, encoding=encoding)
    return ts.types[IMAGE](header=build_header(ts, frame_id, stamp_ns), height=f["height"],
                           width=f["width"], encoding=f["encoding"],
                           is_bigendian=int(f["is_bigendian"]), step=f["step"],
                           data=np.frombuffer(f["data"], np.uint8))


def build_camera_info(ts: Any, K: np.ndarray, width: int, height: int, frame_id: str,
                      stamp_ns: int, D: np.ndarray | None = None,
                      distortion_model: str = "plumb_bob") -> Any:
    """``sensor_msgs/msg/CameraInfo`` of a pinhole camera (P = [K | 0], R = I)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    D = np.zeros(5) if D is None or np.asarray(D).size == 0 else np.asarray(D, np.float64)
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                       do_rectify=False)
    return ts.types[CAMERA_INFO](
        header=build_header(ts, frame_id, stamp_ns), height=int(height), width=int(width),
        distortion_model=distortion_model or "plumb_bob", d=D.reshape(-1).copy(),
        k=K.reshape(-1).copy(), r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0,
        binning_y=0, roi=roi)


def build_pointcloud2(ts: Any, points: np.ndarray, frame_id: str, stamp_ns: int) -> Any:
    """``sensor_msgs/msg/PointCloud2`` with x, y, z, intensity FLOAT32 of an N×4 array."""
    d = make_pointcloud2_dict(points)
    PointField = ts.types["sensor_msgs/msg/PointField"]
    fields = [PointField(name=n, offset=o, datatype=t, count=c) for n, o, t, c in d["fields"]]
    return ts.types[POINTCLOUD2](
        header=build_header(ts, frame_id, stamp_ns), height=d["height"], width=d["width"],
        fields=fields, is_bigendian=bool(d["is_bigendian"]), point_step=d["point_step"],
        row_step=d["row_step"], data=np.frombuffer(d["data"], np.uint8),
        is_dense=bool(d["is_dense"]))


def build_tf_message(ts: Any, transforms: Sequence[tuple[str, str, np.ndarray]],
                     stamp_ns: int) -> Any:
    """``tf2_msgs/msg/TFMessage`` of ``(parent, child, T_parent_child)`` triples."""
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    Transform = ts.types["geometry_msgs/msg/Transform"]
    TransformStamped = ts.types["geometry_msgs/msg/TransformStamped"]
    out = []
    for parent, child, T in transforms:
        t, q = matrix_to_transform_fields(T)
        out.append(TransformStamped(
            header=build_header(ts, parent, stamp_ns), child_frame_id=str(child),
            transform=Transform(translation=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                rotation=Quaternion(x=float(q[0]), y=float(q[1]),
                                                    z=float(q[2]), w=float(q[3])))))
    return ts.types[TF_MESSAGE](transforms=out)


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
            raise BagError(f"cannot create bag {self.path}: {_one_line(exc)}") from None

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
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


# --------------------------------------------------------------------------- /tf_static
class StaticTfBuffer:
    """The static transforms of a bag, ``(log_time, parent, child, T_parent_child)``.

    A later transform with the same child replaces the earlier one from its time on; before
    any transform of a child was received, its first one is used (static transforms hold for
    the whole recording).
    """

    def __init__(self) -> None:
        self._entries: list[tuple[int, str, str, np.ndarray]] = []
        self.skipped = 0

    def __len__(self) -> int:
        return len(self._entries)

    def add_message(self, msg: Any, log_time_ns: int) -> None:
        """Add a ``tf2_msgs/TFMessage``; malformed transforms are counted in ``skipped``."""
        for tf in getattr(msg, "transforms", []) or []:
            try:
                T = transform_to_matrix(tf)
                parent = str(tf.header.frame_id).lstrip("/")
                child = str(tf.child_frame_id).lstrip("/")
            except (ValueError, AttributeError):
                self.skipped += 1
                continue
            if parent and child and parent != child:
                self._entries.append((int(log_time_ns), parent, child, T))

    def frames(self) -> list[str]:
        return sorted({e[1] for e in self._entries} | {e[2] for e in self._entries})

    def _tree(self, time_ns: int | None) -> dict[str, tuple[str, np.ndarray]]:
        tree: dict[str, tuple[str, np.ndarray]] = {}
        for t, parent, child, T in sorted(self._entries, key=lambda e: e[0]):
            if child not in tree or time_ns is None or t <= time_ns:
                tree[child] = (parent, T)
        return tree

    def lookup(self, target: str, source: str, time_ns: int | None = None) -> np.ndarray | None:
        """``T_target_source`` (maps points of ``source`` into ``target``), or None."""
        target, source = str(target).lstrip("/"), str(source).lstrip("/")
        if not target or not source:
            return None
        if target == source:
            return np.eye(4)
        tree = self._tree(time_ns)

        def chain(frame: str) -> dict[str, np.ndarray]:
            """{ancestor: T_ancestor_frame} for frame and all its ancestors."""
            out = {frame: np.eye(4)}
            T = np.eye(4)
            seen = {frame}
            while frame in tree:
                parent, T_pc = tree[frame]
                if parent in seen:  # a loop: stop
                    break
                T = T_pc @ T
                frame = parent
                seen.add(frame)
                out[frame] = T
            return out

        up_t, up_s = chain(target), chain(source)
        common = [f for f in up_s if f in up_t]
        if not common:
            return None
        root = common[0]
        return np.linalg.inv(up_t[root]) @ up_s[root]
