"""A bounded window of recent, different views (:class:`FrameEvidence`) for the refinement.

Rules of :meth:`EvidenceWindow.add`, in order:

1. a frame whose stamp is already held is not added again (``"duplicate"``): a frame counts
   once, however often it is offered; a frame without LiDAR edges in view or without image
   edges (a black or washed-out image) is not added (``"no_edges"``): it would say nothing;
2. a frame of another image size than the held ones empties the window first
   (``"camera_changed"``): the objective compares one camera's views;
3. a frame whose view descriptor correlates above ``diversity_threshold`` with a held frame's
   (a standing car) replaces that frame instead of taking a slot (``"replaced_similar"``):
   the newest look of a view is kept, and a repeated view never counts twice;
4. otherwise it takes a slot; when all ``max_frames`` slots are taken the oldest frame leaves
   (``"evicted_oldest"``), else ``"added"``.

Memory is bounded by ``max_frames`` × one frame's evidence (``FrameEvidence.nbytes``).
"""
from __future__ import annotations

from .evidence import descriptor_similarity, FrameEvidence

__all__ = ["EvidenceWindow", "ADD_OUTCOMES"]

ADD_OUTCOMES = ("added", "evicted_oldest", "replaced_similar", "duplicate", "camera_changed",
                "no_edges")


class EvidenceWindow:
    """Up to ``max_frames`` frames' evidence, chosen for diversity (see the module docstring).

    Args:
        max_frames: slots (>= 1).
        diversity_threshold: descriptor correlation in (−1, 1] above which a new frame counts
            as the same view as a held one; > 1 disables the test.
    """

    def __init__(self, max_frames: int = 20, diversity_threshold: float = 0.9) -> None:
        if int(max_frames) < 1:
            raise ValueError(f"EvidenceWindow: max_frames must be >= 1, got {max_frames}")
        self.max_frames = int(max_frames)
        self.diversity_threshold = float(diversity_threshold)
        self._frames: list[FrameEvidence] = []
        self.last_outcome = ""

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def frames(self) -> list[FrameEvidence]:
        """The held frames, oldest first (a copy of the list)."""
        return list(self._frames)

    @property
    def nbytes(self) -> int:
        return int(sum(f.nbytes for f in self._frames))

    def clear(self) -> None:
        self._frames.clear()

    def most_similar(self, evidence: FrameEvidence) -> tuple[int, float]:
        """Return ``(index, correlation)`` of the held frame most like ``evidence``.

        ``(-1, -inf)`` when empty.
        """
        best, sim = -1, float("-inf")
        for i, f in enumerate(self._frames):
            s = descriptor_similarity(f.descriptor, evidence.descriptor)
            if s > sim:
                best, sim = i, s
        return best, sim

    def add(self, evidence: FrameEvidence) -> str:
        """Offer a frame; returns one of :data:`ADD_OUTCOMES` (also in ``last_outcome``)."""
        outcome = self._add(evidence)
        self.last_outcome = outcome
        return outcome

    def _add(self, evidence: FrameEvidence) -> str:
        if any(f.stamp_ns == evidence.stamp_ns for f in self._frames):
            return "duplicate"
        if not evidence.has_evidence:
            return "no_edges"
        changed = bool(self._frames) and (self._frames[0].width, self._frames[0].height) != (
            evidence.width, evidence.height)
        if changed:
            self._frames.clear()
        i, sim = self.most_similar(evidence)
        if i >= 0 and sim > self.diversity_threshold:
            del self._frames[i]
            self._frames.append(evidence)
            return "replaced_similar"
        self._frames.append(evidence)
        if len(self._frames) > self.max_frames:
            del self._frames[0]
            return "camera_changed" if changed else "evicted_oldest"
        return "camera_changed" if changed else "added"
