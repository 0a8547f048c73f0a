"""Per-point times of real drivers' PointCloud2 layouts (``conversions.pointcloud2_to_scan``).

Each driver's time field, with its name, datatype and reference, becomes ``LidarScan.times``:
float64 seconds relative to the header stamp. A field that is unreadable or implausible gives
``times`` None with a note (``conversions.TIME_NOTES``), never an error, and the points stay
as they were.
"""
from __future__ import annotations

import numpy as np
import pytest
from test_cloud_structure import cloud_msg as structured_cloud

from ros2_projfusion import conversions as C

sm = pytest.importorskip("sensor_msgs.msg")

STAMP = (1_700_000_123, 456_789_000)          # a header stamp in 2023, (sec, nanosec)
STAMP_S = STAMP[0] + STAMP[1] * 1e-9


def cloud_msg(columns: dict, datatypes: dict, height: int = 1, stamp=STAMP,
              pad: int = 0) -> "sm.PointCloud2":
    """Return ``test_cloud_structure.cloud_msg`` of ``columns`` stamped ``stamp``.

    ``pad`` bytes end each point (as drivers align).
    """
    return structured_cloud(columns, height, datatypes, point_pad=pad, stamp=stamp)


def sweep(n: int = 600, period: float = 0.1, seed: int = 0):
    """Return (xyz float32 (n, 3), rel times float64 (n,)) of a clockwise 10 Hz sweep."""
    rng = np.random.default_rng(seed)
    rel = np.sort(rng.uniform(0.0, period, n))
    az = np.pi - 2 * np.pi * rel / period
    r = rng.uniform(3, 60, n)
    xyz = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-2, 2, n)], 1)
    return xyz.astype(np.float32), rel


def xyz_cols(xyz):
    return {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}


def test_velodyne_time_float32_seconds():
    xyz, rel = sweep()
    t32 = rel.astype(np.float32)
    msg = cloud_msg({**xyz_cols(xyz), "intensity": np.ones(len(xyz)),
                     "ring": np.arange(len(xyz)) % 32, "time": t32},
                    {"ring": C.UINT16, "time": C.FLOAT32}, pad=2)
    scan = C.pointcloud2_to_scan(msg)
    assert scan.time_source == "time" and scan.times.dtype == np.float64
    np.testing.assert_array_equal(scan.times, t32.astype(np.float64))
    assert not any(k.startswith("time") for k in scan.notes)
    np.testing.assert_array_equal(scan.points[:, :3], xyz)


def test_velodyne_negative_times_before_an_end_stamp():
    """A driver that stamps the sweep's end gives times in [-period, 0]: relative, accepted."""
    xyz, rel = sweep()
    scan = C.pointcloud2_to_scan(cloud_msg({**xyz_cols(xyz), "time": rel - 0.1}, {}))
    np.testing.assert_allclose(scan.times, rel - 0.1, atol=1e-8)


def test_ouster_t_uint32_ns_organised_rows_restart():
    """Ouster: organised (rings × columns), ``t`` UINT32 ns; each row restarts at 0."""
    rows, cols = 4, 128
    ns = np.tile(np.arange(cols, dtype=np.uint32) * 781_250, rows)      # 100 ms / 128 columns
    xyz = np.random.default_rng(1).normal(0, 10, (rows * cols, 3)).astype(np.float32)
    msg = cloud_msg({**xyz_cols(xyz), "intensity": np.ones(rows * cols), "t": ns,
                     "reflectivity": np.zeros(rows * cols),
                     "ring": np.repeat(np.arange(rows), cols)},
                    {"t": C.UINT32, "reflectivity": C.UINT16, "ring": C.UINT16}, height=rows)
    scan = C.pointcloud2_to_scan(msg)
    assert scan.time_source == "t"
    np.testing.assert_allclose(scan.times, ns.astype(np.float64) / 1e9, rtol=0, atol=1e-12)
    assert scan.rings is not None and scan.ring_source == "field"


def test_hesai_timestamp_float64_absolute_seconds():
    xyz, rel = sweep()
    msg = cloud_msg({**xyz_cols(xyz), "intensity": np.ones(len(xyz)),
                     "timestamp": STAMP_S + rel, "ring": np.arange(len(xyz)) % 40},
                    {"timestamp": C.FLOAT64, "ring": C.UINT16})
    scan = C.pointcloud2_to_scan(msg)
    assert scan.time_source == "timestamp"
    # float64 seconds near 1.7e9 keep 0.24 µs
    np.testing.assert_allclose(scan.times, rel, rtol=0, atol=1e-6)


def test_livox_driver2_timestamp_float64_absolute_nanoseconds():
    xyz, rel = sweep()
    stamp_ns = STAMP[0] * 10**9 + STAMP[1]
    abs_ns = stamp_ns + np.round(rel * 1e9)
    msg = cloud_msg({**xyz_cols(xyz), "intensity": np.ones(len(xyz)), "tag": np.zeros(len(xyz)),
                     "line": np.arange(len(xyz)) % 4, "timestamp": abs_ns},
                    {"tag": C.UINT8, "line": C.UINT8, "timestamp": C.FLOAT64})
    scan = C.pointcloud2_to_scan(msg)
    assert scan.time_source == "timestamp"
    # float64 ns near 1.7e18 keep 256 ns
    np.testing.assert_allclose(scan.times, rel, rtol=0, atol=1e-6)


def test_livox_offset_time_uint32_ns():
    xyz, rel = sweep()
    ns = np.round(rel * 1e9).astype(np.uint32)
    scan = C.pointcloud2_to_scan(cloud_msg({**xyz_cols(xyz), "offset_time": ns},
                                           {"offset_time": C.UINT32}))
    assert scan.time_source == "offset_time"
    np.testing.assert_allclose(scan.times, ns / 1e9, rtol=0, atol=1e-12)


def test_times_follow_the_points_that_are_kept():
    xyz, rel = sweep()
    xyz = xyz.copy()
    xyz[::7, 1] = np.nan            # no return: dropped with its time
    scan = C.pointcloud2_to_scan(cloud_msg({**xyz_cols(xyz), "time": rel}, {}))
    keep = np.isfinite(xyz).all(1)
    assert len(scan.points) == keep.sum() == len(scan.times)
    np.testing.assert_allclose(scan.times, rel[keep].astype(np.float32), atol=1e-8)


def test_preferred_field_when_several():
    xyz, rel = sweep()
    ns = np.round(rel * 1e9).astype(np.uint32)
    scan = C.pointcloud2_to_scan(cloud_msg({**xyz_cols(xyz), "timestamp": STAMP_S + 5.0 + rel,
                                            "t": ns}, {"timestamp": C.FLOAT64, "t": C.UINT32}))
    assert scan.time_source == "t" and not scan.notes.keys() & C.TIME_NOTES.keys()


def test_no_time_field():
    xyz, _ = sweep()
    scan = C.pointcloud2_to_scan(cloud_msg({**xyz_cols(xyz), "intensity": np.ones(len(xyz))}, {}))
    assert scan.times is None and scan.time_source == ""
    assert not scan.notes.keys() & C.TIME_NOTES.keys()


@pytest.mark.parametrize("case,code", [
    ("nan", "time_not_finite"),
    ("span", "time_out_of_range"),            # 2 s of times: not one sweep
    ("absolute_in_relative", "time_out_of_range"),   # Velodyne `time` holding epoch seconds
    ("relative_in_absolute", "time_out_of_range"),   # `timestamp` holding 0..0.1 s
    ("constant", "time_constant"),
    ("float_t", "time_field_unsupported"),    # Ouster t as FLOAT32
    ("int_time", "time_field_unsupported"),   # Velodyne time as UINT32
    ("f32_timestamp", "time_field_unsupported"),  # absolute seconds in float32: 128 s steps
    ("junk_type", "time_field_unsupported"),  # datatype 9
    ("count2", "time_field_unsupported"),
])
def test_implausible_time_fields_are_noted_not_errors(case, code):
    xyz, rel = sweep()
    name, values, dt = "time", rel.copy(), C.FLOAT32
    if case == "nan":
        values[5] = np.nan
    elif case == "span":
        values = rel * 20.0
    elif case == "absolute_in_relative":
        name, values, dt = "time", STAMP_S + rel, C.FLOAT64
    elif case == "relative_in_absolute":
        name, values, dt = "timestamp", rel, C.FLOAT64
    elif case == "constant":
        values = np.full(len(rel), 0.05)
    elif case == "float_t":
        name = "t"
    elif case == "int_time":
        name, values, dt = "time", (rel * 1e9).astype(np.uint32), C.UINT32
    elif case == "f32_timestamp":
        name, values, dt = "timestamp", STAMP_S + rel, C.FLOAT32
    elif case == "junk_type":
        dt = 9
    msg = cloud_msg({**xyz_cols(xyz), "intensity": np.ones(len(xyz)), name: values}, {name: dt})
    if case == "count2":
        msg.fields[-1].count = 2
        msg.fields[-1].datatype = C.FLOAT32
    scan = C.pointcloud2_to_scan(msg)
    assert scan.times is None and scan.time_source == ""
    assert [k for k in scan.notes if k in C.TIME_NOTES] == [code]
    assert name in scan.notes[code]
    np.testing.assert_array_equal(scan.points[:, :3], xyz)
    # the points-only conversion ignores time fields, readable or not
    np.testing.assert_array_equal(C.pointcloud2_to_xyzi(msg)[:, :3], xyz)


def test_stamp_zero_with_relative_times():
    """Synthetic bags stamped at 0: relative fields still read; an absolute one is then relative."""
    xyz, rel = sweep()
    scan = C.pointcloud2_to_scan(cloud_msg({**xyz_cols(xyz), "timestamp": rel},
                                           {"timestamp": C.FLOAT64}, stamp=(0, 0)))
    np.testing.assert_allclose(scan.times, rel, atol=1e-12)
