"""The scan structure real LiDAR drivers publish: ring fields, organised clouds, intensities.

``conversions.pointcloud2_to_scan`` reads the ring index (``ring`` / ``channel`` field, or an
organised cloud's rows), the pipeline checks it and hands it to the refinement's evidence;
what cannot be used is noted and counted, never an error.
"""
from __future__ import annotations

from conftest import require_shared
import numpy as np
import pytest

from node_helpers import geometry_pipeline, synthetic_frame, T_LIDAR_TO_CAM
from projfusion_core.refine import windowed
from projfusion_core.refine.evidence import FrameEvidence
from ros2_projfusion import conversions as C
from ros2_projfusion.pipeline import PipelineFrame
from ros2_projfusion.pipeline.validation import CLOUD_NOTES, ring_problem

sm = pytest.importorskip("sensor_msgs.msg")

# PointField datatype -> numpy type, written independently of the conversion's table
NP = {C.INT8: "i1", C.UINT8: "u1", C.INT16: "i2", C.UINT16: "u2", C.INT32: "i4",
      C.UINT32: "u4", C.FLOAT32: "f4", C.FLOAT64: "f8"}


def cloud_msg(columns: dict, height: int = 1, datatypes: dict | None = None,
              counts: dict | None = None, row_pad: int = 0, point_pad: int = 0,
              stamp: tuple[int, int] = (0, 0)) -> "sm.PointCloud2":
    """Return a PointCloud2 of ``columns`` (name -> H·W values), packed in order, little-endian.

    ``datatypes`` gives a field's PointField datatype (default FLOAT32); a datatype outside
    1..8 is written as 4 junk bytes. ``point_pad`` bytes end each point (as drivers align),
    ``row_pad`` bytes each row; ``stamp``: the header stamp (sec, nanosec).
    """
    datatypes = dict(datatypes or {})
    counts = dict(counts or {})
    n = len(next(iter(columns.values())))
    width = n // height
    names, formats, offsets, fields, off = [], [], [], [], 0
    for name in columns:
        dt = datatypes.get(name, C.FLOAT32)
        fmt = "<" + NP.get(dt, "u4")
        names.append(name)
        formats.append(fmt)
        offsets.append(off)
        fields.append(sm.PointField(name=name, offset=off, datatype=dt,
                                    count=counts.get(name, 1)))
        off += np.dtype(fmt).itemsize
    point_step = off + point_pad
    rec = np.zeros(n, np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                "itemsize": point_step}))
    for name, values in columns.items():
        rec[name] = values
    rows = rec.view(np.uint8).reshape(height, width * point_step)
    rows = np.concatenate([rows, np.full((height, row_pad), 0xCD, np.uint8)], axis=1)
    msg = sm.PointCloud2(height=height, width=width, fields=fields, is_bigendian=False,
                         point_step=point_step, row_step=width * point_step + row_pad,
                         is_dense=False)
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.data = rows.tobytes()
    return msg


def scan_points(rings: int = 16, per_ring: int = 200, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Return x, y, z (metres, z up) of a scan ring after ring, its ring index, intensities."""
    rng = np.random.default_rng(seed)
    el = np.radians(np.repeat(np.linspace(-15.0, 15.0, rings), per_ring))
    az = np.radians(np.tile(np.linspace(-180.0, 179.0, per_ring), rings))
    r = rng.uniform(5.0, 30.0, el.size)
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    ring = np.repeat(np.arange(rings), per_ring)
    return xyz.astype(np.float32), ring, rng.uniform(0, 100, el.size).astype(np.float32)


# ------------------------------------------------------------------------------ conversion
@pytest.mark.parametrize("name,datatype", [("ring", C.UINT16), ("ring", C.UINT8),
                                           ("ring", C.INT32), ("ring", C.FLOAT32),
                                           ("channel", C.UINT16), ("ring", C.FLOAT64)])
def test_ring_field_comes_out_as_written(name, datatype):
    xyz, _, inten = scan_points()
    rng = np.random.default_rng(1)
    written = rng.integers(0, 128, len(xyz))         # any labels: read back, not inferred
    xyz[7] = np.nan                                  # dropped, with its ring
    msg = cloud_msg({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": inten,
                     name: written}, datatypes={name: datatype})
    scan = C.pointcloud2_to_scan(msg)
    keep = np.ones(len(xyz), bool)
    keep[7] = False
    assert scan.ring_source == "field" and scan.notes == {}
    assert scan.rings.dtype == np.int64
    np.testing.assert_array_equal(scan.rings, written[keep])
    np.testing.assert_array_equal(scan.points[:, :3], xyz[keep])
    np.testing.assert_array_equal(scan.points[:, 3], inten[keep])
    # the points alone are what they always were
    np.testing.assert_array_equal(C.pointcloud2_to_xyzi(msg), scan.points)


def test_organised_rows_become_rings_with_padding():
    xyz, ring, inten = scan_points(rings=8, per_ring=30)
    xyz[40] = np.inf
    msg = cloud_msg({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": inten},
                    height=8, row_pad=5)
    scan = C.pointcloud2_to_scan(msg)
    keep = np.isfinite(xyz).all(axis=1)
    assert scan.ring_source == "rows" and scan.notes == {}
    np.testing.assert_array_equal(scan.rings, ring[keep])
    assert len(scan.rings) == len(scan.points) == keep.sum()
    # a ring field wins over the rows
    field = (ring * 3) % 8
    msg = cloud_msg({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "ring": field},
                    height=8, datatypes={"ring": C.UINT16})
    scan = C.pointcloud2_to_scan(msg)
    assert scan.ring_source == "field"
    np.testing.assert_array_equal(scan.rings, field[keep])


def test_unorganised_cloud_without_ring_field_has_no_rings():
    xyz, _, inten = scan_points()
    scan = C.pointcloud2_to_scan(cloud_msg({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                            "intensity": inten}))
    assert scan.rings is None and scan.ring_source == "" and scan.notes == {}


@pytest.mark.parametrize("datatype,count,values,code", [
    (0, 1, None, "ring_field_unsupported"),          # no PointField datatype
    (9, 1, None, "ring_field_unsupported"),
    (C.UINT16, 2, None, "ring_field_unsupported"),   # two values a point
    (C.FLOAT32, 1, "half", "ring_field_unsupported"),  # not integers
    (C.FLOAT32, 1, "nan", "ring_out_of_range"),
    (C.INT8, 1, "negative", "ring_out_of_range"),
    (C.UINT16, 1, "huge", "ring_out_of_range"),      # beyond MAX_RINGS (e.g. 65535 = invalid)
])
def test_bad_ring_fields_are_noted_not_errors(datatype, count, values, code):
    xyz, ring, inten = scan_points()
    vals = {None: ring, "half": ring + 0.5, "nan": np.where(ring == 3, np.nan, ring),
            "negative": ring - 1, "huge": np.where(ring == 3, 65535, ring)}[values]
    msg = cloud_msg({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": inten,
                     "ring": vals}, datatypes={"ring": datatype})
    if count != 1:
        msg.fields[-1].count = count
    scan = C.pointcloud2_to_scan(msg)
    assert scan.rings is None and scan.ring_source == ""
    assert list(scan.notes) == [code] and "ring" in scan.notes[code]
    assert code in CLOUD_NOTES
    np.testing.assert_array_equal(scan.points[:, :3], xyz)


def test_too_many_rows_are_not_rings():
    n = 1100 * 2
    xyz = np.random.default_rng(2).normal(0, 10, (n, 3)).astype(np.float32)
    scan = C.pointcloud2_to_scan(cloud_msg({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]},
                                           height=1100))
    assert scan.rings is None and "rows_not_rings" in scan.notes
    assert "intensity_missing" in scan.notes and len(scan.points) == n


@pytest.mark.parametrize("fill,code", [(0.0, "intensity_all_zero"),
                                       (np.nan, "intensity_not_finite"),
                                       (None, "intensity_missing")])
def test_intensity_that_carries_nothing_is_noted(fill, code):
    xyz, _, _ = scan_points()
    cols = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    if fill is not None:
        cols["intensity"] = np.full(len(xyz), fill, np.float32)
    scan = C.pointcloud2_to_scan(cloud_msg(cols))
    assert list(scan.notes) == [code]
    assert len(scan.points) == len(xyz) and not scan.points[:, 3].any()


# ------------------------------------------------------------------------------ ring checks
def test_ring_problem_tells_rings_from_labels_that_are_not():
    xyz, ring, _ = scan_points(rings=32, per_ring=300)
    assert ring_problem(xyz, ring) == ("", "")
    assert ring_problem(xyz, ring, "rows") == ("", "")
    assert ring_problem(xyz, 31 - ring, "rows") == ("", "")     # top row first (Ouster)
    # a tilted mount (8°) keeps its rings
    t = np.radians(8.0)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    assert ring_problem(xyz @ R.T, ring) == ("", "")
    # a driver that leaves the field at 0; random labels; one point per ring
    assert ring_problem(xyz, np.zeros_like(ring))[0] == "rings_not_scan"
    rand = np.random.default_rng(3).integers(0, 32, ring.size)
    assert ring_problem(xyz, rand)[0] == "rings_not_scan"
    assert ring_problem(xyz, np.arange(ring.size) % 1000)[0] == "rings_not_scan"
    # rows that are rings out of elevation order (a laser-id numbering, not row = ring)
    perm = np.random.default_rng(4).permutation(32)
    assert ring_problem(xyz, perm[ring])[0] == ""                # a field may number any way
    assert ring_problem(xyz, perm[ring], "rows")[0] == "rows_not_rings"
    # rows that are azimuth sectors (every laser in each row)
    sectors = np.tile(np.repeat(np.arange(30), 10), 32)
    assert ring_problem(xyz, sectors, "rows")[0] == "rows_not_rings"
    assert ring_problem(xyz, ring[:-1])[0] == "ring_length_mismatch"
    assert ring_problem(xyz, ring - 1)[0] == "ring_out_of_range"


# ------------------------------------------------------------------------------ pipeline
class EvidenceSpy:
    """Records the rings every FrameEvidence of the refinement is built with."""

    def __init__(self, monkeypatch):
        self.rings, self.evidence = [], []
        spy = self

        class Spied(FrameEvidence):

            def __init__(self, *args, **kwargs):
                spy.rings.append(kwargs.get("rings"))
                super().__init__(*args, **kwargs)
                spy.evidence.append((args, kwargs, self))

        monkeypatch.setattr(windowed, "FrameEvidence", Spied)


def ring_frame(rings_of=lambda r: r, n_points=3000, far=True, **kw):
    """Return a synthetic frame (16 rings, ring after ring) with rings; one point at 2 km."""
    image, points, K = synthetic_frame(n_points=n_points, seed=5)
    per_ring = -(-n_points // 16)
    ring = np.arange(n_points) // per_ring
    if far:                                         # dropped by usable_points, with its ring
        points[10, :3] = (2000.0, 0.0, 0.0)
    frame = PipelineFrame.from_frame(type("F", (), {"image": image, "points": points, "K": K})(),
                                     stamp_ns=1_000_000_000)
    frame.rings = rings_of(ring)
    for k, v in kw.items():
        setattr(frame, k, v)
    return frame, ring


def test_pipeline_hands_the_rings_to_the_evidence(monkeypatch):
    spy = EvidenceSpy(monkeypatch)
    p = geometry_pipeline(T_LIDAR_TO_CAM)
    labels = lambda r: (r * 5) % 16 + 100            # noqa: E731 - labels, not storage order
    frame, ring = ring_frame(labels, ring_source="field")
    est = p.process(frame)
    keep = np.ones(len(ring), bool)
    keep[10] = False
    assert len(spy.rings) == 1 and spy.rings[0] is not None
    np.testing.assert_array_equal(spy.rings[0], labels(ring)[keep])
    args, kwargs, ev = spy.evidence[0]
    assert len(args[1]) == len(spy.rings[0])          # aligned with the points it got
    assert est.ring_source == "field" and est.cloud_notes == {}
    assert p.stats.cloud_notes == {}
    # the evidence's edges are those computed with the given rings
    ref = FrameEvidence(*args, **kwargs)
    np.testing.assert_array_equal(ev.edges.xyz, ref.edges.xyz)
    np.testing.assert_array_equal(ev.edges.weight, ref.edges.weight)


def test_pipeline_ignores_rings_that_are_not_with_a_counted_reason(monkeypatch):
    spy = EvidenceSpy(monkeypatch)
    p = geometry_pipeline(T_LIDAR_TO_CAM)
    frame, _ = ring_frame(np.zeros_like, ring_source="field",
                          cloud_notes={"intensity_all_zero": "all 0"})
    est = p.process(frame)
    assert est.reason != "rings_not_scan" and spy.rings == [None]      # used, rings inferred
    assert set(est.cloud_notes) == {"rings_not_scan", "intensity_all_zero"}
    assert "mix elevations" in est.cloud_notes["rings_not_scan"]
    frame, _ = ring_frame(lambda r: r[:-3], ring_source="field")
    frame.image_stamp_ns += 100_000_000
    est = p.process(frame)
    assert list(est.cloud_notes) == ["ring_length_mismatch"] and spy.rings[-1] is None
    assert p.stats.cloud_notes == {"rings_not_scan": 1, "intensity_all_zero": 1,
                                   "ring_length_mismatch": 1}
    assert p.stats.as_dict()["cloud_notes"] == p.stats.cloud_notes


def test_message_to_evidence(monkeypatch):
    """An Ouster-like organised cloud (row = ring, padded rows) through to the evidence."""
    spy = EvidenceSpy(monkeypatch)
    image, points, K = synthetic_frame(n_points=3008, seed=6)      # 16 rows of 188
    msg = cloud_msg({"x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
                     "intensity": points[:, 3] * 3000.0}, height=16, row_pad=12)
    scan = C.pointcloud2_to_scan(msg)
    frame = PipelineFrame(image=image, points=scan.points, intrinsics=PipelineFrame.from_frame(
        type("F", (), {"image": image, "points": points, "K": K})()).intrinsics,
        image_stamp_ns=1, rings=scan.rings, ring_source=scan.ring_source,
        cloud_notes=scan.notes)
    est = geometry_pipeline(T_LIDAR_TO_CAM).process(frame)
    assert est.ring_source == "rows" and est.cloud_notes == {}
    np.testing.assert_array_equal(spy.rings[0], np.arange(3008) // 188)


# ------------------------------------------------------------------------------ real data
def test_nuscenes_ring_column_passes_through():
    """The nuScenes LIDAR_TOP (.pcd.bin: float32 x, y, z, intensity, ring) as a PointCloud2."""
    d = require_shared("data/real/nuscenes_sample")
    files = sorted(d.glob("*LIDAR_TOP*.pcd.bin"))
    assert files, f"no LIDAR_TOP .pcd.bin in {d}"
    raw = np.fromfile(files[0], np.float32).reshape(-1, 5)
    msg = cloud_msg({"x": raw[:, 0], "y": raw[:, 1], "z": raw[:, 2], "intensity": raw[:, 3],
                     "ring": raw[:, 4]})
    scan = C.pointcloud2_to_scan(msg)
    keep = np.isfinite(raw[:, :3]).all(axis=1)
    assert scan.ring_source == "field" and scan.notes == {}
    np.testing.assert_array_equal(scan.rings, raw[keep, 4].astype(np.int64))
    assert np.unique(scan.rings).size == 32                 # the HDL-32E's lasers
    assert ring_problem(scan.points, scan.rings) == ("", "")
    # as an int field too (a driver's uint16)
    msg = cloud_msg({"x": raw[:, 0], "y": raw[:, 1], "z": raw[:, 2],
                     "ring": raw[:, 4].astype(np.uint16)}, datatypes={"ring": C.UINT16})
    np.testing.assert_array_equal(C.pointcloud2_to_scan(msg).rings, scan.rings)


def _spiral_scan(start_deg: float, rising: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Return a 16-ring scan (−15…15°, 2° apart) of a room, each ring stored from ``start_deg``.

    Rings one after another, each a full turn from the same azimuth (as the synthetic world's
    from 0°, a driver's from anywhere): returns the points and each one's true ring.
    """
    turn = np.radians(np.arange(0.0, 360.0, 0.2))
    az = np.radians(start_deg) + (turn if rising else -turn)
    pts, truth = [], []
    for k, el in enumerate(np.radians(np.arange(-15.0, 16.0, 2.0))):
        d = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el),
                      np.full_like(az, np.sin(el))], 1)
        # a 30 × 16 m room around the sensor, a 4 m box in it ahead
        t = np.min(np.stack([15.0 / np.maximum(np.abs(d[:, 0]), 1e-9),
                             8.0 / np.maximum(np.abs(d[:, 1]), 1e-9),
                             2.0 / np.maximum(np.abs(d[:, 2]), 1e-9)], 1), 1)
        box = (np.abs(np.degrees(np.arctan2(d[:, 1], d[:, 0])) - 20.0) < 8.0)
        t = np.where(box, np.minimum(t, 6.0 / np.maximum(d[:, 0], 1e-9)), t)
        pts.append(d * t[:, None])
        truth.append(np.full(len(az), k))
    return np.concatenate(pts).astype(np.float32), np.concatenate(truth)


@pytest.mark.parametrize("start_deg, rising", [(0.0, True), (37.0, True), (-100.0, False),
                                               (180.0, False), (-179.9, True)])
def test_rings_stored_from_any_azimuth_are_found(start_deg, rising):
    """The storage order's rings are found wherever the scanner starts them.

    (Issue 31: the synthetic rings start ahead, at 0°, and each inferred ring used to join two
    there, at the image's centre.)
    """
    from projfusion_core.signal.depth_edges import scan_rings
    P, truth = _spiral_scan(start_deg, rising)
    rings = scan_rings(P)
    assert len(np.unique(rings)) == 16
    pairs = set(zip(rings.tolist(), truth.tolist()))
    assert len(pairs) == 16, "a label holds points of two rings"


def test_synthetic_scans_have_no_seam_of_edges_ahead():
    """No column of depth edges lies on the flat road straight ahead.

    Every synthetic ring starts there (before: 18-31 edge points in that band, a median of 1-3
    in other bands as wide).
    """
    from projfusion_core.data.synthetic import StreetScene, synthetic_config
    from projfusion_core.signal.depth_edges import view_edges
    for seed in (1, 2):
        f = StreetScene(seed, synthetic_config("kitti")).frame()
        e = view_edges(f.points, f.T_gt, f.K, f.width, f.height)
        az = np.degrees(np.arctan2(e.xyz[:, 1], e.xyz[:, 0]))
        road = e.xyz[:, 2] < -1.5
        assert ((az > -0.6) & (az < 0.1) & road).sum() <= 4
