"""The counters of a pipeline (:class:`PipelineStats`), as ``~/diagnostics`` reports them."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class PipelineStats:
    """Counters of a pipeline (read a consistent copy with ``CalibrationPipeline.stats``)."""

    frames_processed: int = 0  # frames given to process()
    rectified: int = 0  # frames whose image was undistorted (CameraInfo D ≠ 0) before use
    estimates: int = 0  # finite estimates produced
    accepted: int = 0  # estimates the fusion accepted
    rejected: dict[str, int] = field(default_factory=dict)  # frames/messages by reason
    not_accepted: dict[str, int] = field(default_factory=dict)  # estimates refused by the fusion
    # frames whose cloud's rings / intensity were not used (the frame was), by note code
    cloud_notes: dict[str, int] = field(default_factory=dict)
    last_error: str = ""  # the latest rejection, "<reason>: <detail>"
    last_reason: str = ""  # reason of the latest processed frame ("" = accepted)
    last_confidence: float | None = None
    last_stamp_ns: int | None = None
    last_latency_ms: float | None = None
    mean_latency_ms: float | None = None
    max_latency_ms: float | None = None
    resets: int = 0
    # motion compensation (``motion.py``): the mode, frames whose points were moved to the
    # image's stamp, frames left as they are by reason, the time offset used (s) and the
    # ego speed (m/s) of the latest compensated frame, median and max over them
    motion_compensation: str = "off"
    motion_compensated: int = 0
    motion_not_compensated: dict[str, int] = field(default_factory=dict)
    motion_last_reason: str = ""  # why the latest frame was not compensated ("" = it was)
    motion_time_offset_s: float = 0.0
    motion_last_speed_mps: float | None = None
    motion_median_speed_mps: float | None = None
    motion_max_speed_mps: float | None = None

    @property
    def rejected_total(self) -> int:
        return int(sum(self.rejected.values()))

    def copy(self) -> "PipelineStats":
        c = PipelineStats(**self.__dict__)
        c.rejected = dict(self.rejected)
        c.not_accepted = dict(self.not_accepted)
        c.cloud_notes = dict(self.cloud_notes)
        c.motion_not_compensated = dict(self.motion_not_compensated)
        return c

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["rejected"] = dict(self.rejected)
        d["not_accepted"] = dict(self.not_accepted)
        d["cloud_notes"] = dict(self.cloud_notes)
        d["motion_not_compensated"] = dict(self.motion_not_compensated)
        d["rejected_total"] = self.rejected_total
        return d
