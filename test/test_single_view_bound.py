"""scripts/single_view_bound.py: the fraction of starts a view's own optimum can reduce."""
from __future__ import annotations

import importlib.util
import json
import sys

from conftest import REPO_ROOT
import pytest


@pytest.fixture(scope="module")
def svb():
    spec = importlib.util.spec_from_file_location("projfusion_single_view_bound",
                                                  REPO_ROOT / "scripts" / "single_view_bound.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _row(drive: str, start: float, refined: float, trans: float = 4.0) -> dict:
    return {"drive": drive, "initial": {"rot": start, "trans": trans},
            "refined": {"rot": refined, "trans": trans}}


def test_counts_reduced_and_reducible_starts_per_view_and_band(svb, tmp_path):
    reference = {"rows": [_row("a", 0.0, 0.4, 0.0), _row("b", 0.0, 0.1, 0.0)]}
    runs = {"rows": [
        _row("a", 0.2, 0.3),    # below a's optimum 0.4: not reducible; worse
        _row("a", 0.5, 0.45),   # reducible; reduced
        _row("a", 1.5, 1.6),    # reducible; not reduced
        _row("b", 0.2, 0.15),   # reducible (b's optimum 0.1); reduced
    ]}
    (tmp_path / "ref.json").write_text(json.dumps(reference))
    (tmp_path / "run.json").write_text(json.dumps(runs))
    out = tmp_path / "bound.json"
    assert svb.main(["--reference", str(tmp_path / "ref.json"), str(tmp_path / "run.json"),
                     "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["all"] == {"starts": 4, "now": 0.5, "bound": 0.75}
    assert got["views"]["a"] == {"starts": 3, "now": pytest.approx(1 / 3),
                                 "bound": pytest.approx(2 / 3), "optimum_deg": 0.4}
    assert got["views"]["b"]["now"] == 1.0 and got["views"]["b"]["bound"] == 1.0
    assert got["bands"]["[0°, 0.3°)"] == {"starts": 2, "now": 0.5, "bound": 0.5}
    assert got["bands"]["[0.6°, 1°)"] == {"starts": 0, "now": None, "bound": None}
    assert got["bands"]["[1°, inf°)"] == {"starts": 1, "now": 0.0, "bound": 1.0}


def test_bad_inputs_name_the_file_or_the_view(svb, tmp_path):
    (tmp_path / "ref.json").write_text(json.dumps({"rows": [_row("a", 0.5, 0.4)]}))
    (tmp_path / "norows.json").write_text(json.dumps({"mode": "window"}))
    (tmp_path / "run.json").write_text(json.dumps({"rows": [_row("c", 1.0, 0.5)]}))
    with pytest.raises(SystemExit, match="must start at the reference"):
        svb.main(["--reference", str(tmp_path / "ref.json"), str(tmp_path / "run.json")])
    with pytest.raises(SystemExit, match="norows.json: no 'rows'"):
        svb.main(["--reference", str(tmp_path / "norows.json"), str(tmp_path / "run.json")])
    (tmp_path / "ref.json").write_text(json.dumps({"rows": [_row("a", 0.0, 0.4, 0.0)]}))
    with pytest.raises(SystemExit, match="no view c"):
        svb.main(["--reference", str(tmp_path / "ref.json"), str(tmp_path / "run.json")])
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(SystemExit, match="broken.json: not a readable JSON"):
        svb.main(["--reference", str(tmp_path / "broken.json"), str(tmp_path / "run.json")])


def test_paired_mode_bounds_each_start_with_its_own_translation_held(svb, tmp_path):
    def row(drive, rig, start, refined, trans):
        return dict(_row(drive, start, refined, trans), rig=rig)

    # the same view twice: the start with 8 cm of translation error has its rotation-only
    # optimum 0.9° away, the one with 1 cm 0.1° (a per-view bound would give both one optimum)
    reference = {"rows": [row("r1/a", "r1", 0.0, 0.9, 8.0), row("r1/a", "r1", 0.0, 0.1, 1.0),
                          row("r2/b", "r2", 0.0, 0.3, 5.0)]}
    run = {"rows": [row("r1/a", "r1", 0.5, 0.6, 8.0),     # below its optimum 0.9: not reducible
                    row("r1/a", "r1", 0.5, 0.2, 1.0),     # reducible; reduced
                    row("r2/b", "r2", 1.2, 1.3, 5.0)]}    # reducible; not reduced
    (tmp_path / "ref.json").write_text(json.dumps(reference))
    (tmp_path / "run.json").write_text(json.dumps(run))
    out = tmp_path / "bound.json"
    assert svb.main(["--paired", "--reference", str(tmp_path / "ref.json"),
                     str(tmp_path / "run.json"), "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["all"] == {"starts": 3, "now": pytest.approx(1 / 3), "bound": pytest.approx(2 / 3)}
    assert got["rigs"]["r1"] == {"starts": 2, "now": 0.5, "bound": 0.5,
                                 "optimum_deg": pytest.approx(0.5)}
    assert got["rigs"]["r2"]["now"] == 0.0 and got["rigs"]["r2"]["bound"] == 1.0

    def fails(ref_rows, match):
        (tmp_path / "bad.json").write_text(json.dumps({"rows": ref_rows}))
        with pytest.raises(SystemExit, match=match):
            svb.main(["--paired", "--reference", str(tmp_path / "bad.json"),
                      str(tmp_path / "run.json")])

    rows = reference["rows"]
    fails(rows[:2], "reference has 2 rows, the run 3")
    fails([rows[0], row("r1/a", "r1", 0.0, 0.1, 1.5), rows[2]], "row 1 .* 1.5000 cm in the ref")
    fails([rows[0], rows[1], row("r2/b", "r2", 0.4, 0.3, 5.0)], "row 2 .* starts 0.400° off")
    fails(rows[:2] + [row("r3/c", "r3", 0.0, 0.3, 5.0)], "row 2 is view r2/b in the run but r3/c")
