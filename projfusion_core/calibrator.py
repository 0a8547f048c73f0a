"""``Calibrator``: the user-facing entry point that turns one frame into a refined ``T_cl``."""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
import time
from typing import Mapping, Sequence

import numpy as np
import torch

from .data.dataset import select_model_points
from .data.preprocessing import resize_image, scale_K
from .hardware import PRECISION_NAMES, resolve_precision
from .models.fast_paths import choose_fast_paths
from .models.inference import cast_for_inference, inference_modules, PARTS
from .models.projfusion import EncoderCache, ProjFusion

#: precision name → (autocast dtype or None, the parts that run in it; the rest run float32).
#: "bf16" reduces only the image encoder: with the shipped model, the point encoder and the
#: refinement step in bf16 moved results by ~0.4 cm each (point tokens and the aggregation's
#: first block carry the translation in small differences), the image encoder by ~0.001 cm.
#: "bf16-all" is the fastest mode and does not keep that agreement. Measured with
#: ``scripts/bf16_agreement.py`` (shipped model, 100 frames, 10° / 50 cm starts, 3 steps, the
#: maximum / median deviation from fp32): bf16 0.010° / 0.010 cm and 0.002° / 0.002 cm;
#: bf16-mixed 0.057° / 0.93 cm and 0.019° / 0.20 cm; bf16-all 0.17° / 8.5 cm and
#: 0.07° / 2.5 cm (each alone, 10 frames: the GPT blocks 0.27 cm, the mini-PointNet's conv4
#: 0.18 cm, the attention projections 0.31 cm, the first aggregation block 0.35 cm, the second
#: 0.05 cm). "bf16-mixed": every part in
#: bf16 but float32 where accuracy needs it — the mini-PointNet's first layer (it reads the
#: coordinates: :data:`FP32_KEPT`), and as in every reduced mode the norms, the heads, the
#: projection and harmonic embeddings, the attention logits and the extrinsic update (exp map);
#: ``auto`` takes it only for a model whose metadata records its agreement with fp32
#: (:func:`mixed_agreement`).
PRECISIONS = {"fp32": (None, ()), "bf16": (torch.bfloat16, ("image_encoder",)),
              "bf16-all": (torch.bfloat16, PARTS), "fp16": (torch.float16, PARTS),
              "bf16-mixed": (torch.bfloat16, PARTS)}
assert tuple(PRECISIONS) == PRECISION_NAMES
#: precision → modules whose weights stay float32 inside its reduced parts (cast_for_inference)
FP32_KEPT = {"bf16-mixed": ("point_encoder.mini_pointnet.conv1",)}
#: ``auto`` takes "bf16-mixed" instead of "bf16" only for a model whose metadata
#: ``bf16_agreement["bf16-mixed"]`` (the record ``scripts/bf16_agreement.py`` prints) measured
#: at least this many frames and a maximum deviation from fp32 within these bounds.
MIXED_MIN_FRAMES = 100
MIXED_MAX_ROT_DEG = 0.02
MIXED_MAX_TRANS_CM = 0.1


def mixed_agreement(metadata: Mapping | None) -> tuple[bool, str]:
    """Tell whether a model's recorded bf16-mixed agreement lets ``auto`` take it, and why.

    ``metadata["bf16_agreement"]["bf16-mixed"]`` = {"frames", "max_rot_deg", "max_trans_cm"}:
    the maximum deviation of the 3-step result from fp32's over that many frames.
    """
    record = ((metadata or {}).get("bf16_agreement") or {}).get("bf16-mixed")
    if not isinstance(record, Mapping):
        return False, "no bf16-mixed agreement recorded for this model"
    try:
        frames = int(record["frames"])
        rot, trans = float(record["max_rot_deg"]), float(record["max_trans_cm"])
    except (KeyError, TypeError, ValueError):
        return False, f"malformed bf16-mixed agreement record {dict(record)!r}"
    what = f"bf16-mixed measured {rot:.3f} deg / {trans:.3f} cm off fp32 on {frames} frames"
    if frames >= MIXED_MIN_FRAMES and rot <= MIXED_MAX_ROT_DEG and trans <= MIXED_MAX_TRANS_CM:
        return True, what
    return False, (f"{what} (needs >= {MIXED_MIN_FRAMES} frames within {MIXED_MAX_ROT_DEG} deg / "
                   f"{MIXED_MAX_TRANS_CM} cm)")


# Calibrator.encode runs both encoders inside the image encoder's context and can only switch
# autocast off for the point encoder: a policy may not reduce the point encoder alone.
assert all("image_encoder" in parts for _, parts in PRECISIONS.values()
           if "point_encoder" in parts), \
    "PRECISIONS: the point encoder needs the image encoder's dtype"


def part_dtype(precision: str, part: str):
    """Return the reduced dtype ``part`` (of :data:`PARTS`) runs in under ``precision``.

    None = float32.
    """
    dtype, parts = PRECISIONS[precision]
    return dtype if part in parts else None


DEFAULT_MODEL = Path(__file__).resolve().parent / "weights" / "small_cpu_synthetic.pt"

# Scales of the placeholder convergence confidence (see ``convergence_confidence``).
CONVERGENCE_ROT_RAD = np.deg2rad(1.0)
CONVERGENCE_TRANS_M = 0.025


@dataclass
class CalibrationResult:
    """Result of one calibration.

    ``T_cl``: 4×4 float64 LiDAR → camera optical after the last step; ``per_step``: the extrinsic
    after each step; ``xi_last``: the last update [ω (rad), v (m)]; ``confidence`` in [0, 1];
    ``timings``: milliseconds per stage.
    """

    T_cl: np.ndarray
    per_step: list[np.ndarray]
    confidence: float
    xi_last: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)


def convergence_confidence(xi_last: np.ndarray) -> float:
    """exp(−(‖ω‖/1° + ‖v‖/2.5 cm)) of the last update: 1 when the last step no longer moves.

    A convergence measure only; the pipeline's confidence combines stronger signals.
    """
    rot = float(np.linalg.norm(xi_last[:3])) / CONVERGENCE_ROT_RAD
    trans = float(np.linalg.norm(xi_last[3:])) / CONVERGENCE_TRANS_M
    return float(np.exp(-(rot + trans)))


def set_numpy_blas_threads(n: int) -> int | None:
    """Set the thread count of the OpenBLAS that numpy loaded (process-wide, Linux).

    Returns the previous count, or None when no OpenBLAS is found (e.g. numpy built against
    another BLAS).

    Why: numpy's OpenBLAS keeps its worker threads spinning for a while after a product, so the
    frustum crop's (N×3)·(3×3) product in ``prepare`` left a thread competing with torch's
    threads for the 2 cores during the encoders (measured: encode 279 -> 337 ms right after a
    crop; unchanged with one OpenBLAS thread). The products numpy does here are tiny.
    """
    import ctypes
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line}
    except OSError:
        return None
    previous = None
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", "", "_64"):
            for prefix in ("scipy_openblas", "openblas"):
                setter = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                getter = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                if setter is None:
                    continue
                if getter is not None:
                    getter.restype = ctypes.c_int
                    previous = int(getter())
                setter(ctypes.c_int(int(n)))
                return previous
    return previous


class Calibrator:
    """Runs a ``ProjFusion`` model on frames: preprocessing, encoders once, refinement steps.

    Args:
        model: the network (set to eval mode here; its modules become their inference classes,
            :func:`~projfusion_core.models.inference.inference_modules`, which compute as the
            training ones in training mode).
        device: "cpu", "cuda", "cuda:1", ….
        precision: a key of :data:`PRECISIONS`: "fp32"; "bf16" (autocast on the image encoder
            only, results as fp32's); "bf16-all" or "fp16" (autocast on all parts);
            "bf16-mixed" (all parts, float32 where accuracy needs it); or "auto": bf16 where it
            is native and measured faster on ``device``, else fp32
            (:func:`~projfusion_core.hardware.resolve_precision`), and there "bf16-mixed"
            instead of "bf16" for a model whose metadata records that it agrees with fp32
            (:func:`mixed_agreement`); the choice is in ``precision`` and why in
            ``precision_reason``.
        metadata: what the checkpoint says about the model (training data, metrics, …).
        seed: seed of the point sub-sampling, so that a frame always gives the same result.
        cast_weights: for a reduced precision, run a copy of the model whose matrix-product
            weights in the reduced parts are stored in that precision (see
            :func:`cast_for_inference`; ``model``'s weights are left alone) instead of converting
            them on every call; False = plain autocast.
        numpy_blas_threads: threads of numpy's OpenBLAS, set process-wide when the calibrator
            is made (see :func:`set_numpy_blas_threads`); None leaves them alone.
        fast_paths: "measure" (default): each alternative kernel path is timed on and off on
            this model and precision and kept only where it measured faster
            (:func:`~projfusion_core.models.fast_paths.choose_fast_paths`, a few hundred ms at
            most, once per configuration × precision in a process); "default": the fixed
            choices, nothing timed; or a mapping path/kind → bool forcing them. The
            environment variable ``PROJFUSION_FAST_PATHS`` overrides either. The report
            ``{name: {"on_ms", "off_ms", "used"}}`` is in ``fast_paths``.
    """

    def __init__(self, model: ProjFusion, device: str = "cpu", precision: str = "fp32",
                 metadata: dict | None = None, seed: int = 0, cast_weights: bool = True,
                 numpy_blas_threads: int | None = 1,
                 fast_paths: str | Mapping[str, bool] = "measure") -> None:
        if precision != "auto" and precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)} or 'auto', got "
                             f"{precision!r}")
        if precision in FP32_KEPT and not cast_weights:
            raise ValueError(f"precision {precision!r} keeps some weights float32 inside its "
                             "reduced parts: it needs cast_weights=True")
        auto = precision == "auto"
        precision, self.precision_reason = resolve_precision(precision, device)
        if auto and precision == "bf16":
            ok, why = mixed_agreement(metadata)
            if ok:
                precision = "bf16-mixed"
            self.precision_reason += f"; {why}" + ("" if ok else ": the image encoder only")
        if numpy_blas_threads is not None:
            set_numpy_blas_threads(numpy_blas_threads)
        self.device = torch.device(device)
        model = inference_modules(model.to(self.device).eval())
        dtype, parts = PRECISIONS[precision]
        if dtype is not None and cast_weights:
            model = cast_for_inference(model, dtype, parts, FP32_KEPT.get(precision, ())).eval()
        self.model = model
        self.precision = precision
        self.metadata = metadata or {}
        self.seed = seed
        self.config = model.config
        if fast_paths not in ("measure", "default") and not isinstance(fast_paths, Mapping):
            raise ValueError(f"fast_paths must be 'measure', 'default' or a mapping of path "
                             f"names to bools, got {fast_paths!r}")
        self.fast_paths = choose_fast_paths(
            model, self.precision_context,
            None if fast_paths == "measure" else fast_paths) if self.device.type == "cpu" else {}

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device: str = "cpu",
                        precision: str = "fp32") -> "Calibrator":
        """Load a checkpoint written by ``save_checkpoint``; ``None`` = the shipped model."""
        from .checkpoint import load_checkpoint
        if path is None or str(path) == "":
            path = DEFAULT_MODEL
            if not path.is_file():
                raise FileNotFoundError(
                    f"no default model is installed (expected {path}); pass a checkpoint path or "
                    "train one with projfusion-train")
        model, metadata = load_checkpoint(path, map_location="cpu")
        return cls(model, device=device, precision=precision, metadata=metadata)

    # ------------------------------------------------------------------ preprocessing
    def precision_context(self, part: str, precision: str | None = None):
        """Return the context ``part`` (of :data:`PARTS`) runs in under ``precision``.

        ``precision`` is a key of :data:`PRECISIONS` (default the calibrator's): autocast where
        the precision reduces it, nothing otherwise.
        """
        if part not in PARTS:
            raise ValueError(f"precision_context: part must be one of {PARTS}, got {part!r}")
        precision = self.precision if precision is None else precision
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {tuple(PRECISIONS)}, got {precision!r}")
        dtype, parts = PRECISIONS[precision]
        if dtype is None or part not in parts:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=dtype)

    def _checked(self, image_rgb: np.ndarray, points: np.ndarray, K: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validate a frame; return (image, finite xyz n×3 float32, K float64)."""
        image_rgb = np.asarray(image_rgb)
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
            raise ValueError(f"image_rgb must be H×W×3 uint8, "
                             f"got {image_rgb.shape} {image_rgb.dtype}")
        points = np.asarray(points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] < 3:
            raise ValueError(f"points must be N×3 or N×4, got shape {points.shape}")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K must be a finite 3×3 camera matrix with fx, fy > 0, "
                             f"got {K.tolist()}")
        xyz = points[:, :3]
        if np.isfinite(xyz).all():  # the usual case: one contiguous copy, no row mask
            xyz = np.ascontiguousarray(xyz)
        else:
            xyz = xyz[np.isfinite(xyz).all(axis=1)]
        if len(xyz) < self.config.point_encoder.group_size:
            raise ValueError(f"points: need at least {self.config.point_encoder.group_size} finite "
                             f"points, got {len(xyz)}")
        return image_rgb, xyz, K

    def _model_points(self, xyz: np.ndarray, T_init: np.ndarray, K: np.ndarray,
                      image_wh: tuple[int, int]) -> np.ndarray:
        """Choose the model's points for one start (seeded per call: the same start, the same)."""
        chosen = select_model_points(xyz, T_init, K, image_wh, self.config,
                                     np.random.default_rng(self.seed))
        return np.ascontiguousarray(chosen[:, :3], dtype=np.float32)

    def _model_image(self, image_rgb: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the image at the model size and its K (pixel centres, ``scale_K``)."""
        h, w = self.config.image_size
        if image_rgb.shape[:2] == (h, w):
            return image_rgb, K
        image, sx, sy = resize_image(image_rgb, (w, h))
        return image, scale_K(K, sx, sy)

    def prepare(self, image_rgb: np.ndarray, points: np.ndarray, K: np.ndarray,
                T_init: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Resize the image to the model size (K scaled) and pick the model's number of points.

        Returns (image H×W×3 uint8, points n×3 float32 metres, K of the resized image). A frame
        with exactly the model's number of points is used as given, in order; with more, points
        inside the INITIAL extrinsic's widened frustum are preferred; with fewer, some repeat.
        """
        image_rgb, xyz, K = self._checked(image_rgb, points, K)
        xyz = self._model_points(xyz, T_init, K, (image_rgb.shape[1], image_rgb.shape[0]))
        image, K_model = self._model_image(image_rgb, K)
        return image, xyz, K_model

    # ------------------------------------------------------------------ inference
    @torch.inference_mode()
    def encode(self, images: Sequence[np.ndarray], points: Sequence[np.ndarray],
               image_index: Sequence[int] | None = None) -> EncoderCache:
        """Encode prepared frames (model-size images, n×3 points) as one batch.

        ``image_index``: for each point set, the index of its image (several point sets may share
        one image, which is encoded once); default one image each.
        """
        img = torch.from_numpy(np.stack(images)).to(self.device)
        pts = torch.from_numpy(np.stack(points)).to(self.device)
        index = (None if image_index is None
                 else torch.as_tensor(list(image_index), dtype=torch.long, device=self.device))
        with self.precision_context("image_encoder"):
            cache = self.model.encode_uint8(
                img, pts, point_encoder_fp32=part_dtype(self.precision, "point_encoder") is None,
                image_index=index)
        return cache

    def calibrate(self, image_rgb: np.ndarray, points: np.ndarray, K: np.ndarray,
                  T_init: np.ndarray, steps: int = 3) -> CalibrationResult:
        """Refine ``T_init`` (4×4 ``T_cl``, metres) for one frame.

        The image is H×W×3 uint8, the points N×3/4.
        """
        return self.calibrate_hypotheses(image_rgb, points, K, np.asarray(T_init)[None], steps)[0]

    def calibrate_hypotheses(self, image_rgb: np.ndarray, points: np.ndarray, K: np.ndarray,
                             T_inits: np.ndarray, steps: int = 3, shared_crop: bool = False
                             ) -> list[CalibrationResult]:
        """Refine M extrinsic hypotheses (M×4×4) of one frame; the image is encoded once.

        Each hypothesis is calibrated as ``calibrate`` would calibrate it alone (its own point
        choice); ``shared_crop``: all take the first one's points (one point-encoder row) — for
        auxiliary hypotheses around one start, such as confidence probes.
        """
        T_inits = np.asarray(T_inits, dtype=np.float64).reshape(-1, 4, 4)
        return self.calibrate_batch([(image_rgb, points, K, T_inits)], steps, shared_crop)[0]

    def _refine(self, cache: EncoderCache, T_inits: np.ndarray, K_model: np.ndarray, steps: int,
                precision: str | None = None) -> tuple[list[np.ndarray], np.ndarray, list[float]]:
        """Run ``steps`` updates of the extrinsics ``T_inits`` (M, 4, 4) with a cache of M rows.

        Returns (the extrinsics after each step, each (M, 4, 4) float64; the last ξ (M, 6); ms per
        step). The steps run in ``precision``'s context for the ``step`` part (default: the
        calibrator's precision).
        """
        T = torch.from_numpy(np.asarray(T_inits, dtype=np.float64)).to(self.device, torch.float32)
        K_t = torch.from_numpy(np.asarray(K_model, dtype=np.float64)).to(self.device, torch.float32)
        per_step, step_ms = [], []
        xi = torch.zeros(T.shape[0], 6, device=self.device)
        with self.precision_context("step", precision):
            ts = time.perf_counter()
            for T, xi in self.model.iterate(cache, T, K_t, steps):
                per_step.append(T.double().cpu().numpy())
                step_ms.append((time.perf_counter() - ts) * 1e3)
                ts = time.perf_counter()
        return per_step, xi.double().cpu().numpy(), step_ms

    @torch.inference_mode()
    def calibrate_probed(self, image_rgb: np.ndarray, points: np.ndarray, K: np.ndarray,
                         T_init: np.ndarray, steps: int, probe_offsets: np.ndarray,
                         probe_step: int | None = None, probe_precision: str | None = None
                         ) -> tuple[CalibrationResult, list[CalibrationResult]]:
        """Calibrate from ``T_init`` (``steps`` ≥ 1 steps) with probes.

        At step ``probe_step`` (1-based; default the last) the M probes ``G_j·T_prev``
        (``probe_offsets`` (M, 4, 4); ``T_prev`` the estimate before that step) take one step as
        well; the encoders run once. Returns (main result, the M probe results, each one step from
        its start) — probes that land near the main run's result of that step say the network's
        update is consistent.

        ``probe_precision`` (a key of :data:`PRECISIONS`): None runs the probes in the main run's
        batch, in the calibrator's precision; a precision runs them in a batch of their own with
        that precision's step (e.g. ``"bf16-all"``: on an AMX CPU a batch of 7 probe steps costs
        ~0.4× fp32's); the main run equals a plain calibration either way (to float rounding:
        a batch of one instead of 1 + M).
        """
        probe_step = steps if probe_step is None else probe_step
        if steps < 1 or not 1 <= probe_step <= steps:
            raise ValueError(f"calibrate_probed: steps must be >= 1 and 1 <= probe_step <= steps, "
                             f"got steps={steps}, probe_step={probe_step}")
        if probe_precision is not None and probe_precision not in PRECISIONS:
            raise ValueError(f"calibrate_probed: probe_precision must be None or one of "
                             f"{tuple(PRECISIONS)}, got {probe_precision!r}")
        cache, owners, T_all, K_all, timings = self._prepare_encode(
            [(image_rgb, points, K, T_init)])
        before, _, ms_before = self._refine(cache, T_all, K_all, probe_step - 1)
        T_prev = before[-1] if before else T_all
        probe_starts = np.asarray(probe_offsets, dtype=np.float64).reshape(-1, 4, 4) @ T_prev[0]
        m = probe_starts.shape[0]

        def one_step(starts: np.ndarray, precision: str | None):
            return self._refine(cache.select(torch.zeros(len(starts), dtype=torch.long,
                                                         device=self.device)),
                                starts, np.repeat(K_all[:1], len(starts), axis=0), 1, precision)

        if probe_precision is None or m == 0:
            stepped, xi_stepped, ms_probed = one_step(np.concatenate([T_prev, probe_starts]), None)
            main_step, probe_T, xi_probes = stepped[0][:1], stepped[0][1:], xi_stepped[1:]
            xi_main = xi_stepped[:1]
        else:
            own, xi_main, ms_main = one_step(T_prev, None)
            probed, xi_probes, ms_p = one_step(probe_starts, probe_precision)
            main_step, probe_T = own[0], probed[0]
            ms_probed = [ms_main[0] + ms_p[0]]
        after, xi_after, ms_after = self._refine(cache, main_step, K_all, steps - probe_step)
        step_ms = ms_before + ms_probed + ms_after
        timings.update(steps_ms=step_ms, probes=m, probe_step=probe_step,
                       probe_precision=probe_precision or self.precision,
                       total_ms=timings["preprocess_ms"] + timings["encoders_ms"] + sum(step_ms))
        xi_last = xi_after if after else xi_main
        main = self._results([0], 1, T_all, [*before, main_step, *after], xi_last, timings)[0][0]
        probes = self._results([0] * m, 1, probe_starts, [probe_T], xi_probes, timings)[0]
        return main, probes

    @torch.inference_mode()
    def calibrate_batch(self, frames: Sequence[tuple], steps: int = 3,
                        shared_crop: bool = False) -> list[list[CalibrationResult]]:
        """Frames ``(image_rgb, points, K, T_inits M×4×4)`` → per frame, a result per hypothesis.

        All frames are encoded in one batch; all hypotheses of all frames refine in one batch.
        Each hypothesis gets the points ``calibrate`` would choose for it alone, unless
        ``shared_crop`` (a frame's hypotheses share its first one's).
        """
        t0 = time.perf_counter()
        cache, owners, T_all, K_all, timings = self._prepare_encode(frames, shared_crop)
        per_step, xi_last, step_ms = self._refine(cache, T_all, K_all, steps)
        timings.update(steps_ms=step_ms, total_ms=(time.perf_counter() - t0) * 1e3)
        return self._results(owners, len(frames), T_all, per_step, xi_last, timings)

    def _prepare_encode(self, frames: Sequence[tuple], shared_crop: bool = True):
        """Prepare and encode frames ``(image_rgb, points, K, T_inits)``.

        Each frame's image is resized and encoded once; its hypotheses get their own point
        choice (``shared_crop`` False; hypotheses whose choice is the same share one row) or the
        first one's. Returns (the cache with one row per hypothesis, the owning frame of each,
        T_inits (M, 4, 4), model-size K (M, 3, 3), timings).
        """
        t0 = time.perf_counter()
        images, clouds, image_of_cloud, rows, owners, T_list, K_list = [], [], [], [], [], [], []
        for i, (image_rgb, points, K, T_inits) in enumerate(frames):
            T_inits = np.asarray(T_inits, dtype=np.float64).reshape(-1, 4, 4)
            if not np.all(np.isfinite(T_inits)):
                raise ValueError("T_init must be finite")
            image_rgb, xyz, K = self._checked(image_rgb, points, K)
            image, K_model = self._model_image(image_rgb, K)
            images.append(image)
            size = (image_rgb.shape[1], image_rgb.shape[0])
            first = len(clouds)
            for j, T in enumerate(T_inits):
                chosen = None if (shared_crop and j) else self._model_points(xyz, T, K, size)
                if chosen is None or (j and np.array_equal(chosen, clouds[first])):
                    rows.append(first)
                    continue
                rows.append(len(clouds))
                clouds.append(chosen)
                image_of_cloud.append(i)
            owners += [i] * len(T_inits)
            T_list.append(T_inits)
            K_list += [K_model] * len(T_inits)
        t1 = time.perf_counter()
        cache = self.encode(images, clouds, image_of_cloud)
        t2 = time.perf_counter()
        if rows != list(range(len(clouds))):
            cache = cache.select(torch.tensor(rows, device=self.device))
        timings = {"preprocess_ms": (t1 - t0) * 1e3, "encoders_ms": (t2 - t1) * 1e3}
        return cache, owners, np.concatenate(T_list), np.stack(K_list), timings

    @staticmethod
    def _results(owners: list[int], n_frames: int, T_inits: np.ndarray, per_step: list[np.ndarray],
                 xi_last: np.ndarray, timings: dict) -> list[list[CalibrationResult]]:
        results: list[list[CalibrationResult]] = [[] for _ in range(n_frames)]
        for j, owner in enumerate(owners):
            T_final = per_step[-1][j] if per_step else T_inits[j]
            if not np.all(np.isfinite(T_final)):
                raise FloatingPointError("the network produced a non-finite extrinsic")
            results[owner].append(CalibrationResult(
                T_cl=T_final, per_step=[s[j] for s in per_step],
                confidence=convergence_confidence(xi_last[j]), xi_last=xi_last[j], timings=timings))
        return results
