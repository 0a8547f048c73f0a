"""The pipeline benchmark runs the node's path on a small drive and accounts for its stages.

Timings are not asserted (benchmarks print figures); what is checked is that the stages it
reports are the pipeline's own and add up to the frame's time.
"""
from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def result():
    from ros2_projfusion.bench.pipeline import bench_pipeline
    from ros2_projfusion.params import PipelineParams

    # geometry only (no model load) on a small drive: the same code path, seconds not minutes
    return bench_pipeline(frames=3, seed=3, params=PipelineParams(refine_network="never"),
                          image_size=(320, 96))


def test_every_frame_goes_through_conversion_sync_and_the_pipeline(result):
    assert result["frames"] == 3 and result["image"] == [320, 96]
    assert len(result["per_frame_ms"]) == 3 and sum(result["outcomes"].values()) == 3
    st = result["stages_ms"]
    for stage in ("conversion_ms", "sync_ms", "validate_ms", "lidar_edges_ms", "edge_maps_ms",
                  "evidence_ms", "refine_ms", "window_update_ms", "pipeline_ms", "frame_ms"):
        assert st[stage] > 0, stage
    assert "network_ms" not in st and result["network_frames"] == 0   # refine.network never
    # the parts fit in their wholes (medians over the same frames)
    # (the LiDAR edges run in a worker thread beside the edge maps: each fits in the evidence)
    assert max(st["lidar_edges_ms"], st["edge_maps_ms"]) <= st["evidence_ms"] * 1.05
    assert st["refine_ms"] <= st["window_update_ms"]
    assert st["pipeline_ms"] <= st["frame_ms"]
    # the frame figures are the statistics of the per-frame times, and the stage table's frame
    # time is their median too
    per_frame = np.array(result["per_frame_ms"])
    assert (per_frame > 0).all()
    assert result["median_ms"] == pytest.approx(np.median(per_frame), rel=1e-12)
    assert result["p95_ms"] == pytest.approx(np.percentile(per_frame, 95), rel=1e-12)
    assert result["mean_ms"] == pytest.approx(per_frame.mean(), rel=1e-12)
    assert st["frame_ms"] == pytest.approx(result["median_ms"], rel=1e-12)


def test_the_format_names_the_figures(result):
    from ros2_projfusion.bench.pipeline import format_pipeline

    text = format_pipeline(result)
    assert "3 frames 320x96" in text and f"median {result['median_ms']:.0f} ms" in text
    assert "refine_ms" in text
