#!/usr/bin/env python3
r"""How often a single view's rotation error CAN be reduced: the bound set by each view's optimum.

A start is reduced by an estimate that lands exactly on its view's own optimum when the start's
rotation error is larger than that optimum's. The optimum of each view is the refined estimate
of a run started at the reference (``--perturb 0 0``, translation exact); the starts are the rows
of perturbed runs. Both are ``projfusion-eval --keep-rows`` JSON files of the same frames:

    projfusion-eval --dataset real --root ../shared/data/real --window 1 --starts 1 \
        --perturb 0 0 --seed 1 --keep-rows --json ref.json
    for s in $(seq 240 249); do projfusion-eval --dataset real --root ../shared/data/real \
        --window 1 --starts 3 --perturb 2 0.1 --seed $s --keep-rows --json run_$s.json; done
    python scripts/single_view_bound.py --reference ref.json run_*.json

Prints, per view and per band of start error, the fraction of starts whose rotation error the
runs reduced beside the fraction the view's optimum would reduce (errors: ``rot_rmse_deg``).
Not a strict bound: a perturbed start holds a perturbed translation too, which moves a
rotation-only optimum, and an estimate that stops short of a view's optimum can do better where
that optimum is far from the reference (below: KITTI 000002, OpenCalib auto_calib_1).

Measured (the commands above, the defaults of the few-view search, 11 frames × 3 starts × 10
seeds = 330 starts at 2°/10 cm): reduced 63.3 %, bound 73.3 %; starts below 0.3° (20 % of
them) 16.9 % / 23.1 %, from 1° up 89.1 % / 95.6 %. The views' optima lie 0.02–0.62° from their
references (OpenCalib auto_calib_1 1.70°).

``--paired``: a bound per start that keeps the start's translation error. The reference is a
run of the same frames, ``--starts`` and ``--seed`` with no rotation perturbation
(``--perturb 0 M``: the draws are made in the same order, so each start gets the same translation
error and no rotation error); its refined rotation error is where a rotation-only search lands
with that translation held, and a start is reducible when its own rotation error is larger. One
run file, its rows matched one to one:

    projfusion-eval --dataset real --root ../shared/data --window 1 --starts 5 \
        --perturb 0 0.1 --seed 240 --keep-rows --json ref0.json
    projfusion-eval --dataset real --root ../shared/data --window 1 --starts 5 \
        --perturb 2 0.1 --seed 240 --keep-rows --json run.json
    python scripts/single_view_bound.py --paired --reference ref0.json run.json

Results per rig folder as well (the rows' ``rig``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

import numpy as np

BANDS_DEG = (0.0, 0.3, 0.6, 1.0, float("inf"))


def _rows(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: not a readable JSON file ({e})")
    rows = data.get("rows") if isinstance(data, dict) else None
    if not rows:
        raise SystemExit(f"{path}: no 'rows' (run projfusion-eval with --keep-rows)")
    return rows


def view_optima(reference_rows: list[dict]) -> dict[str, float]:
    """Return each view's single-view optimum: its refined rotation error from the reference."""
    optima: dict[str, float] = {}
    for r in reference_rows:
        if r["initial"]["rot"] > 1e-3 or r["initial"]["trans"] > 1e-3:   # ° and cm
            raise SystemExit(f"{r['drive']}: the reference run must start at the reference "
                             f"(--perturb 0 0), its start is {r['initial']['rot']:.3f}° / "
                             f"{r['initial']['trans']:.3f} cm off")
        optima[r["drive"]] = float(r["refined"]["rot"])
    return optima


#: cm: a paired reference row's start translation error must match its run row's this closely
#: (the same draw; the rotation draw changes it only through the left Jacobian, ~1e-7 cm)
PAIRED_TRANS_TOL_CM = 1e-3


def paired_optima(reference_rows: list[dict], rows: list[dict]) -> np.ndarray:
    """Return each start's rotation-only optimum (°): its paired reference row's refined error.

    ``reference_rows``: a ``--perturb 0 M`` run of the same frames, starts and seed as ``rows``
    (row ``i`` of each is the same view and start translation; the reference starts with no
    rotation error).
    """
    if len(reference_rows) != len(rows):
        raise SystemExit(f"--paired: the reference has {len(reference_rows)} rows, the run "
                         f"{len(rows)}; run both with the same frames, --starts and --seed")
    optima = np.empty(len(rows))
    for i, (ref, run) in enumerate(zip(reference_rows, rows)):
        if ref["drive"] != run["drive"]:
            raise SystemExit(f"--paired: row {i} is view {run['drive']} in the run but "
                             f"{ref['drive']} in the reference")
        if ref["initial"]["rot"] > 1e-3:
            raise SystemExit(f"--paired: row {i} ({ref['drive']}) of the reference starts "
                             f"{ref['initial']['rot']:.3f}° off; it must have no rotation "
                             f"perturbation (--perturb 0 M)")
        if abs(ref["initial"]["trans"] - run["initial"]["trans"]) > PAIRED_TRANS_TOL_CM:
            raise SystemExit(f"--paired: row {i} ({run['drive']}) starts "
                             f"{run['initial']['trans']:.4f} cm off in the run but "
                             f"{ref['initial']['trans']:.4f} cm in the reference; use the same "
                             f"--seed, --starts and translation range")
        optima[i] = float(ref["refined"]["rot"])
    return optima


def bound(optima: dict[str, float] | np.ndarray, rows: list[dict]) -> dict:
    """Return the fractions reduced (``now``) and reducible (``bound``) per view, rig and band.

    ``optima``: each view's optimum (°, by view id), or each start's (an array, one per row:
    :func:`paired_optima`).
    """
    drive = np.array([r["drive"] for r in rows])
    if isinstance(optima, dict):
        missing = sorted(set(drive) - set(optima))
        if missing:
            raise SystemExit(f"the reference run has no view {missing[0]} "
                             f"(of {len(missing)} missing)")
        per_row = np.array([optima[d] for d in drive], dtype=np.float64)
        view_optimum = {d: float(optima[d]) for d in set(drive)}
    else:
        per_row = np.asarray(optima, dtype=np.float64)
        view_optimum = {d: float(per_row[drive == d].mean()) for d in set(drive)}
    rig = np.array([str(r.get("rig", "")) for r in rows])
    start = np.array([r["initial"]["rot"] for r in rows])
    now = np.array([r["refined"]["rot"] for r in rows]) < start
    reducible = start > per_row

    def stats(mask: np.ndarray) -> dict:
        n = int(mask.sum())
        return {"starts": n, "now": float(now[mask].mean()) if n else None,
                "bound": float(reducible[mask].mean()) if n else None}

    views = {d: dict(stats(drive == d), optimum_deg=view_optimum[d]) for d in sorted(set(drive))}
    rigs = {g: dict(stats(rig == g), optimum_deg=float(per_row[rig == g].mean()))
            for g in sorted(set(rig)) if g}
    bands = {f"[{lo:g}°, {hi:g}°)": stats((start >= lo) & (start < hi))
             for lo, hi in zip(BANDS_DEG[:-1], BANDS_DEG[1:])}
    return {"all": stats(np.ones(len(rows), bool)), "views": views, "rigs": rigs,
            "bands": bands}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reference", type=Path, required=True,
                   help="projfusion-eval --keep-rows JSON of a run from the reference")
    p.add_argument("runs", type=Path, nargs="+", help="JSON files of perturbed runs")
    p.add_argument("--paired", action="store_true",
                   help="the reference is a --perturb 0 M run of the same starts: a bound per "
                        "start, with the start's translation error held")
    p.add_argument("--json", type=Path, help="write the figures to this file")
    args = p.parse_args(argv)
    rows = [r for f in args.runs for r in _rows(f)]
    if args.paired:
        if len(args.runs) != 1:
            raise SystemExit("--paired: give one run file (its rows are matched one to one)")
        optima = paired_optima(_rows(args.reference), rows)
    else:
        optima = view_optima(_rows(args.reference))
    result = bound(optima, rows)

    def line(name: str, s: dict, extra: str = "") -> str:
        if not s["starts"]:
            return f"{name:40s} {0:5d}"
        return (f"{name:40s} {s['starts']:5d}  {100 * s['now']:5.1f} %  "
                f"{100 * s['bound']:5.1f} %{extra}")

    print(f"{'view / start error band':40s} {'starts':>5s}  {'reduced':>7s}  {'bound':>7s}")
    for d, s in result["views"].items():
        parts = d.split("/")        # ids are folder/.../frame: keep the frame's folder
        name = d if len(d) <= 40 else f"…/{'/'.join(parts[-2:])}"
        print(line(name, s, f"   optimum {s['optimum_deg']:.2f}°"))
    for g, s in result["rigs"].items():
        print(line(g, s, f"   optimum {s['optimum_deg']:.2f}° (mean)"))
    for b, s in result["bands"].items():
        print(line(b, s))
    print(line("all", result["all"]))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
