"""The transforms of a bag: :class:`StaticTfBuffer` and :class:`TfTimeline`.

:class:`StaticTfBuffer` holds ``/tf_static`` (the ground truth), :class:`TfTimeline` ``/tf`` over
time (e.g. the odometry ``odom → base_link`` of motion compensation). Both answer
``T_target_source`` for any two frames of the tree (direct, inverse or chained).
"""
from __future__ import annotations

import bisect
from typing import Any, Callable

import numpy as np

from projfusion_core.motion import PoseLookupError
from projfusion_core.rotations import so3_exp_np, so3_log_np

from ..conversions import stamp_to_ns, transform_to_matrix

__all__ = ["StaticTfBuffer", "TfTimeline"]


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
        """Return the names of all frames of the buffer (parents and children), sorted."""
        return sorted({e[1] for e in self._entries} | {e[2] for e in self._entries})

    def _tree(self, time_ns: int | None) -> dict[str, tuple[str, np.ndarray]]:
        tree: dict[str, tuple[str, np.ndarray]] = {}
        for t, parent, child, T in sorted(self._entries, key=lambda e: e[0]):
            if child not in tree or time_ns is None or t <= time_ns:
                tree[child] = (parent, T)
        return tree

    def lookup(self, target: str, source: str, time_ns: int | None = None) -> np.ndarray | None:
        """``T_target_source`` (4×4, maps points of ``source`` into ``target``), or None.

        ``time_ns``: the log time (ns) of the tree; None: each child's latest transform.
        """
        target, source = str(target).lstrip("/"), str(source).lstrip("/")
        if not target or not source:
            return None
        if target == source:
            return np.eye(4)
        return _join(self._tree(time_ns).get, target, source)


def _join(link: Callable[[str], tuple[str, np.ndarray] | None], target: str,
          source: str) -> np.ndarray | None:
    """``T_target_source`` through the frames' nearest common ancestor, or None (no chain).

    ``link(frame)``: ``(parent, T_parent_frame)``, or None for a root; a loop stops the walk.
    """
    def chain(frame: str) -> dict[str, np.ndarray]:
        """{ancestor: T_ancestor_frame} for frame and all its ancestors."""
        out, T, seen = {frame: np.eye(4)}, np.eye(4), {frame}
        while (step := link(frame)) is not None and step[0] not in seen:
            parent, T_pc = step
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


class TfTimeline:
    """The moving transforms of a bag (``/tf``) over time, with a static tree under them.

    Each ``/tf`` transform is kept at its header stamp, per child frame; a lookup at a time
    interpolates each moving link between the two samples around it (translation linearly,
    rotation along the geodesic) and refuses a time outside a link's samples by more than
    ``tolerance_ns`` (no extrapolation). Links of the ``static`` buffer (``/tf_static``) hold
    at every time. A child that is both moving and static is taken as moving.
    """

    def __init__(self, static: StaticTfBuffer | None = None, tolerance_ns: int = 0) -> None:
        self.static = static if static is not None else StaticTfBuffer()
        self.tolerance_ns = int(tolerance_ns)
        # child -> (parent, sorted stamps ns, 4×4 transforms in the same order)
        self._links: dict[str, tuple[str, list[int], list[np.ndarray]]] = {}
        self.skipped = 0

    def __len__(self) -> int:
        return sum(len(stamps) for _, stamps, _ in self._links.values())

    def add_message(self, msg: Any, log_time_ns: int | None = None) -> None:
        """Add a ``tf2_msgs/TFMessage`` of ``/tf`` (each transform at its own header stamp).

        Malformed transforms, and a child whose parent changes, are counted in ``skipped``.
        """
        for tf in getattr(msg, "transforms", []) or []:
            try:
                T = transform_to_matrix(tf)
                parent = str(tf.header.frame_id).lstrip("/")
                child = str(tf.child_frame_id).lstrip("/")
                stamp = stamp_to_ns(tf.header.stamp)
            except (ValueError, AttributeError, TypeError):
                self.skipped += 1
                continue
            if not parent or not child or parent == child:
                self.skipped += 1
                continue
            link = self._links.setdefault(child, (parent, [], []))
            if link[0] != parent:
                self.skipped += 1
                continue
            i = bisect.bisect_left(link[1], stamp)
            if i < len(link[1]) and link[1][i] == stamp:
                link[2][i] = T                   # a repeated stamp: the later message
            else:
                link[1].insert(i, stamp)
                link[2].insert(i, T)

    def frames(self) -> list[str]:
        """Return the names of every moving and static frame, sorted."""
        names = set(self.static.frames())
        for child, (parent, _, _) in self._links.items():
            names.update((child, parent))
        return sorted(names)

    def connected(self, target: str, source: str) -> bool:
        """Return whether a chain of transforms (at some time) joins the two frames."""
        static_tree = self.static._tree(None)

        def parent(frame: str) -> tuple[str, np.ndarray] | None:     # the links, not their poses
            if frame in self._links:
                return self._links[frame][0], np.eye(4)
            return static_tree.get(frame)
        return _join(parent, str(target).lstrip("/"), str(source).lstrip("/")) is not None

    def _link_at(self, child: str, time_ns: int) -> tuple[str, np.ndarray]:
        parent, stamps, Ts = self._links[child]
        if time_ns < stamps[0] - self.tolerance_ns or time_ns > stamps[-1] + self.tolerance_ns:
            raise PoseLookupError(
                f"{parent!r} <- {child!r} is known from {stamps[0] * 1e-9:.3f} to "
                f"{stamps[-1] * 1e-9:.3f} s, not at {time_ns * 1e-9:.3f} s")
        i = bisect.bisect_left(stamps, time_ns)
        if i == 0 or (i < len(stamps) and stamps[i] == time_ns):
            return parent, Ts[min(i, len(Ts) - 1)]
        if i == len(stamps):
            return parent, Ts[-1]
        a, b = stamps[i - 1], stamps[i]
        s = (time_ns - a) / float(b - a)
        A, B = Ts[i - 1], Ts[i]
        T = np.eye(4)
        T[:3, :3] = A[:3, :3] @ so3_exp_np(s * so3_log_np(A[:3, :3].T @ B[:3, :3]))
        T[:3, 3] = (1.0 - s) * A[:3, 3] + s * B[:3, 3]
        return parent, T

    def lookup(self, target: str, source: str, time_ns: int) -> np.ndarray:
        """``T_target_source`` (4×4) at ``time_ns`` (ns, the header stamps' clock).

        Raises :class:`~projfusion_core.motion.PoseLookupError` naming the problem: a frame
        that is in neither tree, no chain between the two, a moving link without a sample
        around the time.
        """
        target, source = str(target).lstrip("/"), str(source).lstrip("/")
        known = self.frames()
        for name in (target, source):
            if name not in known:
                raise PoseLookupError(f"frame {name!r} is in no transform of the bag (frames: "
                                      f"{', '.join(known) or 'none'})")
        static_tree = self.static._tree(None)

        def link(frame: str) -> tuple[str, np.ndarray] | None:      # at time_ns
            if frame in self._links:
                return self._link_at(frame, int(time_ns))
            return static_tree.get(frame)
        T = _join(link, target, source)
        if T is None:
            raise PoseLookupError(f"no chain of transforms joins {target!r} and {source!r}")
        return T
