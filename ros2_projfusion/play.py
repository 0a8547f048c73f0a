"""``projfusion-play``: publish a bag's topics live, with their recorded spacing, without ROS CLI.

Run::

    projfusion-play BAG [--rate R] [--loop] [--topics T ...] [--stamps recorded|now]
                        [--qos reliable|best_effort] [--wait S] [--ros-args ...]

Node ``projfusion_play``. It reads a bag with :func:`ros2_projfusion.bags.open_bag` (rosbag2
sqlite3 / MCAP directories or files, ROS 1 ``.bag``, plain ``.mcap``) and publishes each
message at its log time, the spacing divided by ``--rate``, so ``calibration_node`` can be fed
end to end with the pip wheels alone (``make_bag`` → ``projfusion-play`` → ``calibration_node``).

* Message types: each topic's ``pkg/msg/Type`` is imported from the installed ROS message
  packages (``sensor_msgs.msg.Image``, ...); a topic whose package is not installed (e.g.
  ``tf2_msgs`` for ``/tf_static``, which the pip wheels lack) is skipped with a warning naming
  it. The bag readers' decoded messages are copied field by field into the rclpy messages
  (:func:`to_ros_message`).
* QoS (explicit): ``--qos reliable`` (default; matches reliable and best-effort
  subscribers, such as the node's default ``qos_reliability: best_effort``) or
  ``best_effort``; KEEP_LAST 10, volatile. ``/tf_static`` is always reliable and transient
  local (latched, as tf2 expects), its depth the number of ``/tf_static`` messages in the bag
  (at most 100), so a subscriber that starts later still gets every static transform.
* Stamps: ``--stamps recorded`` (default) publishes the header stamps as recorded: the node
  pairs image and cloud by their stamps only, and its outputs then carry the bag's stamps, so
  they can be matched with the bag and with ``replay``'s results. ``--stamps now`` shifts every
  header stamp (and those inside ``/tf_static``) by one offset per pass, so the first message is
  stamped the time it is published and the spacing between topics is kept: for consumers that
  compare stamps with the clock (tf2 lookups at "now", message filters against the wall time).
  With ``--loop`` and recorded stamps, each later pass is stamped as recorded plus a whole
  number of (bag length + one mean message period), so the stamps keep increasing (a jump back
  makes the node's synchroniser and refinement window start over at every pass).

Exit codes: 0 done (or stopped with Ctrl-C), 1 a bag problem (the message names the file and
the problem; what preceded it was published), 2 bad arguments.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
import importlib
import sys
import time
from typing import Any, Iterable, Sequence

import numpy as np

from .bags import BagError, open_bag

__all__ = ["main", "build_parser", "message_class", "to_ros_message", "topic_qos",
           "TF_STATIC_TOPIC", "PlayOptions"]

PROG = "projfusion-play"
NODE_NAME = "projfusion_play"
TF_STATIC_TOPIC = "/tf_static"
#: history depth of every published topic but /tf_static
DEPTH = 10
#: the most /tf_static messages kept for late subscribers
MAX_LATCHED = 100
#: at the end, how long to wait for the subscribers' acknowledgements (reliable topics), s
ACK_TIMEOUT_S = 10.0

#: array.array type codes of the ROS primitive types (for numpy → rclpy sequences)
_TYPECODES = {"float": "f", "double": "d", "int8": "b", "uint8": "B", "int16": "h",
              "uint16": "H", "int32": "i", "uint32": "I", "int64": "q", "uint64": "Q"}
_DTYPES = {"float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2",
           "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "int64": "<i8", "uint64": "<u8"}


@dataclass(frozen=True)
class PlayOptions:
    """What to play and how (the command line's options).

    Attributes:
        bag: the bag's path.
        rate: playback speed factor (2.0: twice as fast; > 0).
        loop: start again at the end, until stopped.
        topics: the topics to publish (empty: every topic of the bag).
        stamps: ``"recorded"`` or ``"now"`` (see the module docstring).
        qos: ``"reliable"`` or ``"best_effort"`` (every topic but /tf_static).
        wait_s: wait up to this long (s) for a subscriber on every topic but /tf_static before
            the first message (0: start at once).
        quiet: no per-pass progress lines.
    """

    bag: str
    rate: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] = ()
    stamps: str = "recorded"
    qos: str = "reliable"
    wait_s: float = 0.0
    quiet: bool = False


def build_parser() -> argparse.ArgumentParser:
    """Return the command line parser of ``projfusion-play``."""
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Publish a bag's topics live with their recorded spacing (rosbag2 "
                    "sqlite3 / MCAP,\nROS 1 .bag, plain .mcap), e.g. to feed calibration_node "
                    "without a ROS install.",
        epilog="Examples:\n"
               "  make_bag bags/synth --synthetic 20 --seed 1\n"
               "  projfusion-play bags/synth --loop --wait 30\n"
               "  projfusion-play bags/synth --rate 0.5 --topics /camera/image_raw "
               "/camera/camera_info /lidar/points\n\n"
               "ROS arguments go after --ros-args (e.g. --ros-args -r __ns:=/rig).\n"
               "Exit codes: 0 done or stopped (Ctrl-C), 1 a bag problem, 2 bad arguments.")
    p.add_argument("bag", metavar="BAG",
                   help="rosbag2 directory, .db3 / .mcap file, ROS 1 .bag or plain .mcap")
    p.add_argument("--rate", type=float, default=1.0,
                   help="speed factor: 2 plays twice as fast, 0.5 half as fast (default 1.0)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                   help="publish only these topics (default: every topic of the bag)")
    p.add_argument("--stamps", choices=("recorded", "now"), default="recorded",
                   help="header stamps as recorded (with --loop, later passes shifted by whole "
                        "bag lengths, so stamps keep increasing), or shifted so the first "
                        "message is stamped when it is published (the spacing kept) "
                        "(default recorded)")
    p.add_argument("--qos", choices=("reliable", "best_effort"), default="reliable",
                   help="reliability of every topic but /tf_static (always reliable, transient "
                        "local); reliable also matches best-effort subscribers "
                        "(default reliable)")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber on every topic but /tf_static "
                        "before the first message (default 0: start at once)")
    p.add_argument("--quiet", action="store_true", help="no per-pass progress lines")
    return p


def parse_options(argv: Sequence[str]) -> PlayOptions:
    """Parse the arguments (without the program name and the ROS arguments)."""
    parser = build_parser()
    a = parser.parse_args(list(argv))
    if not (a.rate > 0 and np.isfinite(a.rate)):
        parser.error(f"--rate: expected a number > 0, got {a.rate:g}")
    if not (a.wait >= 0 and np.isfinite(a.wait)):
        parser.error(f"--wait: expected seconds >= 0, got {a.wait:g}")
    return PlayOptions(bag=a.bag, rate=a.rate, loop=a.loop, topics=tuple(a.topics or ()),
                       stamps=a.stamps, qos=a.qos, wait_s=a.wait, quiet=a.quiet)


# ------------------------------------------------------------------------------ messages
def message_class(msgtype: str) -> type | None:
    """Return the rclpy message class of ``pkg/msg/Type``; None when it is not installed."""
    parts = str(msgtype).split("/")
    if len(parts) != 3 or not all(parts):
        return None
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError):
        return None


def _nested_class(slot_type: Any) -> type:
    """Return the message class of a rosidl ``NamespacedType``."""
    return getattr(importlib.import_module(".".join(slot_type.namespaces)), slot_type.name)


def _field_plan(cls: type) -> list[tuple[str, str, Any]]:
    """Return ``(field, how, detail)`` for each field of the message class ``cls``.

    ``how``: ``"msg"`` (a nested message, detail its class), ``"msgs"`` (a sequence or array of
    messages, detail their class), ``"seq"`` (a sequence of primitives, detail the type name),
    ``"array"`` (a fixed-size array of primitives, detail the type name), ``"plain"``.
    """
    plan = getattr(cls, "_projfusion_play_plan", None)
    if plan is not None:
        return plan
    from rosidl_parser.definition import AbstractNestedType, Array, NamespacedType
    plan = []
    for name, slot in zip(cls.get_fields_and_field_types(), cls.SLOT_TYPES):
        if isinstance(slot, NamespacedType):
            plan.append((name, "msg", _nested_class(slot)))
        elif isinstance(slot, AbstractNestedType):
            inner = slot.value_type
            if isinstance(inner, NamespacedType):
                plan.append((name, "msgs", _nested_class(inner)))
            else:
                kind = "array" if isinstance(slot, Array) else "seq"
                plan.append((name, kind, getattr(inner, "typename", "")))
        else:
            plan.append((name, "plain", None))
    cls._projfusion_play_plan = plan
    return plan


def _primitives(value: Any, typename: str, fixed: bool) -> Any:
    """Return a value rclpy takes quickly for a primitive sequence / array field."""
    if typename in _TYPECODES and isinstance(value, (np.ndarray, bytes, bytearray, memoryview)):
        arr = np.frombuffer(value, np.uint8) if not isinstance(value, np.ndarray) else value
        arr = np.ascontiguousarray(arr, dtype=_DTYPES[typename]).reshape(-1)
        if fixed:   # rclpy keeps fixed-size numeric arrays as numpy arrays
            return arr.astype(arr.dtype.newbyteorder("="), copy=False)
        import array
        out = array.array(_TYPECODES[typename])
        out.frombytes(arr.astype(arr.dtype.newbyteorder("="), copy=False).tobytes())
        return out
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def to_ros_message(src: Any, cls: type) -> Any:
    """Return an rclpy message of class ``cls`` with the field values of ``src``.

    ``src``: a decoded bag message (a rosbags object, an ``mcap_ros2`` object, or anything
    with the fields as attributes; numpy arrays for the primitive arrays are fine). A field
    ``src`` lacks is a ValueError naming it.
    """
    msg = cls()
    for name, how, detail in _field_plan(cls):
        try:
            value = getattr(src, name)
        except AttributeError:
            raise ValueError(f"{type(src).__name__} has no field {name!r} of "
                             f"{cls.__module__}.{cls.__name__}") from None
        if how == "msg":
            value = to_ros_message(value, detail)
        elif how == "msgs":
            value = [to_ros_message(v, detail) for v in value]
        elif how in ("seq", "array"):
            value = _primitives(value, detail, how == "array")
        setattr(msg, name, value)
    return msg


def _shift_stamp(stamp: Any, offset_ns: int) -> None:
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec) + int(offset_ns)
    ns = max(ns, 0)
    stamp.sec, stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000


def shift_stamps(msg: Any, offset_ns: int) -> Any:
    """Shift ``msg.header.stamp`` and the headers of its message lists by ``offset_ns`` (ns).

    (``tf2_msgs/TFMessage``: each transform's header.) Returns ``msg``.
    """
    header = getattr(msg, "header", None)
    if header is not None and hasattr(header, "stamp"):
        _shift_stamp(header.stamp, offset_ns)
    for name, how, _ in _field_plan(type(msg)):
        if how == "msgs":
            for item in getattr(msg, name):
                inner = getattr(item, "header", None)
                if inner is not None and hasattr(inner, "stamp"):
                    _shift_stamp(inner.stamp, offset_ns)
    return msg


# ------------------------------------------------------------------------------ QoS
def topic_qos(topic: str, reliability: str, latched_depth: int = 1) -> Any:
    """Return the publisher QoS of ``topic``.

    ``/tf_static``: reliable, transient local, KEEP_LAST ``latched_depth`` (1..100); every
    other topic: ``reliability`` (``"reliable"`` or ``"best_effort"``), volatile, KEEP_LAST 10.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    if topic == TF_STATIC_TOPIC:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                          depth=max(1, min(MAX_LATCHED, int(latched_depth))),
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    if reliability not in ("reliable", "best_effort"):
        raise ValueError(f"qos {reliability!r}: expected reliable or best_effort")
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH,
                      reliability=(ReliabilityPolicy.RELIABLE if reliability == "reliable"
                                   else ReliabilityPolicy.BEST_EFFORT),
                      durability=DurabilityPolicy.VOLATILE)


# ------------------------------------------------------------------------------ playing
def select_topics(bag_topics: dict[str, str], wanted: Iterable[str], path: str) -> list[str]:
    """Return the topics to play (the bag's order); BagError naming those the bag lacks."""
    wanted = list(wanted)
    if not bag_topics:
        raise BagError(f"{path}: the bag has no topics")
    if not wanted:
        return list(bag_topics)
    missing = [t for t in wanted if t not in bag_topics]
    if missing:
        raise BagError(f"{path}: no topic {', '.join(missing)} in the bag (it has "
                       f"{', '.join(sorted(bag_topics))})")
    return [t for t in bag_topics if t in wanted]


class Player:
    """Publishes the chosen topics of an open bag from an rclpy node (see the module docstring).

    Publishing needs no spinning: :meth:`run` sleeps until each message's time and publishes.
    """

    def __init__(self, node: Any, bag: Any, options: PlayOptions) -> None:
        self.node = node
        self.bag = bag
        self.options = options
        self.log = node.get_logger()
        self.publishers: dict[str, Any] = {}
        self.classes: dict[str, type] = {}
        self.published: dict[str, int] = {}
        self.failed: dict[str, int] = {}
        chosen = select_topics(bag.topics, options.topics, str(bag.path))
        for topic in chosen:
            msgtype = bag.topics[topic]
            cls = message_class(msgtype)
            if cls is None:
                self.log.warning(f"{topic}: its type {msgtype} is not installed here (no Python "
                                 f"package {msgtype.split('/')[0]}); not publishing it")
                continue
            depth = bag.counts.get(topic) or 1
            self.classes[topic] = cls
            self.publishers[topic] = node.create_publisher(
                cls, topic, topic_qos(topic, options.qos, depth))
            self.published[topic] = 0
        if not self.publishers:
            raise BagError(f"{bag.path}: none of its topics {', '.join(chosen)} has a message "
                           "type installed here")
        self.log.info(
            f"playing {bag.describe()}: " + ", ".join(
                f"{t} ({bag.topics[t]}, {bag.counts.get(t) or '?'} msgs)"
                for t in self.publishers)
            + f"; rate {options.rate:g}, stamps {options.stamps}, qos "
            f"{options.qos}{', loop' if options.loop else ''}")

    def wait_for_subscribers(self) -> bool:
        """Wait up to ``wait_s`` for a subscriber on every topic but /tf_static."""
        topics = [t for t in self.publishers if t != TF_STATIC_TOPIC]
        end = time.monotonic() + self.options.wait_s
        while True:
            silent = [t for t in topics if self.publishers[t].get_subscription_count() == 0]
            if not silent:
                return True
            if time.monotonic() >= end:
                self.log.warning(f"no subscriber on {', '.join(silent)} after "
                                 f"{self.options.wait_s:g} s; playing anyway")
                return False
            time.sleep(0.05)

    def play_once(self, gap_s: float = 0.0,
                  shift_ns: int = 0) -> tuple[int, int | None, int | None]:
        """Publish one pass over the bag; return (messages, first and last log time in ns).

        ``gap_s``: wait before the first message (s); ``shift_ns``: added to the recorded header
        stamps (``--stamps recorded``; with ``now`` the pass's own offset is used).
        """
        import rclpy
        t0_wall = None
        first = last = None
        offset = int(shift_ns)
        n = 0
        for m in self.bag.messages(self.publishers):
            if not rclpy.ok():
                break
            if t0_wall is None:
                first = m.log_time_ns
                t0_wall = time.monotonic() + gap_s
                if self.options.stamps == "now":
                    offset = self.node.get_clock().now().nanoseconds + int(gap_s * 1e9) - first
            delay = t0_wall + (m.log_time_ns - first) * 1e-9 / self.options.rate \
                - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            last = m.log_time_ns
            try:
                out = to_ros_message(m.msg, self.classes[m.topic])
            except (ValueError, TypeError, AssertionError, AttributeError) as exc:
                self.failed[m.topic] = self.failed.get(m.topic, 0) + 1
                self.log.warning(f"{m.topic}: a message at {m.log_time_ns * 1e-9:.3f} s cannot "
                                 f"be converted ({exc}); skipped", throttle_duration_sec=5.0)
                continue
            if offset:
                shift_stamps(out, offset)
            if not rclpy.ok():   # shut down (SIGINT / SIGTERM) while sleeping
                break
            try:
                self.publishers[m.topic].publish(out)
            except Exception:  # noqa: BLE001 - rclpy's RCLError once the context is shut down
                if rclpy.ok():
                    raise
                break
            self.published[m.topic] += 1
            n += 1
        return n, first, last

    def run(self) -> None:
        """Play the bag once, or until stopped with ``loop``.

        With ``loop`` and recorded stamps, pass k's stamps are the recorded ones plus k times
        (the bag's length + one gap), so they keep increasing: a jump back made the node's
        synchroniser and refinement window start over at each pass (a 10-frame bag looped for a
        minute gave 2 views and nothing accepted; increasing stamps gave 10 views, accepted).
        """
        import rclpy
        passes = 0
        gap_s = 0.0
        shift_ns = 0
        while rclpy.ok():
            start = time.monotonic()
            n, first, last = self.play_once(gap_s, shift_ns)
            passes += 1
            if n == 0 and not any(self.published.values()) and rclpy.ok():
                raise BagError(f"{self.bag.path}: no messages on "
                               f"{', '.join(self.publishers)}")
            if not self.options.quiet:   # with --loop: the first pass, then every 30 s
                self.log.info(f"pass {passes}: {n} messages in {time.monotonic() - start:.1f} s",
                              throttle_duration_sec=30.0)
            if not self.options.loop:
                break
            # the next pass starts one mean message period of the busiest topic later
            busiest = max(self.bag.counts.get(t) or 1 for t in self.publishers)
            span_ns = (last or 0) - (first or 0)
            gap_ns = span_ns // max(1, busiest - 1)
            gap_s = gap_ns * 1e-9 / self.options.rate
            shift_ns += span_ns + gap_ns

    def drain(self, timeout_s: float = ACK_TIMEOUT_S) -> list[str]:
        """Wait until the reliable topics' subscribers acknowledged every message; return the rest.

        A process that exits at once drops what its reliable writers still hold (large images and
        clouds were lost so before the readers had them all). After a Ctrl-C / SIGTERM (the ROS
        context shut down) nothing more can be acknowledged: the topics left are returned.
        """
        import rclpy
        from rclpy.duration import Duration
        end = time.monotonic() + timeout_s
        late = []
        topics = list(self.publishers)
        for k, topic in enumerate(topics):
            left = max(0.0, end - time.monotonic())
            try:
                acked = self.publishers[topic].wait_for_all_acked(
                    Duration(nanoseconds=int(left * 1e9)))
            except Exception:  # noqa: BLE001 - rclpy's RCLError once the context is shut down
                # (a Ctrl-C that stopped a --loop left the context invalid before the drain)
                if rclpy.ok():
                    raise
                return late + topics[k:]
            if not acked:
                late.append(topic)
        if late:
            self.log.warning(f"not every message on {', '.join(late)} was acknowledged by the "
                             f"subscribers within {timeout_s:g} s")
        return late

    def summary(self) -> str:
        """Return the closing line: messages published (and skipped) per topic."""
        text = ", ".join(f"{t} {n}" for t, n in self.published.items())
        skipped = ", ".join(f"{t} {n}" for t, n in self.failed.items())
        return f"published {text}" + (f"; skipped (not convertible) {skipped}" if skipped
                                      else "")


def _fail(text: str) -> int:
    print(f"{PROG}: error: {text}", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``projfusion-play`` (see the module docstring for the exit codes)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from .ros_session import ros_session
    from rclpy.utilities import remove_ros_args

    argv = list(sys.argv if argv is None else argv)
    options = parse_options(remove_ros_args(argv)[1:])
    try:
        bag = open_bag(options.bag)
    except BagError as exc:
        return _fail(str(exc))
    rc = 0
    try:
        with bag, ros_session(argv):
            node = rclpy.create_node(NODE_NAME)
            player = None
            try:
                player = Player(node, bag, options)
                if options.wait_s > 0:
                    player.wait_for_subscribers()
                player.run()
                player.drain()
            except BagError as exc:
                rc = _fail(str(exc))
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
            finally:
                if player is not None:   # printed: the ROS logger is gone after a Ctrl-C
                    print(f"{PROG}: {player.summary()}", file=sys.stderr)
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return rc


if __name__ == "__main__":
    sys.exit(main())
