"""Parameter sweeps over bags.

Usage: ``projfusion-replay BAG... --params-file P --sweep KEY=V1,V2,... [--sweep ...] --perturb
DEG M --seeds N --out DIR``.

Every combination of the swept values (the grid, in the order given) is replayed on every bag
with every seed ``0 .. N-1`` (the seed of the perturbation draw), in parallel processes up to
``--jobs`` (default: the CPU cores). One run is one bag, one seed, one combination, written to
``DIR/runs/<combination>/<bag>-seed<k>/`` by :class:`~ros2_projfusion.replay.Replay` with the
params file plus the combination; a run whose ``summary.json`` is complete is not run again
(the sweep resumes). Then:

* ``DIR/sweep.csv``: one row a combination — the swept values; the accepted extrinsic's final
  rotation / translation error (mean over the runs) and ``final_error`` (the mean of
  ``rot/2° + trans/5 cm``: L2's bounds as units); ``frames_to_L2`` (mean frames until the accepted
  extrinsic is first within L2; a run that never is counts its frames + 1); the runs within L2 at
  the end; the acceptance rate (accepted frames / frames); ``false_accepts`` (accepted estimates
  outside L2, summed); the median latency per frame;
* a ranked table on the terminal, best first, by :data:`RANKING`: fewest false accepts, then the
  lowest final error, then the fewest frames to L2;
* ``DIR/best.yaml``: the params file with the best combination written into it (checked to load
  back to exactly those parameters).
"""
from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
import contextlib
import csv
from dataclasses import dataclass
import hashlib
import itertools
import json
import math
import os
from pathlib import Path
import re
from typing import Any, Mapping, Sequence

from .params import _section_matches, _sections, load_params_file, NODE_NAME, PipelineParams

__all__ = ["parse_sweep", "expand_grid", "combination_name", "Run", "plan_runs", "run_one",
           "aggregate", "rank", "write_best_params", "run_sweep", "RANKING", "SWEEP_COLUMNS"]

#: the ranking rule, in order: what is compared first, then to break ties
RANKING = ("false_accepts", "final_error", "frames_to_L2")
#: sweep.csv's columns after the swept parameters
SWEEP_COLUMNS = ("runs", "false_accepts", "final_error", "final_rot_deg", "final_trans_cm",
                 "frames_to_L2", "within_L2_at_end", "acceptance_rate", "latency_ms")


def parse_sweep(specs: Sequence[str]) -> list[tuple[str, list[Any]]]:
    """Parse ``["KEY=V1,V2", ...]`` → ``[(KEY, [V1, V2]), ...]``.

    Values are YAML scalars (``3``, ``0.5``, ``true``, ``auto``), each checked against the
    parameter's type. ValueError for an unknown key, a key swept twice, no value, or a value of
    the wrong type.
    """
    import yaml

    axes: list[tuple[str, list[Any]]] = []
    base = PipelineParams()
    for spec in specs:
        key, sep, values = str(spec).partition("=")
        key = key.strip()
        if not sep or not key or not values.strip():
            raise ValueError(f"--sweep {spec!r}: expected KEY=V1,V2,...")
        if key in (k for k, _ in axes):
            raise ValueError(f"--sweep {key}: swept twice")
        vals = [yaml.safe_load(v.strip()) for v in values.split(",") if v.strip()]
        for v in vals:
            base.replace(**{key: v})   # ValueError naming the key: unknown, wrong type, range
        axes.append((key, vals))
    return axes


def expand_grid(axes: Sequence[tuple[str, Sequence[Any]]]) -> list[dict[str, Any]]:
    """Every combination of the axes' values, the first axis varying slowest."""
    keys = [k for k, _ in axes]
    return [dict(zip(keys, values)) for values in itertools.product(*(v for _, v in axes))]


def combination_name(combo: Mapping[str, Any]) -> str:
    """Return a folder name for a combination.

    ``key=value`` parts (unsafe characters replaced) and a short digest of the exact values, so
    that two combinations never share a folder.
    """
    text = "__".join(f"{k}={v}" for k, v in combo.items()) or "defaults"
    safe = re.sub(r"[^A-Za-z0-9_.=+-]", "_", text)[:120]
    digest = hashlib.sha1(json.dumps(combo, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return f"{safe}__{digest}"


@dataclass(frozen=True)
class Run:
    """One replay of a sweep: a bag, a seed and a combination, written to ``out_dir``."""

    bag: str
    seed: int
    combo: tuple[tuple[str, Any], ...]
    out_dir: str

    @property
    def overrides(self) -> dict[str, Any]:
        return dict(self.combo)


def plan_runs(bags: Sequence[str], seeds: int, grid: Sequence[Mapping[str, Any]],
              out: str | Path) -> list[Run]:
    """List the runs of a sweep: every combination × bag × seed ``0 .. seeds-1``."""
    if seeds < 1:
        raise ValueError(f"--seeds: expected >= 1, got {seeds}")
    runs = []
    names = [Path(str(b).rstrip("/")).name for b in bags]
    if len(set(names)) != len(names):
        names = [f"{k}_{n}" for k, n in enumerate(names)]
    for combo in grid:
        folder = Path(out) / "runs" / combination_name(combo)
        for bag, name in zip(bags, names):
            for seed in range(int(seeds)):
                runs.append(Run(str(bag), seed, tuple(combo.items()),
                                str(folder / f"{name}-seed{seed}")))
    return runs


def _finished(run: Run) -> dict | None:
    path = Path(run.out_dir) / "summary.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return summary if summary.get("complete") else None


def run_one(run: Run, params: PipelineParams, perturb: tuple[float, float] | None,
            threads: int = 0) -> dict:
    """Replay one run (or read its complete ``summary.json``: the sweep resumes).

    Returns the summary, with ``"resumed": True`` when it was read back.
    """
    done = _finished(run)
    if done is not None:
        return {**done, "resumed": True}
    if threads > 0:
        import torch
        torch.set_num_threads(threads)
    from .replay import Replay, ReplayOptions
    opts = ReplayOptions(bags=[run.bag], params=params.replace(**run.overrides),
                         out_dir=run.out_dir, perturb=perturb, seed=run.seed, overlays=False,
                         progress=False)
    summary = Replay(opts).run()
    return {**summary, "resumed": False}


def _run_job(job: tuple) -> tuple[int, dict | str]:
    k, run, params, perturb, threads = job
    try:
        return k, run_one(run, params, perturb, threads)
    except Exception as exc:  # noqa: BLE001 - reported per run, the sweep goes on
        return k, f"{type(exc).__name__}: {exc}"


def aggregate(summaries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Compute the figures of one combination from its runs' summaries.

    See the module docstring.
    """
    finals = [s["accepted_extrinsic"]["final_error"] for s in summaries]
    if not summaries or any(f is None for f in finals):
        return {"runs": len(summaries), "false_accepts": None, "final_error": None,
                "final_rot_deg": None, "final_trans_cm": None, "frames_to_L2": None,
                "within_L2_at_end": None, "acceptance_rate": None, "latency_ms": None}
    rot = [float(f["rot_rmse_deg"]) for f in finals]
    trans = [float(f["trans_rmse_cm"]) for f in finals]
    until = [s["accepted_extrinsic"]["frames_until_L2"] for s in summaries]
    until = [float(u) if u is not None else float(s["frames"]) + 1.0
             for u, s in zip(until, summaries)]
    frames = sum(int(s["frames"]) for s in summaries)
    accepted = sum(int(s["acceptance"]["accepted"]) for s in summaries)
    lat = sorted(float(s["latency_ms"]["median_per_frame"]) for s in summaries
                 if s["latency_ms"]["median_per_frame"] is not None)
    n = len(summaries)
    return {"runs": n,
            "false_accepts": int(sum(int(s["acceptance"]["false_accepts"] or 0)
                                     for s in summaries)),
            "final_error": sum(r / 2.0 + t / 5.0 for r, t in zip(rot, trans)) / n,
            "final_rot_deg": sum(rot) / n, "final_trans_cm": sum(trans) / n,
            "frames_to_L2": sum(until) / n,
            "within_L2_at_end": sum(bool(f["L2"]) for f in finals) / n,
            "acceptance_rate": accepted / frames if frames else None,
            "latency_ms": lat[len(lat) // 2] if lat else None}


def rank(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """Rows best first by :data:`RANKING` (a missing figure ranks last).

    Figures are compared to 9 significant digits (sums of the same errors in another order differ in
    the last bits); rows still equal keep the grid's order.
    """
    def key(row):
        return tuple(math.inf if row.get(k) is None else float(f"{float(row[k]):.9g}")
                     for k in RANKING)
    return sorted(rows, key=key)


def write_best_params(params_file: str | Path | None, combo: Mapping[str, Any],
                      path: str | Path, node_name: str = NODE_NAME) -> Path:
    """Write the params file with ``combo`` set, and check that it loads back.

    ``combo`` (ROS names, dotted for nested ones) is set in the section that wins for
    ``node_name`` (its own, else ``/**``; a new ``/**`` section when there is no file), and the
    file must load back to exactly the combination's parameters.
    """
    import yaml

    data: dict = {}
    if params_file is not None:
        data = yaml.safe_load(Path(params_file).read_text()) or {}
    sections = sorted(((m, k, sec) for k, sec in _sections(data, node_name)
                       if (m := _section_matches(k, node_name))), key=lambda t: -t[0])
    if sections:
        target = sections[0][2].setdefault("ros__parameters", {})
    else:
        target = data.setdefault("/**", {}).setdefault("ros__parameters", {})
    for key, value in combo.items():
        if key in target:                       # written flat in the file: keep it flat
            target[key] = value
            continue
        node = target
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    path = Path(path)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    expected = (load_params_file(params_file, node_name) if params_file is not None
                else PipelineParams()).replace(**combo)
    if load_params_file(path, node_name).to_ros_dict() != expected.to_ros_dict():
        raise ValueError(f"{path}: does not load back to the best combination {dict(combo)}")
    return path


def _fmt(v: Any) -> str:
    """Format a table cell: 3 decimals for floats, a dash for a missing figure."""
    return "–" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def run_sweep(bags: Sequence[str], params_file: str | None, params: PipelineParams,
              sweeps: Sequence[str], seeds: int, perturb: tuple[float, float] | None,
              out: str | Path, jobs: int = 0, log=print) -> list[dict]:
    """Run a sweep (see the module docstring); returns the ranked rows (also in ``sweep.csv``)."""
    axes = parse_sweep(sweeps)
    grid = expand_grid(axes)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = plan_runs(bags, seeds, grid, out)
    jobs = int(jobs) if jobs and jobs > 0 else (os.cpu_count() or 1)
    jobs = max(1, min(jobs, len(runs)))
    threads = max(1, (os.cpu_count() or 1) // jobs) if jobs > 1 else 0
    todo = [(k, r, params, perturb, threads) for k, r in enumerate(runs)]
    log(f"sweep: {len(grid)} combinations × {len(bags)} bags × {seeds} seeds = {len(runs)} "
        f"runs, {jobs} at a time; {sum(_finished(r) is not None for r in runs)} already done")
    results: dict[int, dict | str] = {}
    import multiprocessing
    pool = (contextlib.nullcontext() if jobs == 1 else
            ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")))
    with pool:
        for k, res in (map if jobs == 1 else pool.map)(_run_job, todo):
            results[k] = res
            log(f"  {k + 1}/{len(runs)} {Path(runs[k].out_dir).relative_to(out)}"
                + (" (done before)" if isinstance(res, dict) and res.get("resumed") else ""))
    failed = {k: r for k, r in results.items() if isinstance(r, str)}
    for k, msg in failed.items():
        log(f"sweep: run {Path(runs[k].out_dir).relative_to(out)} failed: {msg}")
    rows = []
    for combo in grid:
        mine = [results[k] for k, r in enumerate(runs)
                if dict(r.combo) == combo and isinstance(results.get(k), dict)]
        rows.append({**combo, **aggregate(mine)})
    ranked = rank(rows)
    keys = [k for k, _ in axes]
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["rank", *keys, *SWEEP_COLUMNS])
        for i, row in enumerate(ranked):
            w.writerow([i + 1, *(row[k] for k in keys),
                        *("" if row[c] is None else row[c] for c in SWEEP_COLUMNS)])
    cols = ["rank", *keys, *SWEEP_COLUMNS]
    table = [[str(i + 1), *(_fmt(row[k]) for k in keys), *(_fmt(row[c]) for c in SWEEP_COLUMNS)]
             for i, row in enumerate(ranked)]
    widths = [max(len(c), *(len(t[j]) for t in table)) for j, c in enumerate(cols)]
    log("  ".join(c.rjust(wd) for c, wd in zip(cols, widths)))
    for t in table:
        log("  ".join(v.rjust(wd) for v, wd in zip(t, widths)))
    log(f"ranked by {', then '.join(RANKING)} (final_error: rot/2° + trans/5 cm, the mean over "
        "the runs)")
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(runs)} runs failed; sweep.csv has the rest")
    best = ranked[0]
    if best["final_error"] is not None:
        path = write_best_params(params_file, {k: best[k] for k in keys}, out / "best.yaml")
        log(f"best: {', '.join(f'{k}={best[k]}' for k in keys)} -> {path}")
    else:
        log("best: no combination has ground truth to rank by (no best.yaml)")
    return ranked
