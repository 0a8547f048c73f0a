"""Fast paths chosen by measurement: each alternative kernel path timed on and off at start.

A fast path (``fast.PATH_KINDS``) that is faster on one CPU can be slower on another (the
Winograd convolutions: −2.3 ms a refinement step on a Skylake host, +4 ms on a Zen 5 one). So
:func:`choose_fast_paths` times, on the model and configuration in use, the unit each path
changes with the path on and off (interleaved, the best of 3 after one warm-up each, more where
the best is not confirmed or the two are within 10 %: :func:`time_pair`) and keeps it only
where it measured faster.
A path is named ``<part>.<kind>``:

* ``image_encoder.fused_blocks``, ``point_encoder.fused_blocks``: one transformer block, times
  the number of blocks;
* ``point_encoder.folded_pointnet``: the mini-PointNet of one frame (float32 weights);
* ``step.winograd``, ``step.onednn_conv``: the aggregation blocks of one branch, times the
  branches, i.e. per refinement step (Winograd where the step runs float32 with ≥ 256
  channels, oneDNN's packed convolutions where it runs bf16).

Only paths that change something on the model as it runs are timed (e.g. no Winograd where the
step runs bf16 or the convolutions are narrow). Every choice gives the same results: in float32
to float32 rounding (``test/test_fast_paths.py``), in a bf16 part the same bf16 products by
another kernel. Measured at batch 1 (one frame, the node's case); the
Winograd path keeps its tile limit ``fast.WINOGRAD_MAX_TILES`` for larger batches.

Cost: 4 + 4 calls of each unit (one warm-up and 3 timed each way; up to 13 + 13 or 0.75 s a
unit for a close call or disturbed runs),
measured on a 2-core AVX512-BF16 host: small config ~0.1 s quiet (the first calibrator of a
process up to ~0.9 s: torch's own first-call set-up), ``paper_kitti`` ~0.5 s in fp32 and in bf16
quiet (one ViT block ~10 ms, the mini-PointNet ~30 ms, one branch's aggregation ~8 ms a call);
with the machine loaded (load average 4–5 on 2 cores) the runs disagree and each unit takes its
whole budget: up to ~3 s. A process measures a configuration × precision once
(:data:`_MEMO`, keyed by CPU, torch version, threads, configuration and weight dtypes); later
calibrators of the same kind reuse it. On a machine busy with other work at start the timings,
and so the choices, can be wrong (seen: the folded mini-PointNet timed 129 ms on / 43 ms off
with a load average of 3.7 on 2 cores, ~30 / 34 ms quiet): the bench JSON shows them, the
environment variable below forces them.

``PROJFUSION_FAST_PATHS`` overrides: ``default`` (no measurement, the choices before it), or a
comma-separated list of ``NAME=on|off`` with NAME a path (``step.winograd``) or a kind
(``winograd``) — forced paths are not timed.
"""
from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
import logging
import os
import time
from typing import Callable, Mapping

import torch
from torch import nn

from . import fast
from .aggregation import InferenceBasicBlock
from .image_encoder import InferenceBlock
from .point_encoder import InferenceGPTBlock, InferenceMiniPointNet
from ..hardware import cpu_model_name

__all__ = ["Candidate", "candidates", "choose_fast_paths", "parse_overrides", "time_pair",
           "ENV", "summary_line"]

ENV = "PROJFUSION_FAST_PATHS"
_LOG = logging.getLogger("projfusion_core.fast_paths")
_MEMO: dict = {}


@dataclass
class Candidate:
    """One fast path of a model: its name, kind, the modules it switches and its timed unit.

    ``run()`` is one call of the unit (inside the part's precision context and inference mode);
    ``scale``: how many such calls a frame makes (blocks, branches); ``reduced``: the modules'
    weights are in a reduced precision (for :func:`fast.default_on`).
    """

    name: str
    kind: str
    modules: list
    run: Callable[[], object]
    scale: float = 1.0
    reduced: bool = False

    def switch(self, on: bool) -> None:
        """Switch the path on or off on all its modules."""
        for m in self.modules:
            fast.set_path(m, self.kind, on)


def candidates(model: nn.Module, context: Callable[[str], AbstractContextManager],
               batch: int = 1) -> list[Candidate]:
    """Return the fast paths that change something on ``model`` as it runs, with timed units.

    ``model``: a ``ProjFusion`` with its inference modules (``inference_modules``) on the CPU;
    ``context(part)``: the precision context a part runs in (``Calibrator.precision_context``).
    Inputs are random tensors of the configuration's shapes (speed does not depend on values).
    """
    cfg = model.config
    device = next(model.parameters()).device
    if device.type != "cpu":
        return []
    h, w = cfg.image_size
    gh, gw = model.image_encoder.patch_grid(h, w)
    g = torch.Generator().manual_seed(0)
    out: list[Candidate] = []

    def rand(*shape, dtype=torch.float32):
        return torch.randn(*shape, generator=g).to(device, dtype)

    def unit(part: str, fn: Callable[[], object]) -> Callable[[], object]:
        def run():
            with torch.inference_mode(), context(part):
                return fn()
        return run

    blocks = [b for b in model.image_encoder.blocks if isinstance(b, InferenceBlock)]
    if blocks:
        x = rand(batch, 1 + gh * gw, model.image_encoder.embed_dim)
        out.append(Candidate("image_encoder.fused_blocks", "fused_blocks", blocks,
                             unit("image_encoder", lambda: blocks[0](x)), len(blocks),
                             blocks[0].attn.qkv.weight.dtype == torch.bfloat16))
    pe = model.point_encoder
    gpt = [b for b in pe.blocks if isinstance(b, InferenceGPTBlock)]
    if gpt:
        hx, pos = rand(batch, pe.num_groups, pe.width), rand(batch, pe.num_groups, pe.width)
        out.append(Candidate("point_encoder.fused_blocks", "fused_blocks", gpt,
                             unit("point_encoder", lambda: gpt[0](hx, pos)), len(gpt),
                             gpt[0].attn.in_proj_weight.dtype == torch.bfloat16))
    # Float32 weights only: with bf16 ones the folded path is also the one that keeps conv1 (the
    # coordinates) in float32 where the precision asks for it, so it is not an alternative.
    if (isinstance(pe.mini_pointnet, InferenceMiniPointNet)
            and pe.mini_pointnet.conv2.weight.dtype == torch.float32
            and not _autocast_in(context, "point_encoder")):
        nb = rand(batch, pe.num_groups, pe.group_size, 3) * 0.01
        out.append(Candidate("point_encoder.folded_pointnet", "folded_pointnet",
                             [pe.mini_pointnet], unit("point_encoder",
                                                      lambda: pe.mini_pointnet(nb))))
    aggs = [getattr(model, f"{b}_aggregation" if b else "aggregation") for b in model.branches]
    agg_blocks = [m for a in aggs for m in a.blocks if isinstance(m, InferenceBasicBlock)]
    if agg_blocks:
        first = aggs[0]
        c_in = first.blocks[0].conv1.weight.shape[1]
        step_reduced = first.blocks[0].conv1.weight.dtype == torch.bfloat16
        dtype = torch.bfloat16 if step_reduced else torch.float32
        # the attended tokens viewed as a channels-last image, as Aggregation.forward does
        xa = rand(batch, gh, gw, c_in, dtype=dtype).permute(0, 3, 1, 2)
        run = unit("step", lambda: first.blocks(xa))
        fp32_step = not step_reduced and not _autocast_in(context, "step")
        wide = any(fast.winograd_weight(c.weight) is not None
                   for m in agg_blocks for c in (m.conv1, m.conv2))
        tiles_ok = (gh % 2 == 0 and gw % 2 == 0
                    and batch * gh * gw // 4 <= fast.WINOGRAD_MAX_TILES)
        if fp32_step and wide and tiles_ok:
            out.append(Candidate("step.winograd", "winograd", agg_blocks, run, len(aggs)))
        if step_reduced and fast.pack_conv2d(
                first.blocks[0].conv1.weight.contiguous(), 1, [batch, c_in, gh, gw]) is not None:
            out.append(Candidate("step.onednn_conv", "onednn_conv", agg_blocks, run, len(aggs),
                                 True))
    return out


def _autocast_in(context: Callable[[str], AbstractContextManager], part: str) -> bool:
    with context(part):
        return torch.is_autocast_enabled("cpu")


def time_pair(candidate: Candidate, repeats: int = 3, max_rounds: int = 4, clear: float = 0.1,
              agree: float = 0.05, budget_s: float = 0.75) -> tuple[float, float]:
    """Return (on_ms, off_ms) of ``candidate`` per frame: the best of interleaved runs.

    One untimed call each first (it builds the cached packed / transformed weights), then rounds
    of ``repeats`` interleaved on/off calls. It stops when each side's best time is confirmed
    (a second run within ``agree`` of it: a lone best, or none, means the runs were disturbed)
    and the two differ by more than ``clear`` — a close call gets 3 rounds — or after
    ``max_rounds`` rounds or ``budget_s`` seconds. On a quiet machine one round decides; a burst
    of load on a shared one is then less likely to.
    """
    samples: dict[bool, list[float]] = {True: [], False: []}
    for on in (True, False):
        candidate.switch(on)
        candidate.run()
    t_start = time.perf_counter()
    for rounds in range(1, max_rounds + 1):
        for _ in range(repeats):
            for on in (True, False):
                candidate.switch(on)
                t0 = time.perf_counter()
                candidate.run()
                samples[on].append((time.perf_counter() - t0) * 1e3)
        best = {on: min(v) for on, v in samples.items()}
        confirmed = all(sum(t <= best[on] * (1.0 + agree) for t in v) >= 2
                        for on, v in samples.items())
        low, high = sorted(best.values())
        decided = high > low * (1.0 + clear) or rounds >= 3
        if (confirmed and decided) or time.perf_counter() - t_start > budget_s:
            break
    return best[True] * candidate.scale, best[False] * candidate.scale


def parse_overrides(text: str | None) -> dict[str, bool] | str:
    """Parse ``PROJFUSION_FAST_PATHS``: "" → {}; "default" → "default"; "a=on,b=off" → dict."""
    text = (text or "").strip()
    if text in ("", "measure"):
        return {}
    if text == "default":
        return "default"
    forced: dict[str, bool] = {}
    for item in text.split(","):
        name, sep, value = item.strip().partition("=")
        value = value.strip().lower()
        if not sep or not name.strip() or value not in ("on", "off", "1", "0"):
            raise ValueError(f"{ENV}: expected 'default' or NAME=on|off[,NAME=on|off...] with "
                             f"NAME a path (e.g. step.winograd) or a kind of "
                             f"{fast.PATH_KINDS}; got {item.strip()!r} in {text!r}")
        forced[name.strip()] = value in ("on", "1")
    return forced


def _memo_key(model: nn.Module, context, batch: int, forced) -> tuple:
    dtypes = tuple(str(p.dtype) for p in model.parameters())
    parts = tuple(_autocast_in(context, part)
                  for part in ("image_encoder", "point_encoder", "step"))
    return (cpu_model_name(), torch.__version__, torch.get_num_threads(), repr(model.config), batch,
            dtypes, parts, fast.WINOGRAD_MAX_TILES, fast.ENABLED,
            tuple(sorted(forced.items())) if isinstance(forced, dict) else forced)


def choose_fast_paths(model: nn.Module, context: Callable[[str], AbstractContextManager],
                      forced: Mapping[str, bool] | str | None = None, batch: int = 1,
                      timer: Callable[[Candidate], tuple[float, float]] | None = None,
                      memo: bool = True) -> dict[str, dict]:
    """Time ``model``'s fast paths, keep each only where it measured faster; return the report.

    ``forced``: path or kind → on/off (not timed), or "default" (nothing timed: the choices
    before measurement, :func:`fast.default_on`); None reads ``PROJFUSION_FAST_PATHS``, whose
    entries also apply over a given mapping. ``timer``: (on_ms, off_ms) of a candidate
    (default :func:`time_pair`). Returns ``{name: {"on_ms", "off_ms", "used"}}`` (ms per frame
    for the encoders' paths, per refinement step for ``step.*``; ``used`` == on_ms < off_ms; a
    forced path has null times and ``"forced": true``).
    """
    env = parse_overrides(os.environ.get(ENV))
    if forced is None or env == "default":
        forced = env
    elif isinstance(forced, Mapping) and isinstance(env, dict):
        forced = {**forced, **env}
    if not fast.ENABLED:
        return {}
    key = _memo_key(model, context, batch, forced) if memo and timer is None else None
    report: dict[str, dict] = {}
    hit = _MEMO.get(key) if key is not None else None
    for cand in candidates(model, context, batch):
        if hit is not None and cand.name in hit:
            entry = dict(hit[cand.name])
        elif forced == "default":
            on = fast.default_on(cand.kind, cand.reduced)
            entry = {"on_ms": None, "off_ms": None, "used": on, "forced": True}
        elif isinstance(forced, Mapping) and (cand.name in forced or cand.kind in forced):
            on = bool(forced.get(cand.name, forced.get(cand.kind)))
            entry = {"on_ms": None, "off_ms": None, "used": on, "forced": True}
        else:
            on_ms, off_ms = (timer or time_pair)(cand)
            entry = {"on_ms": float(on_ms), "off_ms": float(off_ms),
                     "used": bool(on_ms < off_ms)}
        cand.switch(entry["used"])
        report[cand.name] = entry
    if key is not None and hit is None:
        _MEMO[key] = {k: dict(v) for k, v in report.items()}
        _LOG.info("%s", summary_line(report))
    return report


def summary_line(report: Mapping[str, Mapping]) -> str:
    """Return one log line of a :func:`choose_fast_paths` report."""
    if not report:
        return "fast paths: none apply"
    items = []
    for name, e in report.items():
        state = "on" if e["used"] else "off"
        if e.get("on_ms") is None:
            items.append(f"{name} {state} (forced)")
        else:
            items.append(f"{name} {state} ({e['on_ms']:.1f} ms on / {e['off_ms']:.1f} ms off)")
    return "fast paths: " + "; ".join(items)


def no_context(part: str) -> AbstractContextManager:
    """Return the float32 context of every part (for a model run without a calibrator)."""
    return nullcontext()
