"""Real-data loaders (KITTI, nuScenes, OpenCalib, PCD) and preprocessing.

Reads ``../shared/data/real`` (never copied into the repository); the tests that need it skip
when it is absent, and fail under ``CI=true``.
"""
from __future__ import annotations

import os
from pathlib import Path
import struct
import sys

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

try:
    from conftest import require_shared
except ImportError:  # conftest not there: the same behaviour, locally
    def require_shared(relpath=""):
        p = REPO.parent / "shared" / relpath
        if not p.exists():
            msg = f"reference data not found: {p} (expected ../shared beside the repository)"
            if os.environ.get("CI", "").strip().lower() == "true":
                pytest.fail(msg + "; CI=true, so missing data is an error", pytrace=False)
            pytest.skip(msg)
        return p

from projfusion_core.data import (kitti, nuscenes, opencalib, pcd,  # noqa: E402
                                  preprocessing as pp, real)
from projfusion_core.data.frame import Frame  # noqa: E402

# the loaders read PNG/JPEG through OpenCV; a skip here fails under CI=true (test/conftest.py)
cv2 = pytest.importorskip("cv2", reason="the loaders read PNG/JPEG through OpenCV (opencv-python)")


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_root() -> Path:
    return require_shared("data/real")


@pytest.fixture(scope="module")
def frames(real_root) -> dict[str, Frame]:
    return {f.frame_id: f for f in real.load_real_frames(real_root)}


def in_image_fraction(frame: Frame, T=None) -> float:
    """Fraction of the points with positive depth whose projection lands inside the image.

    The projection is with distortion, if any.
    """
    T = frame.T_gt if T is None else T
    uv, z = pp.project_points(frame.points, T, frame.K, frame.D, frame.distortion_model)
    pos = z > 0
    inside = pos & (uv[:, 0] >= 0) & (uv[:, 0] < frame.width) & (uv[:, 1] >= 0) & \
        (uv[:, 1] < frame.height)
    return float(inside.sum() / pos.sum())


def is_rigid(T) -> bool:
    R = T[:3, :3]
    return T.shape == (4, 4) and np.allclose(R @ R.T, np.eye(3), atol=1e-4) and \
        abs(np.linalg.det(R) - 1) < 1e-4 and np.allclose(T[3], [0, 0, 0, 1])


def mat_to_quat(R) -> list[float]:
    """[w, x, y, z] of a rotation matrix (test-side inverse of nuScenes' rotation records)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2 * np.sqrt(1 + tr)
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2 * np.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return list(np.asarray(q) / np.linalg.norm(q))


# ----------------------------------------------------------------------------------------------
# every real frame
# ----------------------------------------------------------------------------------------------
def test_load_real_frames_inventory(frames):
    ids = list(frames)
    assert sum(i.startswith("kitti_object/") for i in ids) == 3
    assert sum(i.startswith("nuscenes_sample/") for i in ids) == 6
    assert sum(i.startswith("opencalib/") for i in ids) == 2
    for f in frames.values():
        assert f.image.dtype == np.uint8 and f.image.ndim == 3 and f.image.shape[2] == 3
        assert f.points.dtype == np.float32 and f.points.ndim == 2 and f.points.shape[1] == 4
        assert len(f.points) > 30_000
        assert np.isfinite(f.points).all()
        assert 0.0 <= f.points[:, 3].min() and f.points[:, 3].max() <= 1.0
        assert f.points[:, 3].max() > 0.3, f"{f.frame_id}: intensities look unscaled/empty"
        assert f.K.shape == (3, 3) and f.K.dtype == np.float64
        assert f.T_gt is not None and f.T_gt.dtype == np.float64 and is_rigid(f.T_gt)


def test_load_real_frames_camera_subset(real_root):
    fr = real.load_real_frames(real_root, nuscenes_cameras=["CAM_FRONT"])
    assert [f.meta["camera"] for f in fr if f.meta["dataset"] == "nuscenes"] == ["CAM_FRONT"]
    assert len(fr) == 6
    only = real.load_real_frames(real_root, kinds=["opencalib"])
    assert [f.frame_id for f in only] == ["opencalib/auto_calib_1", "opencalib/manual_calib"]


def test_frame_ids_name_their_folder_and_are_unique_across_real_and_rigs():
    """``shared/data``: the frames of real/ and rigs/, each id its folder plus the frame.

    The two KITTI-layout rigs used to give the same ids (``kitti_object/000000``...); the
    KITTI odometry drive of sequences/ comes only when asked, projfusion_protocol/ gives nothing.
    """
    data = require_shared("data")
    frames = real.load_real_frames(data)
    ids = [f.frame_id for f in frames]
    assert len(ids) == len(set(ids)) == 17
    rigs = {}
    for f in frames:
        assert f.frame_id.startswith(f.meta["rig"] + "/")
        rigs[f.meta["rig"]] = rigs.get(f.meta["rig"], 0) + 1
    assert rigs == {"real/kitti_object": 3, "real/nuscenes_sample": 6, "real/opencalib": 2,
                    "rigs/dgp_ddad_scene_01": 3, "rigs/sustech_points": 3}
    assert {"rigs/dgp_ddad_scene_01/000000", "rigs/sustech_points/000000",
            "real/kitti_object/000001", "real/nuscenes_sample/CAM_FRONT",
            "real/opencalib/manual_calib"} <= set(ids)
    # a single data-set folder as root: its name alone, as below its parent
    one = real.load_real_frames(data / "rigs" / "dgp_ddad_scene_01")
    assert [f.frame_id for f in one] == [f"dgp_ddad_scene_01/00000{i}" for i in range(3)]
    assert real.find_real_datasets(data / "projfusion_protocol") == []
    kinds = [k for k, _ in real.find_real_datasets(data)]
    assert "kitti_odometry" not in kinds and len(kinds) == 6     # 2 OpenCalib sample folders
    seq = [d for k, d in real.find_real_datasets(data, sequences=True) if k == "kitti_odometry"]
    assert [d.name for d in seq] == ["kitti_raw_2011_09_26"]


def test_sequence_folders_only_when_asked(tmp_path):
    """A KITTI odometry folder below the root: left out by default, in when asked."""
    for k in ("00", "01"):
        d = tmp_path / "sequences" / k
        (d / "velodyne").mkdir(parents=True)
        (d / "image_2").mkdir()
        (d / "calib.txt").write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    assert real.find_real_datasets(tmp_path) == []
    assert [d.name for _, d in real.find_real_datasets(tmp_path, sequences=True)] == ["00", "01"]
    assert [k for k, _ in real.find_real_datasets(tmp_path / "sequences" / "01")] == \
        ["kitti_odometry"]                               # the folder itself: asked by name
    assert real.find_real_datasets(tmp_path, sequences=False) == []


# README: KITTI 30–33 % of the points with positive depth, nuScenes ≈ 25 % (front camera),
# OpenCalib 23–26 % with distortion applied.
EXPECTED_FRACTION = {
    "kitti_object/000000": (0.28, 0.35),
    "kitti_object/000001": (0.28, 0.35),
    "kitti_object/000002": (0.28, 0.35),
    "nuscenes_sample/CAM_FRONT": (0.22, 0.28),
    "opencalib/auto_calib_1": (0.21, 0.28),
    "opencalib/manual_calib": (0.21, 0.28),
}


@pytest.mark.parametrize("frame_id", sorted(EXPECTED_FRACTION))
def test_in_image_fraction_with_reference_extrinsic(frames, frame_id):
    f = frames[frame_id]
    lo, hi = EXPECTED_FRACTION[frame_id]
    frac = in_image_fraction(f)
    assert lo <= frac <= hi, f"{frame_id}: {frac:.4f} of the points land in the image"
    # a frame / convention mix-up (the inverse transform used as T_cl) breaks the figure
    assert not lo <= in_image_fraction(f, np.linalg.inv(f.T_gt)) <= hi


def test_plumb_bob_projection_matches_opencv(frames):
    for fid in ("opencalib/auto_calib_1", "opencalib/manual_calib"):
        f = frames[fid]
        assert f.distortion_model == "plumb_bob" and f.D.shape == (5,) and np.any(f.D)
        uv, z = pp.project_points(f.points, f.T_gt, f.K, f.D, f.distortion_model)
        pos = z > 0
        inside = pos & (uv[:, 0] >= 0) & (uv[:, 0] < f.width) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < f.height)
        rvec, _ = cv2.Rodrigues(f.T_gt[:3, :3])
        ref, _ = cv2.projectPoints(f.points[inside, :3].astype(np.float64), rvec,
                                   f.T_gt[:3, 3].copy(), f.K, f.D)
        # cv2.Rodrigues re-orthonormalises the (rounded) rotation: sub-pixel agreement only
        assert np.abs(ref[:, 0] - uv[inside]).max() < 0.01
        # the distortion matters: without it a visible share of points moves by > 2 px
        uv0, _ = pp.project_points(f.points[inside], f.T_gt, f.K)
        assert np.mean(np.linalg.norm(uv0 - uv[inside], axis=1) > 2) > 0.1


# ----------------------------------------------------------------------------------------------
# KITTI
# ----------------------------------------------------------------------------------------------
def test_kitti_object_two_calibration_days(real_root):
    ds = kitti.KittiObject(real_root / "kitti_object")
    assert ds.frame_ids == ["000000", "000001", "000002"] and len(ds) == 3
    K0, T0, c0 = ds.calibration(0)
    K1, T1, _ = ds.calibration(1)
    K2, T2, _ = ds.calibration(-1)
    assert K0[0, 0] == pytest.approx(707.0493) and K1[0, 0] == pytest.approx(721.5377)
    assert K2[0, 0] == pytest.approx(721.5377) and np.allclose(T1, T2)
    assert not np.allclose(T0, T1, atol=1e-3)
    assert c0["P2"].shape == (3, 4) and c0["R0_rect"].shape == (3, 3)
    assert c0["Tr_velo_to_cam"].shape == (3, 4) and c0["Tr_imu_to_velo"].shape == (3, 4)
    # K·(T·x) reproduces KITTI's own chain P2·R0_rect·Tr_velo_to_cam·x
    x = np.array([[10.0, 2.0, -1.0, 1.0], [30.0, -5.0, 0.5, 1.0]]).T
    R0, Tr = np.eye(4), np.eye(4)
    R0[:3, :3], Tr[:3] = c0["R0_rect"], c0["Tr_velo_to_cam"]
    a = c0["P2"] @ R0 @ Tr @ x
    b = K0 @ (T0 @ x)[:3]
    assert np.allclose(a[:2] / a[2], b[:2] / b[2], atol=1e-9)
    f = ds[0]
    assert f.frame_id == "kitti_object/000000" and (f.width, f.height) == (1224, 370)
    assert f.distortion_model == "" and f.D.size == 0
    with pytest.raises(IndexError):
        ds[3]


def test_parse_kitti_calib_rejects_empty(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("nothing here\n")
    with pytest.raises(ValueError, match="bad.txt"):
        kitti.parse_kitti_calib(p)


def test_kitti_odometry_layout(tmp_path, real_root):
    """An odometry sequence built from a real object frame: T = [I | K⁻¹·P2[:,3]]·Tr."""
    src = real_root / "kitti_object"
    c = kitti.parse_kitti_calib(src / "calib" / "000001.txt")
    R0, Tr_o = np.eye(4), np.eye(4)
    R0[:3, :3], Tr_o[:3] = c["R0_rect"], c["Tr_velo_to_cam"]
    Tr = (R0 @ Tr_o)[:3]  # odometry's Tr maps velodyne → rectified camera 0
    seq = tmp_path / "dataset" / "sequences" / "13"
    (seq / "image_2").mkdir(parents=True)
    (seq / "velodyne").mkdir()
    lines = [f"P{i}: " + " ".join(f"{v:.12e}" for v in c[f"P{i}"].ravel()) for i in range(4)]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in Tr.ravel()))
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    (seq / "times.txt").write_text("0.0\n0.1\n")
    img = pp.read_image_rgb(src / "image_2" / "000001.png")
    for i in range(2):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), img[:, :, ::-1])
        pts = kitti.read_velodyne_bin(src / "velodyne" / "000001.bin")
        pts.tofile(seq / "velodyne" / f"{i:06d}.bin")
    (seq / "image_2" / "000002.png").write_bytes((seq / "image_2" / "000000.png").read_bytes())

    ds = kitti.KittiOdometry(tmp_path / "dataset", 13)
    assert ds.frame_ids == ["000000", "000001"]  # 000002 has no scan
    K = c["P2"][:, :3]
    expected = np.eye(4)
    expected[:3, 3] = np.linalg.solve(K, c["P2"][:, 3])
    expected = expected @ np.vstack([Tr, [0, 0, 0, 1]])
    f = ds[1]
    assert np.allclose(f.T_gt, expected, atol=1e-12) and np.allclose(f.K, K)
    assert np.allclose(f.T_gt, kitti.KittiObject(src).calibration(1)[1], atol=1e-9)
    assert f.meta["stamp"] == pytest.approx(0.1) and f.frame_id == "kitti_odometry/13/000001"
    assert 0.28 <= in_image_fraction(f) <= 0.35
    ds2 = real.open_dataset("kitti_odometry", seq)  # the sequence folder itself
    assert len(ds2) == 2
    assert [k for k, _ in real.find_real_datasets(tmp_path, sequences=True)] == ["kitti_odometry"]
    assert real.find_real_datasets(tmp_path) == []           # a search leaves drives out


# ----------------------------------------------------------------------------------------------
# nuScenes
# ----------------------------------------------------------------------------------------------
def test_nuscenes_sample(real_root):
    root = real_root / "nuscenes_sample"
    ds = nuscenes.NuScenesSample(root)
    assert len(ds) == 1 and ds.cameras == ["CAM_FRONT"]
    f = ds[0]
    assert (f.width, f.height) == (1600, 900) and f.points.shape == (34688, 4)
    raw = nuscenes.read_nuscenes_bin(root / ds.calib["lidar_path"])
    assert raw[:, 3].max() > 1.0  # stored 0–255
    assert np.allclose(f.points[:, 3], raw[:, 3] / 255.0)
    assert f.K[0, 0] == pytest.approx(1266.417203046554)
    every = nuscenes.NuScenesSample(root, camera=None)
    assert len(every) == 6 and set(every.cameras) == set(nuscenes.CAMERAS)
    assert every["CAM_BACK"].meta["camera"] == "CAM_BACK"
    with pytest.raises(KeyError):
        nuscenes.NuScenesSample(root, camera="CAM_NOPE")


class _FakeNuScenes:
    """Minimal devkit stand-in built from calib.json: tables addressed by ``get(table, token)``."""

    def __init__(self, root: Path, calib: dict):
        self.dataroot = str(root)
        self.tables: dict[tuple[str, str], dict] = {}

        def rec(table, token, **kw):
            self.tables[(table, token)] = dict(token=token, **kw)

        def pose(T):
            return {"translation": list(T[:3, 3]), "rotation": mat_to_quat(T[:3, :3])}

        lidar2ego = np.asarray(calib["lidar2ego"])
        ego2global = np.asarray(calib["ego2global"])
        rec("calibrated_sensor", "cs_lidar", **pose(lidar2ego))
        rec("ego_pose", "ep_lidar", **pose(ego2global))
        rec("sample_data", "sd_lidar", filename=calib["lidar_path"],
            calibrated_sensor_token="cs_lidar", ego_pose_token="ep_lidar",
            timestamp=int(calib["timestamp"] * 1e6))
        data = {"LIDAR_TOP": "sd_lidar"}
        for cam, c in calib["cameras"].items():
            cam2ego = np.asarray(c["cam2ego"])
            lidar2cam = np.asarray(c["lidar2cam"])
            # the ego pose at camera time that makes the composition reproduce lidar2cam
            egoc2global = ego2global @ lidar2ego @ np.linalg.inv(lidar2cam) @ np.linalg.inv(cam2ego)
            rec("calibrated_sensor", f"cs_{cam}", camera_intrinsic=c["cam2img"], **pose(cam2ego))
            rec("ego_pose", f"ep_{cam}", **pose(egoc2global))
            rec("sample_data", f"sd_{cam}", filename=c["img_path"],
                calibrated_sensor_token=f"cs_{cam}", ego_pose_token=f"ep_{cam}",
                timestamp=int(c["timestamp"] * 1e6))
            data[cam] = f"sd_{cam}"
        rec("sample", "s0", data=data, next="", prev="")
        self.scene = [{"name": "scene-0001", "first_sample_token": "s0"}]

    def get(self, table, token):
        return self.tables[(table, token)]


@pytest.mark.parametrize("camera", list(nuscenes.CAMERAS))
def test_nuscenes_devkit_composition(real_root, camera):
    root = real_root / "nuscenes_sample"
    sample = nuscenes.NuScenesSample(root, camera=camera)
    ds = nuscenes.NuScenesDevkit(root, camera=camera, nusc=_FakeNuScenes(root, sample.calib))
    assert len(ds) == 1
    T = ds.extrinsic(ds.nusc.get("sample_data", "sd_lidar"),
                     ds.nusc.get("sample_data", f"sd_{camera}"))
    ref = np.asarray(sample.calib["cameras"][camera]["lidar2cam"])
    assert np.allclose(T, ref, atol=1e-5)
    if camera == "CAM_FRONT":
        f, g = ds[0], sample[0]
        assert np.allclose(f.T_gt, g.T_gt, atol=1e-5) and np.array_equal(f.points, g.points)
        assert np.allclose(f.K, g.K) and f.image.shape == g.image.shape


def test_nuscenes_devkit_missing_is_clear():
    try:
        import nuscenes as _  # noqa: F401
        pytest.skip("the nuScenes devkit is installed here")
    except ImportError:
        pass
    with pytest.raises(ImportError, match="nuscenes-devkit"):
        nuscenes.NuScenesDevkit("/nonexistent", "v1.0-mini")


# ----------------------------------------------------------------------------------------------
# OpenCalib and PCD
# ----------------------------------------------------------------------------------------------
def test_opencalib_layouts(real_root):
    ds = real.open_dataset("opencalib", real_root / "opencalib")
    assert ds.frame_ids == ["opencalib/auto_calib_1", "opencalib/manual_calib"]
    a, m = ds[0], ds[1]
    assert a.meta["layout"] == "auto_calib" and m.meta["layout"] == "manual_calib"
    for f in (a, m):
        assert (f.width, f.height) == (1920, 1200) and f.distortion_model == "plumb_bob"
    assert a.K[0, 0] == pytest.approx(2152.8) and a.D[3] == pytest.approx(0.0014) and a.D[4] == 0
    assert m.K[1, 1] == pytest.approx(2071.72) and m.D[0] == pytest.approx(-0.108145, abs=1e-6)
    assert a.meta["warnings"] == []
    assert len(m.meta["warnings"]) == 1 and "1080" in m.meta["warnings"][0] \
        and "1200" in m.meta["warnings"][0]
    c = opencalib.parse_opencalib_txt(real_root / "opencalib/auto_calib_1/calib.txt")
    assert c["D"].shape == (4,) and np.allclose(c["T"], a.T_gt) and np.allclose(c["K"], a.K)
    assert opencalib.detect_opencalib_layout(real_root / "kitti_object") is None


def test_opencalib_txt_errors_name_the_file(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text("K: 1 0 0 0 1 0 0 0 1\nD: 0 0 0 0\n")
    with pytest.raises(ValueError, match=r"calib.txt: no 'T:' line"):
        opencalib.parse_opencalib_txt(p)


def test_pcd_ascii_and_lzf_give_the_same_kind_of_cloud(real_root):
    clouds = {}
    for name, rel in (("binary_compressed", "opencalib/auto_calib_1/calib.pcd"),
                      ("ascii", "opencalib/manual_calib/0.pcd")):
        cloud, hdr = pcd.read_pcd(real_root / rel)
        assert hdr.data == name and len(cloud) == hdr.points > 50_000
        pts, info = pcd.pcd_to_xyzi(cloud)
        assert pts.dtype == np.float32 and pts.shape == (hdr.points, 4)
        assert np.isfinite(pts).all() and info["intensity_scale"] == 255.0
        r = np.linalg.norm(pts[:, :3], axis=1)
        assert (0 < np.median(r) < 60 and r.max() < 300
                and -30 < pts[:, 2].min() < 0 < pts[:, 2].max() < 40)
        assert 0 <= pts[:, 3].min() and 0.5 < pts[:, 3].max() <= 1
        clouds[name] = pts
    a, b = clouds.values()
    assert abs(np.median(np.linalg.norm(a[:, :3], axis=1)) -
               np.median(np.linalg.norm(b[:, :3], axis=1))) < 20
    cloud, hdr = pcd.read_pcd(real_root / "opencalib/auto_calib_1/calib.pcd")
    assert cloud.dtype["ring"] == np.dtype("<u2") and cloud.dtype["timestamp"] == np.dtype("<f8")
    assert cloud["ring"].max() < 256 and np.all(cloud["timestamp"] > 1e9)


def test_pure_python_lzf_matches_native(real_root):
    raw = (real_root / "opencalib/auto_calib_1/calib.pcd").read_bytes()
    hdr = pcd.read_pcd_header(real_root / "opencalib/auto_calib_1/calib.pcd")
    csize, usize = struct.unpack("<II", raw[hdr.data_offset:hdr.data_offset + 8])
    block = raw[hdr.data_offset + 8:hdr.data_offset + 8 + csize]
    py = pcd.lzf_decompress(block, usize, use_native=False)
    assert len(py) == usize
    if pcd._native_lzf() is not None:
        assert py == pcd.lzf_decompress(block, usize)
    # hand-made stream: literal "ab", then a back-reference of 6 bytes at distance 2
    # (overlapping), then literal "Z": control bytes 0x01, (6-2)<<5 | (2-1)>>8 = 0x80, 0x01
    stream = bytes([0x01]) + b"ab" + bytes([0x80, 0x01]) + bytes([0x00]) + b"Z"
    for native in (False, True):
        assert pcd.lzf_decompress(stream, 9, use_native=native) == b"abababab" + b"Z"
    with pytest.raises(ValueError):
        pcd.lzf_decompress(bytes([0x80, 0x05]), 8, use_native=False)  # reference before start


def _literal_lzf(data: bytes) -> bytes:
    """Encode ``data`` as a valid LZF stream made only of literal runs (≤ 32 bytes each)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def _write_pcd(path: Path, arr: np.ndarray, fields, sizes, types, counts, data: str):
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
              f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
              f"WIDTH {len(arr)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(arr)}\n"
              f"DATA {data}\n").encode()
    if data == "binary":
        body = arr.tobytes()
    elif data == "binary_compressed":
        cols = b"".join(np.ascontiguousarray(arr[n]).tobytes() for n in arr.dtype.names)
        comp = _literal_lzf(cols)
        body = struct.pack("<II", len(comp), len(cols)) + comp
    else:
        rows = []
        for rec in arr:
            vals = []
            for n in arr.dtype.names:
                vals.extend(np.atleast_1d(rec[n]).tolist())
            rows.append(" ".join(repr(v) if isinstance(v, float) else str(v) for v in vals))
        body = ("\n".join(rows) + "\n").encode()
    path.write_bytes(header + body)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_field_types_sizes_counts(tmp_path, data):
    rng = np.random.default_rng(0)
    n = 57
    fields = ["x", "y", "z", "intensity", "normal", "_", "t"]
    sizes = [4, 4, 8, 1, 4, 2, 8]
    types = ["F", "F", "F", "U", "F", "I", "U"]
    counts = [1, 1, 1, 1, 3, 1, 1]
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f8"), ("intensity", "u1"),
                   ("normal", "<f4", (3,)), ("_", "<i2"), ("t", "<u8")])
    arr = np.zeros(n, dtype=dt)
    arr["x"], arr["y"] = rng.normal(0, 20, n), rng.normal(0, 20, n)
    arr["z"] = rng.normal(0, 2, n)
    arr["intensity"] = rng.integers(0, 256, n)
    arr["normal"] = rng.normal(size=(n, 3))
    arr["_"] = rng.integers(-300, 300, n)
    arr["t"] = np.uint64(2**63) + rng.integers(0, 1000, n).astype(np.uint64)
    p = tmp_path / f"cloud_{data}.pcd"
    _write_pcd(p, arr, fields, sizes, types, counts, data)
    cloud, hdr = pcd.read_pcd(p)
    assert hdr.data == data and hdr.points == n
    for name in dt.names:
        assert np.array_equal(cloud[name], arr[name]), name
    pts = pcd.load_pcd_xyzi(p)
    assert pts.shape == (n, 4) and np.allclose(pts[:, 2], arr["z"], atol=1e-5)
    assert np.allclose(pts[:, 3], arr["intensity"] / 255.0)


def _real_lzf_truncated(real_root):
    return (real_root / "opencalib/auto_calib_1/calib.pcd").read_bytes()[:50_000]


BAD_PCDS = {
    "garbage": lambda r: bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8)),
    "truncated_lzf": _real_lzf_truncated,
    "corrupt_lzf": lambda r: (lambda b: b[:400] + bytes([0xff]) * 200 + b[600:])(
        (r / "opencalib/auto_calib_1/calib.pcd").read_bytes()),
    "truncated_ascii": lambda r: (r / "opencalib/manual_calib/0.pcd").read_bytes()[:5000],
    "truncated_binary": lambda r: (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                                   b"COUNT 1 1 1\n"
                                   b"WIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + bytes(50)),
    "no_data_line": lambda r: b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n",
    "bad_type": lambda r: b"FIELDS x y z\nSIZE 4 4 4\nTYPE F Q F\nPOINTS 0\nDATA ascii\n",
    "count_mismatch": lambda r: b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 0\nDATA ascii\n",
    "not_a_number": lambda r: (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n"
                               b"1 2 abc\n"),
}


@pytest.mark.parametrize("kind", sorted(BAD_PCDS))
def test_bad_pcd_raises_value_error_naming_the_file(tmp_path, real_root, kind):
    p = tmp_path / f"broken_{kind}.pcd"
    p.write_bytes(BAD_PCDS[kind](real_root))
    with pytest.raises(ValueError) as exc:
        pcd.load_pcd_xyzi(p)
    assert str(p) in str(exc.value)


def test_pcd_without_xyz_is_a_clear_error(tmp_path):
    p = tmp_path / "noxyz.pcd"
    p.write_bytes(b"FIELDS a b\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n")
    with pytest.raises(ValueError, match="noxyz.pcd.*no x, y, z"):
        pcd.load_pcd_xyzi(p)


# ----------------------------------------------------------------------------------------------
# preprocessing
# ----------------------------------------------------------------------------------------------
def test_scale_K_consistent_with_resize(frames):
    f = frames["kitti_object/000001"]
    img, sx, sy = pp.resize_image(f.image, (448, 224))
    assert img.shape == (224, 448, 3) and img.dtype == np.uint8
    assert sx == pytest.approx(448 / f.width) and sy == pytest.approx(224 / f.height)
    Ks = pp.scale_K(f.K, sx, sy)
    uv, z = pp.project_points(f.points, f.T_gt, f.K)
    uvs, _ = pp.project_points(f.points, f.T_gt, Ks)
    pos = z > 0
    # pixel centres: u' = (u + 0.5)·sx − 0.5 (as cv2.resize samples)
    assert np.allclose((uv[pos] + 0.5) * [sx, sy] - 0.5, uvs[pos], rtol=0, atol=1e-6)
    # fractions in the image are the same at both sizes
    ins = pos & (uv[:, 0] >= 0) & (uv[:, 0] < f.width) & (uv[:, 1] >= 0) & (uv[:, 1] < f.height)
    ins_s = pos & (uvs[:, 0] >= 0) & (uvs[:, 0] < 448) & (uvs[:, 1] >= 0) & (uvs[:, 1] < 224)
    assert abs(ins.mean() - ins_s.mean()) < 1e-3


def test_resize_torch_fallback_matches_cv2(monkeypatch):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (60, 90, 3), dtype=np.uint8)
    ref, sx, sy = pp.resize_image(img, (45, 40))
    monkeypatch.setattr(pp, "_cv2", lambda: None)
    alt, sx2, sy2 = pp.resize_image(img, (45, 40))
    assert (sx, sy) == (sx2, sy2) and alt.shape == ref.shape and alt.dtype == np.uint8
    assert np.abs(alt.astype(int) - ref.astype(int)).max() <= 1


def test_sample_points_semantics():
    import torch

    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    assert pp.sample_points(pts, 10, 0) is pts  # N == n: unchanged, same order
    sub = pp.sample_points(pts, 6, np.random.default_rng(1))
    assert sub.shape == (6, 4) and len({tuple(r) for r in sub}) == 6
    assert all(any((r == q).all() for q in pts) for r in sub)
    assert np.array_equal(sub, pp.sample_points(pts, 6, np.random.default_rng(1)))
    pad = pp.sample_points(pts, 25, 3)
    assert pad.shape == (25, 4) and np.array_equal(pad[:10], pts)
    assert all(any((r == q).all() for q in pts) for r in pad[10:])
    t = torch.from_numpy(pts)
    ts = pp.sample_points(t, 4, 0)
    assert isinstance(ts, torch.Tensor) and ts.shape == (4, 4)
    assert pp.sample_points(t, 10, 0) is t
    with pytest.raises(ValueError):
        pp.sample_points(pts[:0], 5, 0)


def test_filter_points():
    pts = np.array([[0, 0, 0.05, 1], [1, 0, 0, 1], [np.nan, 0, 0, 1], [0, 50, 0, 1]], np.float32)
    assert np.array_equal(pp.filter_points(pts), pts[[1, 3]])
    assert np.array_equal(pp.filter_points(pts, min_range=0.1, max_range=10), pts[[1]])


def test_crop_to_frustum_follows_T_init(frames):
    f = frames["kitti_object/000002"]
    # T_init: the ground truth turned 180° about the camera's y axis (looks backwards)
    turn = np.diag([-1.0, 1.0, -1.0, 1.0])
    T_init = turn @ f.T_gt
    kept, mask = pp.crop_to_frustum(f.points, T_init, f.K, f.width, f.height, return_mask=True)
    _, mask_gt = pp.crop_to_frustum(f.points, f.T_gt, f.K, f.width, f.height, return_mask=True)
    assert len(kept) == mask.sum() > 1000
    # recompute the rule with T_init
    uv, z = pp.project_points(f.points, T_init, f.K)
    W, H = f.width, f.height
    with np.errstate(invalid="ignore"):
        rule = (z > 1e-3) & (np.abs(uv[:, 0] - W / 2) <= 2.5 * W / 2) & \
            (np.abs(uv[:, 1] - H / 2) <= 2.5 * H / 2)
    assert np.array_equal(mask, rule)
    # it is not the ground-truth crop: almost no overlap between the two
    assert (mask & mask_gt).sum() < 0.02 * mask_gt.sum()
    # the kept points are in front of the T_init camera, i.e. behind the true one
    pc_gt = f.points[mask, :3] @ f.T_gt[:3, :3].T + f.T_gt[:3, 3]
    assert np.mean(pc_gt[:, 2] < 0) > 0.98
    # widen = 1 keeps exactly the points inside the image (for T_init)
    _, m1 = pp.crop_to_frustum(f.points, T_init, f.K, W, H, widen=1.0, return_mask=True)
    assert m1.sum() < mask.sum() and np.all(mask[m1])
    # identity perturbation: the widened crop keeps every point that lands in the image
    _, m_in = pp.crop_to_frustum(f.points, f.T_gt, f.K, W, H, widen=1.0, return_mask=True)
    assert np.all(mask_gt[m_in])


@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
def test_undistort_moves_a_dot_to_its_pinhole_position(model):
    W, H = 640, 480
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    D = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0]) if model == "plumb_bob" \
        else np.array([-0.02, 0.01, 0.0, 0.0])
    xy = np.array([[0.55, 0.35]])  # normalised pinhole coordinates of the dot
    ud = pp.distort_normalized(xy, D, model)[0] * 400 + [320, 240]
    up = xy[0] * 400 + [320, 240]
    img = np.zeros((H, W, 3), np.uint8)
    cv2.circle(img, (int(round(ud[0])), int(round(ud[1]))), 3, (255, 255, 255), -1)
    out = pp.undistort(img, K, D, model)
    assert out.shape == img.shape and out.dtype == np.uint8
    ys, xs = np.nonzero(out[:, :, 0] > 100)
    assert len(xs) > 0
    assert np.hypot(xs.mean() - up[0], ys.mean() - up[1]) < 2.0
    assert np.array_equal(pp.undistort(img, K, np.zeros(5), model), img)


def test_undistort_frame_real(frames):
    f = frames["opencalib/auto_calib_1"]
    g = pp.undistort_frame(f)
    assert g.distortion_model == "" and g.D.size == 0 and np.array_equal(g.meta["original_D"], f.D)
    assert g.image.shape == f.image.shape and not np.array_equal(g.image, f.image)
    assert f.distortion_model == "plumb_bob"  # the input frame is untouched
    # rectified image + pinhole projection keeps the same share of points in view
    assert abs(in_image_fraction(g) - in_image_fraction(f)) < 0.01


def test_open_dataset_names(real_root):
    assert len(real.open_dataset("kitti_object", real_root / "kitti_object")) == 3
    assert len(real.open_dataset("nuscenes", real_root / "nuscenes_sample", camera="all")) == 6
    assert len(real.open_dataset("opencalib", real_root / "opencalib" / "manual_calib")) == 1
    with pytest.raises(ValueError, match="unknown data set"):
        real.open_dataset("waymo", real_root)
