"""Per data-set folder ("rig") figures of the real-data evaluations.

``projfusion-eval --dataset real --window 1`` and ``scripts/miscalibration_eval.py`` report each
folder of ``load_real_frames`` (``frame.meta["rig"]``) on its own. The grouping is checked on
hand-made rows; the JSON on a tiny real run (one frame per folder of ``../shared/data``, linked
into a temporary folder; skipped when ``../shared`` is absent, failed under ``CI=true``).
"""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path
import sys

from conftest import require_shared
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from projfusion_core.evaluate_window import format_rig_table, rig_summaries  # noqa: E402


def _err(rot: float, trans: float) -> dict:
    return {"rot": rot, "trans": trans, "L1": rot < 1 and trans < 10, "L2": rot < 2 and trans < 20}


def _row(rig: str | None, drive: str, start: tuple, refined: tuple) -> dict:
    row = {"drive": drive, "initial": _err(*start), "refined": _err(*refined),
           "accepted": _err(*start)}
    if rig is not None:
        row["rig"] = rig
    return row


def test_rig_summaries_group_rows_and_count_reduced_rotations():
    rows = [_row("a", "a/0", (1.0, 4.0), (0.5, 4.0)),     # reduced
            _row("b", "b/0", (2.0, 6.0), (2.5, 5.0)),     # not reduced
            _row("a", "a/1", (0.4, 2.0), (0.4, 1.0)),     # equal: not reduced
            _row("a", "a/0", (1.5, 3.0), (1.0, 2.0)),     # reduced
            _row(None, "synthetic", (1.0, 1.0), (0.1, 0.1))]  # no folder: left out
    out = rig_summaries(rows)
    assert list(out) == ["a", "b"]
    a, b = out["a"], out["b"]
    assert (a["windows"], a["drives"], a["rotation_reduced_count"]) == (3, ["a/0", "a/1"], 2)
    assert a["rotation_reduced"] == pytest.approx(2 / 3)
    assert (b["windows"], b["rotation_reduced_count"], b["rotation_reduced"]) == (1, 0, 0.0)
    assert a["translation_cm"] == pytest.approx({"before": 3.0, "after": 7 / 3})
    assert b["translation_cm"] == pytest.approx({"before": 6.0, "after": 5.0})
    stages = {s["stage"]: s for s in a["stages"]}
    assert list(stages) == ["initial", "refined", "accepted"]       # no network rows
    assert stages["initial"]["rot_rmse_deg"]["mean"] == pytest.approx(2.9 / 3)
    assert stages["refined"]["rot_rmse_deg"]["median"] == pytest.approx(0.5)
    assert stages["refined"]["L1"] == pytest.approx(2 / 3)            # 0.5 and 0.4 below 1°
    assert rig_summaries([rows[-1]]) == {}
    table = format_rig_table(out)
    assert "rotation reduced 2/3 (66.7%)" in table and "3.00 -> 2.33 cm" in table
    assert sum(line.startswith("a ") for line in table.splitlines()) == 1


def _one_frame_per_folder(data: Path, dst: Path) -> None:
    """Link the first frame of every data-set folder of ``data`` into ``dst`` (same layout)."""
    for rel in ("real/kitti_object", "rigs/dgp_ddad_scene_01", "rigs/sustech_points"):
        for sub in ("calib", "image_2", "velodyne"):
            src = min((data / rel / sub).iterdir())
            (dst / rel / sub).mkdir(parents=True)
            (dst / rel / sub / src.name).symlink_to(src.resolve())
    (dst / "real" / "opencalib").mkdir(parents=True)
    (dst / "real/opencalib/manual_calib").symlink_to((data / "real/opencalib/manual_calib")
                                                     .resolve())
    nus = data / "real/nuscenes_sample"
    calib = json.loads((nus / "calib.json").read_text())
    calib["cameras"] = {"CAM_FRONT": calib["cameras"]["CAM_FRONT"]}
    (dst / "real/nuscenes_sample").mkdir()
    (dst / "real/nuscenes_sample/calib.json").write_text(json.dumps(calib))
    for name in (calib["lidar_path"], calib["cameras"]["CAM_FRONT"]["img_path"]):
        (dst / "real/nuscenes_sample" / name).symlink_to((nus / name).resolve())


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("rigs")
    _one_frame_per_folder(require_shared("data"), dst)
    return dst


FOLDERS = ["real/kitti_object", "real/nuscenes_sample", "real/opencalib",
           "rigs/dgp_ddad_scene_01", "rigs/sustech_points"]


def test_window_json_holds_each_folder(tiny_data, tmp_path, capsys):
    pytest.importorskip("cv2")
    from projfusion_core.evaluate import main
    out = tmp_path / "w.json"
    rc = main(["--dataset", "real", "--root", str(tiny_data), "--window", "1", "--starts", "1",
               "--perturb", "2", "0.1", "--seed", "3", "--refine-network", "never", "--quiet",
               "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert list(res["rigs"]) == FOLDERS and res["windows"] == 5
    for g in res["rigs"].values():
        assert g["windows"] == 1
        assert [s["stage"] for s in g["stages"]] == ["initial", "refined", "accepted"]
        assert g["rotation_reduced"] in (0.0, 1.0)
        assert g["translation_cm"]["before"] == pytest.approx(g["stages"][0]["trans_rmse_cm"]
                                                              ["mean"])
    text = capsys.readouterr().out
    assert "per data-set folder" in text and all(f in text for f in FOLDERS)
    pooled = {s["stage"]: s for s in res["stages"]}
    assert pooled["initial"]["rot_rmse_deg"]["mean"] == pytest.approx(
        np.mean([g["stages"][0]["rot_rmse_deg"]["mean"] for g in res["rigs"].values()]))


def _miscalibration_eval():
    spec = importlib.util.spec_from_file_location("miscalibration_eval",
                                                  REPO / "scripts" / "miscalibration_eval.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_miscalibration_eval_groups_by_folder_with_nuscenes_front_and_back():
    from types import SimpleNamespace as F
    groups = _miscalibration_eval()._groups
    frames = [F(frame_id="rigs/x/000000", meta={"rig": "rigs/x"}),
              F(frame_id="real/nuscenes_sample/CAM_FRONT",
                meta={"rig": "real/nuscenes_sample", "camera": "CAM_FRONT",
                      "dataset": "nuscenes"}),
              F(frame_id="real/nuscenes_sample/CAM_BACK",
                meta={"rig": "real/nuscenes_sample", "camera": "CAM_BACK",
                      "dataset": "nuscenes"})]
    g = groups(frames)
    assert list(g) == ["rigs/x", "real/nuscenes_sample", "real/nuscenes_sample front",
                       "real/nuscenes_sample back"]
    assert [len(v) for v in g.values()] == [1, 2, 1, 1]


def test_miscalibration_eval_reports_each_folder(tiny_data, tmp_path, capsys):
    pytest.importorskip("cv2")
    out = tmp_path / "m.json"
    rc = _miscalibration_eval().main(["--root", str(tiny_data), "--trials", "3",
                                      "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())["results"]
    assert list(res) == FOLDERS[:2] + ["real/nuscenes_sample front"] + FOLDERS[2:]
    assert all(r["frames"] == 1 for r in res.values())
    assert "rigs/sustech_points" in capsys.readouterr().out


def test_detect_miscalibration_reports_each_folder(tiny_data, tmp_path):
    pytest.importorskip("cv2")
    from projfusion_core.evaluate import main
    out = tmp_path / "d.json"
    assert main(["--dataset", "real", "--root", str(tiny_data), "--detect-miscalibration", "2",
                 "0.05", "--trials", "2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["miscalibration"]
    per = res["per_dataset"]
    assert list(per) == FOLDERS and all(v["frames"] == 1 for v in per.values())
    # the report says which detector it measured
    assert res["statistic"] == "zscore" and res["lidar_kw"]["clutter_k"] > 0
