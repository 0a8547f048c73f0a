"""The calibration file: written, read back, its URDF origin, and bad files named."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from ros2_projfusion.calibration_file import read_calibration, urdf_origin, write_calibration
from ros2_projfusion.params import PipelineParams


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = (axis + 1) % 3, (axis + 2) % 3      # right-handed: about x, y, z
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _T(roll=0.1, pitch=-0.2, yaw=0.3, t=(0.27, -0.08, -0.11)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll)   # URDF: Rz · Ry · Rx
    T[:3, 3] = t
    return T


def test_write_read_round_trip_and_keys(tmp_path):
    T = _T()
    cov = np.diag([1e-4] * 3 + [1e-6] * 3)
    path = write_calibration(tmp_path / "sub" / "calib.yaml", T, covariance=cov,
                             camera_frame="cam_optical", lidar_frame="velo",
                             stamp_ns=12_500_000_000, frames_used=17, confidence=0.83,
                             accepted=True)
    data = yaml.safe_load(path.read_text())
    assert list(data) == ["version", "translation", "rotation_xyzw", "matrix", "covariance",
                          "camera_frame", "lidar_frame", "stamp", "frames_used", "confidence",
                          "accepted", "urdf_origin"]
    assert data["translation"] == pytest.approx([0.27, -0.08, -0.11])
    assert data["stamp"] == pytest.approx(12.5) and data["frames_used"] == 17
    assert data["covariance"][0] == pytest.approx(1e-4) and data["covariance"][35] == \
        pytest.approx(1e-6) and len(data["covariance"]) == 36
    np.testing.assert_allclose(read_calibration(path), T, atol=1e-9)
    assert not (tmp_path / "sub" / "calib.yaml.tmp").exists()
    # the same T through the params: initial_extrinsic_file is the start
    p = PipelineParams(initial_extrinsic_file=str(path))
    np.testing.assert_allclose(p.initial_extrinsic_matrix(), T, atol=1e-9)


def test_urdf_origin_is_the_rpy_the_matrix_was_built_from():
    line = urdf_origin(_T(0.1, -0.2, 0.3))
    assert line == '<origin xyz="0.270000 -0.080000 -0.110000" rpy="0.100000 -0.200000 0.300000"/>'
    # gimbal lock (pitch 90°): the rotation survives as roll 0 and a yaw
    T = _T(0.0, math.pi / 2, 0.4)
    xyz_rpy = urdf_origin(T).split('rpy="')[1].rstrip('"/>').split()
    r, p, y = (float(v) for v in xyz_rpy)
    R = _rot(2, y) @ _rot(1, p) @ _rot(0, r)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)


@pytest.mark.parametrize("text, match", [
    ("matrix: [[1, 0, 0, 0], [0, 1, 0, 0]]", "'matrix' must be 16"),
    ("matrix: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "not a rigid"),
    ("translation: [0, 0, 0]\nrotation_xyzw: [0, 0, 0, 0]", "not a unit quaternion"),
    ("translation: [0, 0]\nrotation_xyzw: [0, 0, 0, 1]", "'translation' must be 3"),
    ("- 1\n- 2", "expected a mapping"),
    ("stamp: 3", "no 'matrix' nor"),
    ("matrix: [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n"
     "translation: [0, 0, 0]\nrotation_xyzw: [0, 0, 0, 1]", "disagree"),
    ("a: [", "not valid YAML"),
])
def test_bad_calibration_files_name_the_file_and_the_key(tmp_path, text, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        read_calibration(path)
    assert "bad.yaml" in str(err.value)
    with pytest.raises(ValueError, match="initial_extrinsic_file.*bad.yaml"):
        PipelineParams(initial_extrinsic_file=str(path))
    with pytest.raises(ValueError, match="cannot read calibration file .*nowhere.yaml"):
        read_calibration(tmp_path / "nowhere.yaml")


def test_output_file_default_under_ros_home(monkeypatch, tmp_path):
    monkeypatch.setenv("ROS_HOME", str(tmp_path))
    assert PipelineParams().output_file() == tmp_path / "projfusion_calibration.yaml"
    assert PipelineParams(output_path="~/x.yaml").output_file().name == "x.yaml"
