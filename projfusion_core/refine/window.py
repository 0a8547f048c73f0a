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

**Effective views** (:meth:`EvidenceWindow.effective_views`). The descriptor test sees the
image, which traffic changes: a standing car's frames keep their slots as if they were
different views. How different two viewpoints are is read from the LiDAR evidence instead:
:func:`edge_overlap` is the weighted fraction of one frame's edge points along the rings
(``FrameEvidence.edges``, LiDAR frame) within one :data:`VIEW_VOXEL_M` voxel (5-10 cm) of the
other's, averaged over both directions; above :data:`VIEW_OVERLAP` the two frames are one
viewpoint. The effective count is the soft count ``Σ_f 1 / (frames f overlaps with, itself
included)`` (:func:`effective_view_count`): the number of frames when all are distinct, 1 when
all are one viewpoint. It is what the few-view rule and the covariance's ``view_std / √n``
count (``WindowedCalibrator``; the confidence's ``log_frames`` still counts the frames, see
``WindowedCalibrator.features``).
"""
from __future__ import annotations

import numpy as np

from .evidence import descriptor_similarity, FrameEvidence

__all__ = ["EvidenceWindow", "ADD_OUTCOMES", "VIEW_VOXEL_M", "VIEW_OVERLAP", "edge_overlap",
           "effective_view_count"]

ADD_OUTCOMES = ("added", "evicted_oldest", "replaced_similar", "duplicate", "camera_changed",
                "no_edges")

#: voxel edge (m) of :func:`edge_overlap`: a point matches when it lies in the voxel of one of
#: the other frame's points or in a neighbouring one (5-10 cm apart). Measured overlaps at 5 cm:
#: the shared KITTI drive's consecutive frames (0.1-0.28 m apart) 0.16-0.41, frames two apart
#: at most 0.19; the same KITTI scan with 1 cm / 2 cm noise on its points (edges found again)
#: 0.96-0.98 / 0.64-0.68 (2 cm noise breaks some of its inferred rings); a synthetic scene
#: scanned again with 2 cm noise 0.98, scanned from 2 / 5 / 10 / 20 / 50 cm further on
#: 0.89-0.99 / 0.63-0.89 / 0.40-0.59 / 0.15-0.38 / 0.09-0.10; consecutive synthetic drive
#: frames (other scenes) 0.01-0.04. With 10 cm voxels KITTI's consecutive frames (up to 0.86)
#: overlapped as much as a noisy rescan (0.80)
VIEW_VOXEL_M = 0.05
#: :func:`edge_overlap` above which two frames are one viewpoint: between KITTI's most
#: overlapping consecutive frames (0.41) and a 2 cm noisy rescan (0.64); on the synthetic
#: scenes it parts viewpoints about 10 cm apart
VIEW_OVERLAP = 0.5
_KEY_BIAS = 1 << 20          # voxel indices within ±2^20 (±52 km at 5 cm)
_NEIGHBOURS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)],
                       dtype=np.int64)


def _pack(q: np.ndarray) -> np.ndarray:
    """Pack (N, 3) int64 voxel indices into one int64 key each (21 bits per axis)."""
    q = q + _KEY_BIAS
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


class _EdgeVoxels:
    """A frame's along-ring edge points as voxel keys, and its dilated key set (sorted)."""

    def __init__(self, evidence: FrameEvidence, voxel_m: float = VIEW_VOXEL_M) -> None:
        edges = evidence.edges
        kind = np.asarray(edges.kind)
        sel = kind == 0
        if not sel.any():           # no edges along rings: all of them
            sel = np.ones(kind.shape, dtype=bool)
        xyz = np.asarray(edges.xyz, dtype=np.float64).reshape(-1, 3)[sel]
        q = np.floor(xyz / voxel_m).astype(np.int64)
        self.keys = _pack(q)
        self.weight = np.asarray(edges.weight, dtype=np.float64)[sel]
        self.near = np.unique(_pack((q[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)))

    def fraction_near(self, other: _EdgeVoxels) -> float:
        """Return the weighted fraction of these points in or beside a voxel of ``other``'s."""
        if self.keys.size == 0 or other.near.size == 0:
            return 0.0
        i = np.minimum(np.searchsorted(other.near, self.keys), other.near.size - 1)
        hit = other.near[i] == self.keys
        total = float(self.weight.sum())
        return float(self.weight[hit].sum() / total) if total > 0 else float(hit.mean())


def _overlap(va: _EdgeVoxels, vb: _EdgeVoxels) -> float:
    return 0.5 * (va.fraction_near(vb) + vb.fraction_near(va))


def edge_overlap(a: FrameEvidence, b: FrameEvidence, voxel_m: float = VIEW_VOXEL_M) -> float:
    """Return how much two frames' LiDAR edges coincide, in [0, 1] (see the module docstring).

    The weighted fraction of each frame's along-ring edge points (LiDAR frame) within one
    ``voxel_m`` voxel (metres) of the other's, averaged over both directions.
    """
    return _overlap(_EdgeVoxels(a, voxel_m), _EdgeVoxels(b, voxel_m))


def effective_view_count(overlap: np.ndarray, threshold: float = VIEW_OVERLAP) -> float:
    """Return ``Σ_f 1 / (frames f overlaps with, itself included)`` of an (n, n) overlap matrix.

    Frames f, g overlap when either entry of the pair is above ``threshold``; 0 for no frames.
    """
    m = np.asarray(overlap, dtype=np.float64) > threshold
    if m.size == 0:
        return 0.0
    m = m | m.T
    np.fill_diagonal(m, True)
    return float(np.sum(1.0 / m.sum(axis=1)))


class EvidenceWindow:
    """Up to ``max_frames`` frames' evidence, chosen for diversity (see the module docstring).

    Args:
        max_frames: slots (>= 1).
        diversity_threshold: descriptor correlation in (−1, 1] above which a new frame counts
            as the same view as a held one; > 1 disables the test.
        view_overlap: :func:`edge_overlap` above which two held frames count as one viewpoint
            in :meth:`effective_views`; >= 1 counts every frame.
    """

    def __init__(self, max_frames: int = 20, diversity_threshold: float = 0.9,
                 view_overlap: float = VIEW_OVERLAP) -> None:
        if int(max_frames) < 1:
            raise ValueError(f"EvidenceWindow: max_frames must be >= 1, got {max_frames}")
        self.max_frames = int(max_frames)
        self.diversity_threshold = float(diversity_threshold)
        self.view_overlap = float(view_overlap)
        self._frames: list[FrameEvidence] = []
        self.last_outcome = ""
        # effective views: per held frame (by identity) its voxels, per pair their overlap
        self._voxels: dict[int, tuple[FrameEvidence, _EdgeVoxels]] = {}
        self._overlaps: dict[tuple[int, int], float] = {}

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
        self._voxels.clear()
        self._overlaps.clear()

    def _voxels_of(self, f: FrameEvidence) -> _EdgeVoxels:
        held = self._voxels.get(id(f))
        if held is None or held[0] is not f:
            held = (f, _EdgeVoxels(f))
            self._voxels[id(f)] = held
        return held[1]

    def overlaps(self) -> np.ndarray:
        """Return the (n, n) :func:`edge_overlap` matrix of the held frames, oldest first.

        Cached per pair of held frames; the diagonal is 1.
        """
        ids = [id(f) for f in self._frames]
        keep = set(ids)                     # forget frames that left
        self._voxels = {k: v for k, v in self._voxels.items() if k in keep}
        self._overlaps = {k: v for k, v in self._overlaps.items()
                          if k[0] in keep and k[1] in keep}
        n = len(self._frames)
        out = np.eye(n)
        for i in range(n):
            for j in range(i + 1, n):
                key = (ids[i], ids[j])
                if key not in self._overlaps:
                    self._overlaps[key] = _overlap(self._voxels_of(self._frames[i]),
                                                   self._voxels_of(self._frames[j]))
                out[i, j] = out[j, i] = self._overlaps[key]
        return out

    def effective_views(self) -> float:
        """Return the number of different viewpoints the held frames give (module docstring).

        Between 1 and ``len(self)`` (0 when empty); ``len(self)`` when no two held frames'
        LiDAR edges overlap above ``view_overlap``.
        """
        if len(self._frames) < 2 or self.view_overlap >= 1.0:
            return float(len(self._frames))
        return effective_view_count(self.overlaps(), self.view_overlap)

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
            self.clear()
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
