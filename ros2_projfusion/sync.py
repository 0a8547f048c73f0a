"""Approximate-time pairing of camera images with LiDAR point clouds.

Pure Python (no rclpy, no message_filters) so the live node and offline bag
replay share it.  :class:`FrameSynchronizer` serves both:

* offline replay (``hold_pairs=False``): every ``add_image`` / ``add_points``
  call returns the pairs it completed (sorted by image stamp), and
  :meth:`FrameSynchronizer.flush` resolves what is left at the end of a bag, so
  *every* matched pair can be processed (and counts as ``delivered``);
  :meth:`FrameSynchronizer.iter_matched` wraps that for a stream of events;
* the live node: subscription callbacks call ``add_*`` and ignore the result,
  a timer calls :meth:`FrameSynchronizer.pop_newest` to get the freshest pair.

Matching rule
-------------
Each image is paired with the point cloud whose stamp is nearest to the
image's stamp, provided ``|t_points - t_image| <= slop``.  Each cloud is used
at most once.  An image is decided once the point-cloud stream has reached its
stamp (a cloud with stamp >= the image stamp has arrived), so for streams that
arrive in stamp order the nearest cloud is already known; arrival order between
the two streams does not matter.  When a cloud is nearer to another queued
image than to this one, that image gets it (mutual nearest).  An item that has
no partner is kept until the other stream has advanced more than
``slop + max_lateness`` past it (or the queue exceeds ``queue_size``), so
messages delayed by up to ``max_lateness`` still find their partner.

Counters (:meth:`FrameSynchronizer.stats`)
-----------------------------------------
Every message given to ``add_image`` / ``add_points`` ends in exactly one of: a pair
(``matched``, two messages each), ``unmatched_dropped``, ``queue_overflow``, ``late``, or
still queued (``pending_images`` / ``pending_points``)::

    images_in + points_in == 2 * matched + unmatched_dropped + queue_overflow + late
                             + pending_images + pending_points

and every pair formed is either handed to the caller (``delivered``), dropped unread
(``superseded``) or still held for :meth:`FrameSynchronizer.pop_newest` (``ready``)::

    matched == delivered + superseded + ready

``images_in``          images given to :meth:`FrameSynchronizer.add_image`.
``points_in``          point clouds given to :meth:`FrameSynchronizer.add_points`.
``matched``            pairs formed.
``delivered``          pairs handed to the caller: by ``pop_newest`` (the live node), or, with
                       ``hold_pairs=False`` (offline replay, which processes every pair), every
                       pair as ``add_*`` / ``flush`` return it.
``unmatched_dropped``  items discarded without ever getting a partner: aged out
                       (the other stream moved on), older than a pair taken by
                       ``pop_newest``, left over at ``flush``, cleared by a loop or a reset.
``queue_overflow``     items evicted because their queue exceeded ``queue_size``.
``out_of_order``       times a stamp jumped back by more than ``loop_threshold``
                       (a bag loop or clock reset): both queues are cleared and
                       matching restarts from the new stamps.  Until the other
                       stream jumps back too (or the looped stream has advanced
                       ``loop_threshold`` again), the other stream's pre-loop
                       stragglers are discarded as ``late``, so one loop costs
                       no post-loop pairs and counts once.  (An event count, not a
                       message fate: the message that jumped back is queued as usual.)
``late``               items older than what had already been matched/consumed
                       (by less than ``loop_threshold``), or pre-loop stragglers:
                       discarded.
``superseded``         held pairs (``hold_pairs=True``) never taken by ``pop_newest``: a
                       newer pair was taken, the held list exceeded ``queue_size``, or a loop
                       or a reset cleared it. Always 0 with ``hold_pairs=False``.
``ready``              (a queue length, not a counter) held pairs not yet taken.
"""
from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass
import itertools
import threading
from typing import Any, Iterable, Iterator

__all__ = ["SyncedPair", "FrameSynchronizer"]


@dataclass(frozen=True)
class SyncedPair:
    """A matched image / point-cloud pair."""

    image_stamp_ns: int
    points_stamp_ns: int
    image: Any
    points: Any
    camera_info: Any = None

    @property
    def stamp_ns(self) -> int:
        """Stamp of the pair: the image stamp."""
        return self.image_stamp_ns

    @property
    def dt_ns(self) -> int:
        """``points_stamp_ns - image_stamp_ns``."""
        return self.points_stamp_ns - self.image_stamp_ns


class _Entry:
    __slots__ = ("stamp", "seq", "item")

    def __init__(self, stamp: int, seq: int, item: Any):
        self.stamp, self.seq, self.item = stamp, seq, item

    def __lt__(self, other: "_Entry") -> bool:
        return (self.stamp, self.seq) < (other.stamp, other.seq)


class FrameSynchronizer:
    """Pairs images and point clouds by stamp (see the module docstring for the rule).

    Args:
        slop_s: largest accepted ``|t_points - t_image|`` in seconds.
        queue_size: most unmatched items kept per stream (and matched pairs
            kept for :meth:`pop_newest`).
        max_lateness_s: how long after its stream has moved on a message may
            still arrive and be matched.
        loop_threshold_s: a stamp this much older than the newest seen on its
            stream (or the last matched one) is taken as a bag loop / time
            reset: it is counted in ``out_of_order`` and the queues restart.
        hold_pairs: keep matched pairs for :meth:`pop_newest` (the live node's timer takes
            the newest; the others count as ``superseded``). ``False`` when the caller
            processes every pair ``add_*`` / ``flush`` return (offline replay): each counts as
            ``delivered`` as it is returned and none is held.

    All methods are thread-safe.
    """

    def __init__(self, slop_s: float = 0.05, queue_size: int = 10, *,
                 max_lateness_s: float = 0.1, loop_threshold_s: float = 1.0,
                 hold_pairs: bool = True):
        if not slop_s >= 0:
            raise ValueError(f"slop_s must be >= 0, got {slop_s!r}")
        if int(queue_size) < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size!r}")
        if not max_lateness_s >= 0:
            raise ValueError(f"max_lateness_s must be >= 0, got {max_lateness_s!r}")
        if not loop_threshold_s > 0:
            raise ValueError(f"loop_threshold_s must be > 0, got {loop_threshold_s!r}")
        self.slop_ns = int(round(slop_s * 1e9))
        self.queue_size = int(queue_size)
        self.max_lateness_ns = int(round(max_lateness_s * 1e9))
        self.loop_threshold_ns = int(round(loop_threshold_s * 1e9))
        self.hold_pairs = bool(hold_pairs)
        self._lock = threading.RLock()
        self._seq = itertools.count()
        self._camera_info = None
        self._counters = {"images_in": 0, "points_in": 0, "matched": 0, "delivered": 0,
                          "unmatched_dropped": 0, "queue_overflow": 0, "out_of_order": 0,
                          "late": 0, "superseded": 0}
        self._clear_state()

    # ------------------------------------------------------------------ state
    def _clear_state(self) -> None:
        self._images: list[_Entry] = []
        self._points: list[_Entry] = []
        self._ready: deque[SyncedPair] = deque()
        self._wm_image: int | None = None   # newest stamp seen per stream
        self._wm_points: int | None = None
        self._last_matched: int | None = None  # newest stamp (either side) of a formed pair
        self._consumed_until: int | None = None  # newest stamp handed out by pop_newest
        # after a loop in one stream: (that stream is images?, stamp floor of the old epoch)
        self._stale: tuple[bool, int] | None = None

    def _discard_all(self) -> None:
        """Count what is queued or held as discarded (before a loop or reset clears it)."""
        self._counters["unmatched_dropped"] += len(self._images) + len(self._points)
        self._counters["superseded"] += len(self._ready)

    def reset(self) -> None:
        """Forget queued items and stream positions (counters and camera info are kept).

        Queued items count as ``unmatched_dropped``, held pairs as ``superseded``.
        """
        with self._lock:
            self._discard_all()
            self._clear_state()

    def set_camera_info(self, info: Any) -> None:
        """Store the camera info attached to subsequently formed pairs (latest wins)."""
        with self._lock:
            self._camera_info = info

    @property
    def camera_info(self) -> Any:
        return self._camera_info

    def stats(self) -> dict:
        """Counters plus queue lengths (``pending_images``, ``pending_points``, ``ready``).

        What each means and the two sums they satisfy: the module docstring.
        """
        with self._lock:
            out = dict(self._counters)
            out.update(pending_images=len(self._images), pending_points=len(self._points),
                       ready=len(self._ready))
            return out

    def __getattr__(self, name: str):
        # expose counters as attributes: sync.matched, sync.out_of_order, ...
        counters = self.__dict__.get("_counters")
        if counters is not None and name in counters:
            return counters[name]
        raise AttributeError(name)

    # ------------------------------------------------------------------ input
    def add_image(self, stamp_ns: int, item: Any) -> list[SyncedPair]:
        """Queue an image; return the pairs this completed, sorted by image stamp."""
        return self._add(True, int(stamp_ns), item)

    def add_points(self, stamp_ns: int, item: Any) -> list[SyncedPair]:
        """Queue a point cloud; return the pairs this completed, sorted by image stamp."""
        return self._add(False, int(stamp_ns), item)

    push_image = add_image
    push_points = add_points

    def _add(self, is_image: bool, stamp: int, item: Any) -> list[SyncedPair]:
        with self._lock:
            self._counters["images_in" if is_image else "points_in"] += 1
            if self._stale is not None:
                looped_is_image, old_epoch = self._stale
                if is_image != looped_is_image:
                    if stamp >= old_epoch:
                        # the other stream has not looped yet: a straggler from before the loop
                        self._counters["late"] += 1
                        return []
                    self._stale = None  # the other stream has looped too
                elif stamp >= old_epoch:
                    self._stale = None  # the looped stream moved on (or the jump was a glitch)
            own_wm = self._wm_image if is_image else self._wm_points
            refs = [r for r in (own_wm, self._last_matched) if r is not None]
            if refs and stamp < max(refs) - self.loop_threshold_ns:
                self._counters["out_of_order"] += 1
                self._discard_all()
                self._clear_state()
                self._stale = (is_image, stamp + self.loop_threshold_ns)
            elif self._is_late(stamp):
                self._counters["late"] += 1
                return []

            queue = self._images if is_image else self._points
            bisect.insort(queue, _Entry(stamp, next(self._seq), item))
            if is_image:
                self._wm_image = stamp if self._wm_image is None else max(self._wm_image, stamp)
            else:
                self._wm_points = stamp if self._wm_points is None else max(self._wm_points, stamp)

            pairs = self._match(final=False)
            self._age_out()
            return pairs

    def _is_late(self, stamp: int) -> bool:
        if self._consumed_until is not None and stamp <= self._consumed_until:
            return True
        # cannot be matched anymore: everything it could pair with has aged out
        limit = self.slop_ns + self.max_lateness_ns
        return self._last_matched is not None and stamp < self._last_matched - limit

    # --------------------------------------------------------------- matching
    def _nearest(self, queue: list[_Entry], stamp: int) -> int | None:
        """Index of the entry of ``queue`` nearest to ``stamp`` within slop (earlier wins ties)."""
        i = bisect.bisect_left(queue, _Entry(stamp, -1, None))
        best, best_d = None, None
        for j in (i - 1, i):
            if 0 <= j < len(queue):
                d = abs(queue[j].stamp - stamp)
                if d <= self.slop_ns and (best_d is None or d < best_d):
                    best, best_d = j, d
        return best

    def _match(self, final: bool) -> list[SyncedPair]:
        pairs: list[SyncedPair] = []
        progress = True
        while progress and self._images and self._points:
            progress = False
            for ii, img in enumerate(self._images):
                if not final and (self._wm_points is None or self._wm_points < img.stamp):
                    break  # later images are not decidable either
                pj = self._nearest(self._points, img.stamp)
                if pj is None:
                    continue
                pts = self._points[pj]
                if self._nearest(self._images, pts.stamp) != ii:
                    continue  # another queued image is nearer to this cloud
                del self._images[ii]
                del self._points[pj]
                pair = SyncedPair(img.stamp, pts.stamp, img.item, pts.item, self._camera_info)
                pairs.append(pair)
                self._counters["matched"] += 1
                newest = max(img.stamp, pts.stamp)
                self._last_matched = newest if self._last_matched is None else max(
                    self._last_matched, newest)
                progress = True
                break
        pairs.sort(key=lambda p: (p.image_stamp_ns, p.points_stamp_ns))
        if not self.hold_pairs:  # the caller takes every pair returned
            self._counters["delivered"] += len(pairs)
            return pairs
        for p in pairs:
            self._ready.append(p)
        while len(self._ready) > self.queue_size:
            self._ready.popleft()
            self._counters["superseded"] += 1
        return pairs

    def _age_out(self) -> None:
        limit = self.slop_ns + self.max_lateness_ns
        if self._wm_points is not None:
            horizon = self._wm_points - limit
            while self._images and self._images[0].stamp < horizon:
                self._images.pop(0)
                self._counters["unmatched_dropped"] += 1
        if self._wm_image is not None:
            horizon = self._wm_image - limit
            while self._points and self._points[0].stamp < horizon:
                if self._images and self._nearest(self._images, self._points[0].stamp) is not None:
                    break  # a queued image may still claim it
                self._points.pop(0)
                self._counters["unmatched_dropped"] += 1
        for queue in (self._images, self._points):
            while len(queue) > self.queue_size:
                queue.pop(0)
                self._counters["queue_overflow"] += 1

    # ----------------------------------------------------------------- output
    def pop_newest(self) -> SyncedPair | None:
        """Take the newest matched pair, discarding everything older (for the live node).

        Older matched pairs count as ``superseded``; queued unmatched items
        older than the pair count as ``unmatched_dropped``; items with stamps
        up to the pair's that arrive later are discarded as ``late``.
        """
        with self._lock:
            if not self._ready:
                return None
            newest = max(self._ready, key=lambda p: (p.image_stamp_ns, p.points_stamp_ns))
            self._counters["superseded"] += len(self._ready) - 1
            self._counters["delivered"] += 1
            self._ready.clear()
            cut = max(newest.image_stamp_ns, newest.points_stamp_ns)
            for queue in (self._images, self._points):
                keep = [e for e in queue if e.stamp > cut]
                self._counters["unmatched_dropped"] += len(queue) - len(keep)
                queue[:] = keep
            self._consumed_until = cut if self._consumed_until is None else max(
                self._consumed_until, cut)
            return newest

    def flush(self) -> list[SyncedPair]:
        """End of stream: match what can still be matched, drop the rest, return the new pairs."""
        with self._lock:
            pairs = self._match(final=True)
            self._counters["unmatched_dropped"] += len(self._images) + len(self._points)
            self._images.clear()
            self._points.clear()
            return pairs

    def iter_matched(self, events: Iterable[tuple[str, int, Any]],
                     flush: bool = True) -> Iterator[SyncedPair]:
        """Feed ``(kind, stamp_ns, item)`` events in arrival order and yield every pair.

        ``kind`` is ``"image"``, ``"points"`` or ``"camera_info"`` (stamp
        ignored).  With ``flush`` the queues are resolved at the end.
        """
        for kind, stamp_ns, item in events:
            if kind == "image":
                yield from self.add_image(stamp_ns, item)
            elif kind == "points":
                yield from self.add_points(stamp_ns, item)
            elif kind == "camera_info":
                self.set_camera_info(item)
            else:
                raise ValueError(f"event kind: expected 'image', 'points' or 'camera_info', "
                                 f"got {kind!r}")
        if flush:
            yield from self.flush()
