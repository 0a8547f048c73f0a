"""Fit the windowed refinement's confidence mapping and covariance scale from evaluated windows.

    python -m projfusion_core.refine.fit_confidence ROWS.json [ROWS.json ...] --out MAPPING.json

``ROWS.json``: the per-window rows of ``projfusion-eval --window N --rows ROWS.json`` (features
of the final estimate, its per-axis standard deviations, its errors). Two things are fitted:

* the **covariance scale**: the factor ``c`` by which the curvature variances must be multiplied
  (the systematic term held fixed) so that the normalised squared errors of all windows and
  axes have median 0.455 (the median of χ² with one degree of freedom) — a robust "errors look
  like the covariance says" — reported as the ``information_scale`` to use (``κ / c``, κ the
  one the rows were made with);
* the **confidence**: a logistic mapping of :data:`REFINE_FEATURES` to P(L2 success), with the
  threshold at which the windows above reach 95 % L2 on the fit data.

The output JSON is a ``ConfidenceMapping`` (what ``load_refine_mapping`` reads) whose ``fit``
records the data, the command and the fitted covariance scale.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys

import numpy as np

from projfusion_core.confidence import ConfidenceMapping
from .search import SearchSettings
from .windowed import REFINE_FEATURES

__all__ = ["load_rows", "covariance_scale", "fit_mapping", "main"]

CHI2_1_MEDIAN = 0.454936


def load_rows(paths) -> list[dict]:
    """Rows of one or more ``--rows`` files (each tagged with its file name)."""
    rows = []
    for p in paths:
        p = Path(p)
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{p}: cannot read window rows: {exc}") from None
        if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
            raise ValueError(f"{p}: expected a JSON list of window rows (projfusion-eval --rows)")
        for r in data:
            missing = [k for k in ("features", "std", "refined", "refined_error_vector")
                       if k not in r]
            if missing:
                raise ValueError(f"{p}: a row lacks {missing}")
            rows.append({**r, "source": p.name})
    if not rows:
        raise ValueError("no window rows")
    return rows


def covariance_scale(rows: list[dict]) -> float:
    """Fit the covariance scale ``c``: the factor the CURVATURE variances ``σ_c²`` need.

    ``c`` with median over windows and axes of ``e²/(c·σ_c² + σ_s²)`` = the χ²₁ median: the
    factor the CURVATURE variances ``σ_c²`` need, the systematic term ``σ_s`` held fixed (rows
    with ``std_curvature`` / ``systematic_std``); for rows without them, the factor of the whole
    reported variance (``e²/(c·σ²)``). Errors in cm / degrees, σ in m / rad as rows store them.
    """
    e = np.array([r["refined_error_vector"] for r in rows], dtype=np.float64)   # cm ×3, deg ×3
    to = np.array([100.0] * 3 + [math.degrees(1.0)] * 3)
    if all("std_curvature" in r and "systematic_std" in r for r in rows):
        sc = np.array([r["std_curvature"] for r in rows], dtype=np.float64) * to
        ss = np.array([[r["systematic_std"][0]] * 3 + [math.radians(r["systematic_std"][1])] * 3
                       for r in rows], dtype=np.float64) * to
        lo, hi = -7.0, 7.0                       # log c; the median falls as c grows
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            z2 = e ** 2 / (math.exp(mid) * sc ** 2 + ss ** 2)
            lo, hi = (mid, hi) if np.median(z2) > CHI2_1_MEDIAN else (lo, mid)
        return float(math.exp(0.5 * (lo + hi)))
    s = np.array([r["std"] for r in rows], dtype=np.float64) * to
    z2 = (e / s) ** 2
    return float(np.median(z2) / CHI2_1_MEDIAN)


def fit_mapping(rows: list[dict], info: dict) -> ConfidenceMapping:
    """Fit the logistic mapping of :data:`REFINE_FEATURES` to L2 success of the refined estimate."""
    x = np.array([[r["features"][k] for k in REFINE_FEATURES] for r in rows], dtype=np.float64)
    y = np.array([float(r["refined"]["L2"]) for r in rows])
    if y.min() == y.max():
        raise ValueError("the rows are all successes or all failures: nothing to fit")
    return ConfidenceMapping.fit_logistic(x, y, fit_info=info, features=REFINE_FEATURES)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m projfusion_core.refine.fit_confidence",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("rows", nargs="+", help="window rows (projfusion-eval --window ... --rows)")
    ap.add_argument("--out", required=True, help="mapping JSON to write")
    ap.add_argument("--note", default="", help="free text stored with the fit (e.g. the commands)")
    args = ap.parse_args(argv)
    try:
        rows = load_rows(args.rows)
        c = covariance_scale(rows)
        used = {float(r["information_scale"]) for r in rows if "information_scale" in r}
        if len(used) > 1:
            raise ValueError(f"the rows were made with different information_scale {sorted(used)}")
        kappa = used.pop() if used else SearchSettings().information_scale
        info = {"data": sorted({r["source"] for r in rows}), "windows": len(rows),
                "covariance_scale": c, "information_scale_used": kappa,
                "information_scale_fitted": kappa / c, "note": args.note,
                "command": "python -m projfusion_core.refine.fit_confidence "
                           + " ".join(argv if argv is not None else sys.argv[1:])}
        mapping = fit_mapping(rows, info)
    except ValueError as exc:
        print(f"fit_confidence: error: {exc}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(mapping.to_dict(), indent=1))
    f = mapping.fit
    print(f"fitted on {f['samples']} windows ({f['positives']} within L2): AUROC on the fit data "
          f"{f['auroc_fit']:.3f}, threshold {mapping.threshold:.3f}; covariance scale {c:.3g} "
          f"(information_scale {kappa:g} -> {kappa / c:.3g}); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
