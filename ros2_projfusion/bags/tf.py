"""Ground truth from a bag: :class:`StaticTfBuffer`, the ``/tf_static`` transforms of a bag.

It answers ``T_target_source`` for any two frames of the tree (direct, inverse or chained).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..conversions import transform_to_matrix

__all__ = ["StaticTfBuffer"]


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
