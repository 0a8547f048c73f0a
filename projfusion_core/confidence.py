"""Per-frame confidence in [0, 1] from two independent signals and a fitted mapping.

* Self-consistency: the frame is refined from K extrinsic hypotheses around the initial one
  (one batched run; the encoders run once) and the spread of the K results about the main
  estimate (the one from ``T_init``) is measured: a frame whose answer depends on where the
  refinement starts is not to be trusted.
* Alignment, independent of the network (Levinson & Thrun 2013): LiDAR depth-discontinuity
  edges projected with the estimate against the image's edge map, compared with small
  perturbations of the estimate: is the estimate a local optimum of alignment?

A logistic mapping from these features to P(L2 success) is fitted on synthetic validation
scenes (``fit_confidence``) and stored in the checkpoint's metadata with its data and seed.
"""
from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, field
import json
import sys

import numpy as np

from .calibrator import CalibrationResult, Calibrator, part_dtype, PRECISIONS
from .geometry import calibration_errors, se3_exp_np
from .hardware import bf16_is_fast
from .metrics import auroc
from .signal.scorer import AlignmentScorer

ORIGINS = ("estimate", "first_step", "initial")
# the probes' step precision where bf16 is fast (ConfidenceEstimator's probe_precision="auto")
DEFAULT_PROBE_PRECISION = "bf16-all"
FEATURES = ("log_spread_rot_deg", "log_spread_trans_cm", "align_fraction", "align_margin",
            "log_step_rot_deg", "log_step_trans_cm")


def hypothesis_offsets(count: int, rot_deg: float, trans_m: float, seed: int = 0) -> np.ndarray:
    """Return ``count`` fixed start offsets G (count, 4, 4), applied as ``G·T_init``.

    The first is the identity. The others rotate by ``rot_deg`` about and translate by ``trans_m``
    along seeded random axes.
    """
    rng = np.random.default_rng(seed)
    out = [np.eye(4)]
    for _ in range(count - 1):
        a = rng.normal(size=3)
        b = rng.normal(size=3)
        xi = np.concatenate([a / np.linalg.norm(a) * np.deg2rad(rot_deg),
                             b / np.linalg.norm(b) * trans_m])
        out.append(se3_exp_np(xi))
    return np.stack(out)


def _distance(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    """(rotation angle in degrees, translation distance in cm) of Ta · Tb⁻¹."""
    d = Ta @ np.linalg.inv(Tb)
    cos = np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(100 * np.linalg.norm(d[:3, 3]))


@dataclass
class ConfidenceMapping:
    """Logistic map of standardised features to a confidence in [0, 1].

    ``threshold`` is the default.
    """

    features: tuple[str, ...] = FEATURES
    mean: list[float] = field(default_factory=lambda: [0.0] * len(FEATURES))
    std: list[float] = field(default_factory=lambda: [1.0] * len(FEATURES))
    weights: list[float] = field(default_factory=lambda: [0.0] * len(FEATURES))
    bias: float = 0.0
    threshold: float = 0.5
    fit: dict = field(default_factory=dict)

    def predict(self, x: np.ndarray) -> np.ndarray:
        z = (np.atleast_2d(x) - np.asarray(self.mean)) / np.asarray(self.std)
        return 1.0 / (1.0 + np.exp(-(z @ np.asarray(self.weights) + self.bias)))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["features"] = list(self.features)
        return d

    @classmethod
    def from_dict(cls, d: dict, features: tuple[str, ...] = FEATURES) -> "ConfidenceMapping":
        """Rebuild the mapping of :meth:`to_dict`; ValueError unless it uses ``features``."""
        d = dict(d)
        d["features"] = tuple(d.get("features", features))
        if d["features"] != tuple(features):
            raise ValueError(f"confidence mapping uses features {d['features']}, "
                             f"expected {tuple(features)}")
        return cls(**d)

    @classmethod
    def fit_logistic(cls, x: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 50,
                     target_precision: float = 0.95, fit_info: dict | None = None,
                     features: tuple[str, ...] = FEATURES) -> "ConfidenceMapping":
        """Fit by Newton's method (L2-regularised).

        ``x`` (n, len(features)) holds the features in the order of ``features``; threshold = the
        lowest one whose accepted set reaches ``target_precision`` L2 success on the fit data (0.5
        if none does).
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        mean, std = x.mean(0), x.std(0) + 1e-9
        z = np.concatenate([(x - mean) / std, np.ones((len(x), 1))], axis=1)
        w = np.zeros(z.shape[1])
        reg = l2 * np.eye(z.shape[1])
        reg[-1, -1] = 0
        for _ in range(iters):
            p = 1 / (1 + np.exp(-z @ w))
            grad = z.T @ (p - y) + reg @ w
            hess = (z * (p * (1 - p))[:, None]).T @ z + reg + 1e-9 * np.eye(z.shape[1])
            step = np.linalg.solve(hess, grad)
            w -= step
            if np.abs(step).max() < 1e-8:
                break
        m = cls(tuple(features), mean.tolist(), std.tolist(), w[:-1].tolist(), float(w[-1]), 0.5,
                dict(fit_info or {}))
        conf = m.predict(x)
        threshold = 0.5
        for t in np.unique(np.round(conf, 4)):
            sel = conf >= t
            if sel.sum() >= max(5, 0.05 * len(y)) and y[sel].mean() >= target_precision:
                threshold = float(t)
                break
        m.threshold = threshold
        m.fit.update({"samples": int(len(y)), "positives": int(y.sum()),
                      "auroc_fit": (float(auroc(conf[y > 0], conf[y == 0]))
                                    if 0 < y.sum() < len(y) else None)})
        return m


@dataclass
class ConfidentResult:
    """A calibration with its confidence and the features that gave it."""

    result: CalibrationResult
    confidence: float
    features: dict[str, float]
    hypotheses: list[np.ndarray]


class ConfidenceEstimator:
    """Calibrate a frame from K hypotheses and score the estimate.

    Args:
        calibrator: the ``Calibrator``.
        mapping: the fitted mapping (default: the calibrator's checkpoint metadata
            ``confidence_mapping``; without one, a documented hand-set mapping).
        hypotheses: K (8 by default), including the main run itself.
        hypothesis_rot_deg, hypothesis_trans_m: the offsets of the other starts.
        origin: where the K − 1 other starts are placed. ``"estimate"``: around the
            main run's estimate before its last step, refined in one batch with that last step
            (``Calibrator.calibrate_probed``) — a fixed-point test; for K = 8 the frame costs
            about 2× a plain run; ``"first_step"`` (default): around ``T_init``, refined one step
            in the batch of the main run's first step and compared with its result (same cost);
            ``"initial"``: around ``T_init``, each refined the full ``steps`` like the main run
            (K × the refinement cost). A fitted mapping records the estimator settings it was
            fitted with (``fit.estimator``); its origin is the default here. The held-out AUROC(L2)
            of each origin's fitted mapping is in the shipped model's card and JSON
            (``projfusion_core/weights/``), not here: measured figures go stale in docstrings.
        use_alignment: compute the alignment signal (costs one edge map per frame).
        probe_precision: the precision (a key of ``calibrator.PRECISIONS``) of the K − 1 other
            starts' step with the ``estimate`` and ``first_step`` origins; the main run keeps the
            calibrator's precision and its result is that of a plain calibration. ``"auto"``
            (default): the fitted mapping's setting (``fit.estimator.probe_precision``; else
            ``DEFAULT_PROBE_PRECISION``, ``"bf16-all"``) where
            bf16 is fast on the calibrator's device (``hardware.bf16_is_fast``), else None;
            None (also chosen when the precision's step dtype is the calibrator's own): the starts
            run in the main run's batch and precision. The spreads are measured
            in degrees and centimetres; bf16's effect on them (~0.4 cm) is far below their scale.
    """

    def __init__(self, calibrator: Calibrator, mapping: ConfidenceMapping | None = None,
                 hypotheses: int = 8, hypothesis_rot_deg: float = 2.0,
                 hypothesis_trans_m: float = 0.1,
                 use_alignment: bool = True, seed: int = 0, origin: str | None = None,
                 probe_precision: str | None = "auto") -> None:
        self.calibrator = calibrator
        meta = calibrator.metadata.get("confidence_mapping") if calibrator.metadata else None
        self.mapping = mapping or (ConfidenceMapping.from_dict(meta) if meta else default_mapping())
        fitted = self.mapping.fit.get("estimator", {}) if self.mapping.fit else {}
        # mappings fitted before the option existed used starts around T_init
        self.origin = origin or fitted.get(
            "origin", "initial" if self.mapping.fit.get("samples") else "first_step")
        if self.origin not in ORIGINS:
            raise ValueError(f"ConfidenceEstimator: origin must be one of {ORIGINS}, "
                             f"got {self.origin!r}")
        if probe_precision == "auto":
            wanted = fitted.get("probe_precision", DEFAULT_PROBE_PRECISION)
            fast = bf16_is_fast(getattr(calibrator, "device", "cpu"))
            probe_precision = wanted if wanted is None or fast else None
        if probe_precision is not None and probe_precision not in PRECISIONS:
            raise ValueError(f"ConfidenceEstimator: probe_precision must be 'auto', None or one of "
                             f"{tuple(PRECISIONS)}, got {probe_precision!r}")
        own = getattr(calibrator, "precision", "fp32")
        own_step = part_dtype(own, "step") if own in PRECISIONS else None
        if probe_precision is not None and part_dtype(probe_precision, "step") == own_step:
            probe_precision = None            # the same step dtype: share the main run's batch
        self.probe_precision = probe_precision
        # what the probes' step really runs in (recorded with a fitted mapping): the probe
        # precision, else the calibrator's own where that reduces the step
        ran_in = probe_precision or (own if own_step is not None else None)
        self.offsets = hypothesis_offsets(hypotheses, hypothesis_rot_deg, hypothesis_trans_m, seed)
        self.use_alignment = use_alignment
        self.settings = {"origin": self.origin, "hypotheses": int(hypotheses),
                         "hypothesis_rot_deg": hypothesis_rot_deg,
                         "hypothesis_trans_m": hypothesis_trans_m,
                         "seed": seed, "probe_precision": ran_in}

    def features(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, T_init: np.ndarray,
                 steps: int = 3, D=None,
                 distortion_model: str = "") -> tuple[CalibrationResult, dict, list]:
        """Run the K hypotheses; returns (main result, features, the K final extrinsics)."""
        T_init = np.asarray(T_init, dtype=np.float64)
        if self.origin in ("estimate", "first_step"):
            k = steps if self.origin == "estimate" else 1
            main, others = self.calibrator.calibrate_probed(image, points, K, T_init, steps,
                                                            self.offsets[1:], probe_step=k,
                                                            probe_precision=self.probe_precision)
            ref = main.per_step[k - 1] if main.per_step else main.T_cl   # main's result of step k
        else:
            # probes around one start: they share its points, as its main run's batch does
            results = self.calibrator.calibrate_hypotheses(image, points, K,
                                                           self.offsets @ T_init, steps,
                                                           shared_crop=True)
            main, others = results[0], results[1:]
            ref = main.T_cl
        results = [main, *others]
        dists = np.array([_distance(r.T_cl, ref) for r in others]) if others else np.zeros((1, 2))
        feats = {"log_spread_rot_deg": float(np.log1p(np.median(dists[:, 0]))),
                 "log_spread_trans_cm": float(np.log1p(np.median(dists[:, 1]))),
                 "log_step_rot_deg": float(np.log1p(np.degrees(np.linalg.norm(main.xi_last[:3])))),
                 "log_step_trans_cm": float(np.log1p(100 * np.linalg.norm(main.xi_last[3:])))}
        if self.use_alignment:
            # Only extrinsics within a few degrees of the estimate are scored: edge points
            # far outside its view never contribute (see AlignmentScorer's T_ref).
            scorer = AlignmentScorer(image, points, K, D, distortion_model, T_ref=main.T_cl,
                                     crop_margin_deg=5.0)
            stats = scorer.local_optimality(main.T_cl, deltas_deg=(1.0,), deltas_m=(0.05,))
            feats["align_fraction"] = float(stats["fraction_lower"])
            feats["align_margin"] = float(np.tanh(stats["margin"]))
        else:
            feats["align_fraction"], feats["align_margin"] = 0.5, 0.0
        return main, feats, [r.T_cl for r in results]

    def calibrate(self, image: np.ndarray, points: np.ndarray, K: np.ndarray, T_init: np.ndarray,
                  steps: int = 3) -> CalibrationResult:
        """Run ``Calibrator.calibrate`` with the fitted confidence (for an undistorted image).

        The features are added to ``result.timings["confidence_features"]``.
        """
        out = self(image, points, K, T_init, steps)
        out.result.timings = dict(out.result.timings, confidence_features=out.features)
        return out.result

    def __call__(self, image, points, K, T_init, steps: int = 3, D=None,
                 distortion_model: str = "") -> ConfidentResult:
        main, feats, finals = self.features(image, points, K, T_init, steps, D, distortion_model)
        x = np.array([[feats[k] for k in FEATURES]])
        conf = float(self.mapping.predict(x)[0])
        main.confidence = conf
        return ConfidentResult(main, conf, feats, finals)


def default_mapping() -> ConfidenceMapping:
    """Hand-set mapping used before a fit exists: spread 1°/2.5 cm and alignment F_c 0.75 → 0.5."""
    return ConfidenceMapping(FEATURES, mean=[np.log1p(1.0), np.log1p(2.5), 0.75, 0.0, 0.0, 0.0],
                             std=[0.3, 0.3, 0.15, 1.0, 1.0, 1.0],
                             weights=[-1.5, -1.5, 1.0, 0.0, 0.0, 0.0],
                             bias=0.0, threshold=0.5, fit={"kind": "hand-set default, not fitted"})


def collect(estimator: ConfidenceEstimator, frames, perturb_range: tuple[float, float], seed: int,
            steps: int = 3, progress: bool = False) -> tuple[np.ndarray, np.ndarray, list]:
    """Features and L2 labels of each frame (one perturbation each, drawn with ``seed``)."""
    from .data.perturbation import perturb, sample_perturbation
    rng = np.random.default_rng(seed)
    xs, ys, rows = [], [], []
    for i, frame in enumerate(frames):
        xi = sample_perturbation(rng, perturb_range[0], perturb_range[1])[0]
        T_init = perturb(frame.T_gt, xi)
        main, feats, _ = estimator.features(frame.image, frame.points, frame.K, T_init, steps,
                                            frame.D, frame.distortion_model)
        err = calibration_errors(main.T_cl, frame.T_gt)
        xs.append([feats[k] for k in FEATURES])
        ys.append(float(err["L2"][0]))
        rows.append({"frame": frame.frame_id, **feats, "L2": bool(err["L2"][0]),
                     "rot_rmse_deg": float(err["rot_rmse_deg"][0]),
                     "trans_rmse_cm": float(err["trans_rmse_cm"][0])})
        if progress and (i + 1) % 10 == 0:
            print(f"  confidence features: {i + 1} frames", file=sys.stderr, flush=True)
    return np.array(xs), np.array(ys), rows


def confidence_report(conf: np.ndarray, labels: np.ndarray, threshold: float) -> dict:
    """Build the JSON block of ``projfusion-eval --confidence``."""
    labels = np.asarray(labels) > 0.5
    above = conf >= threshold
    au = float(auroc(conf[labels], conf[~labels])) if labels.any() and (~labels).any() else None
    return {"auroc_L2": au, "threshold": float(threshold),
            "L2_above_threshold": float(labels[above].mean()) if above.any() else None,
            "fraction_above_threshold": float(above.mean())}


def fit_main(argv: list[str] | None = None) -> int:
    """Fit the mapping on synthetic validation scenes and store it in the checkpoint.

    ``python -m projfusion_core.confidence --checkpoint P --frames N --seed S``: the mapping is
    stored with its data and seed.
    """
    import torch
    from .checkpoint import load_checkpoint, save_checkpoint
    from .data.prefetch import prefetched
    from .evaluate import SyntheticEvalFrame
    p = argparse.ArgumentParser(prog="python -m projfusion_core.confidence",
                                description=fit_main.__doc__)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--first-scene", type=int, default=2_000_000,
                   help="synthetic scene seeds [first, first+frames): disjoint from training and "
                        "evaluation")
    p.add_argument("--perturb", type=float, nargs=2, default=(10.0, 0.5))
    p.add_argument("--rig-offset", type=float, nargs=2, metavar=("M", "DEG"), default=(0.0, 0.0),
                   help="each scene's rig is the nominal one moved by M metres and DEG degrees "
                        "(as projfusion-eval --rig-offset)")
    p.add_argument("--origin", choices=ORIGINS, default="first_step",
                   help="where the hypotheses start (see ConfidenceEstimator)")
    p.add_argument("--rows", default=None, help="write the per-frame features as JSON here")
    args = p.parse_args(argv)
    model, meta = load_checkpoint(args.checkpoint)
    estimator = ConfidenceEstimator(Calibrator(model, metadata=meta), mapping=default_mapping(),
                                    origin=args.origin)
    seeds = range(args.first_scene, args.first_scene + args.frames)
    offset = tuple(args.rig_offset)
    # the scenes of projfusion-eval's rule, rendered one ahead beside the calibration
    frames = prefetched(SyntheticEvalFrame("kitti", offset), seeds, workers=1)
    x, y, rows = collect(estimator, frames, tuple(args.perturb), args.seed, progress=True)
    mapping = ConfidenceMapping.fit_logistic(
        x, y, fit_info={"data": f"synthetic kitti scenes {seeds.start}..{seeds.stop - 1}"
                                + (f", rig offset {offset[0]} m / {offset[1]}°" if any(offset)
                                   else ""),
                        "perturbation": list(args.perturb), "seed": args.seed,
                        "estimator": estimator.settings,
                        "command": ("python -m projfusion_core.confidence "
                                    + " ".join(argv or sys.argv[1:]))})
    meta["confidence_mapping"] = mapping.to_dict()
    save_checkpoint(args.checkpoint, model, meta)
    if args.rows:
        with open(args.rows, "w") as f:
            json.dump(rows, f, indent=1)
    print(json.dumps(mapping.to_dict(), indent=2))
    del torch
    return 0


if __name__ == "__main__":
    sys.exit(fit_main())
