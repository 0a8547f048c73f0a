"""Building the pipeline's parts from a ``PipelineParams``.

The network (:func:`load_network`), the calibrator over it (:func:`calibrator_for`,
:func:`load_calibrator`, :func:`with_confidence`; :func:`base_calibrator` unwraps it) and the
fusion (:func:`fusion_from_params`). The pipelines themselves:
``CalibrationPipeline.from_params`` and ``camera_pipelines`` (``core.py``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .fusion import Fusion, RefinementGateAdapter, TemporalFusionAdapter, ThresholdFusion


def needs_network(params: Any) -> bool:
    """Whether a ``PipelineParams`` needs the network (all but ``refine.network: never``)."""
    return not (bool(getattr(params, "refine_enabled", False))
                and getattr(params, "refine_network", "auto") == "never")


def load_network(params: Any) -> Any:
    """Load the ``Calibrator`` of ``checkpoint``, ``device`` and ``precision``.

    A missing checkpoint is reported (FileNotFoundError) before torch loads.
    """
    if params.checkpoint and not Path(params.checkpoint).expanduser().is_file():
        raise FileNotFoundError(f"parameter 'checkpoint': {params.checkpoint} does not "
                                "exist (empty = the shipped model)")
    from projfusion_core.calibrator import Calibrator
    return Calibrator.from_checkpoint(
        str(Path(params.checkpoint).expanduser()) if params.checkpoint else None,
        device=params.device, precision=params.precision)


def calibrator_for(params: Any, network: Any) -> Any:
    """Return the calibrator a ``PipelineParams`` asks for, over a loaded ``network``.

    The network itself with the refinement (``refine.enabled``: it gives the confidence), None
    with ``refine.network: never``, else the network wrapped by :func:`with_confidence`
    (``confidence_hypotheses``).
    """
    if not needs_network(params):
        return None
    return (network if getattr(params, "refine_enabled", False)
            else with_confidence(network, params))


def load_calibrator(params: Any) -> Any:
    """Load the calibrator of a ``PipelineParams`` (:func:`load_network`, :func:`calibrator_for`).

    None with ``refine.network: never``: no model is loaded.
    """
    return calibrator_for(params, load_network(params)) if needs_network(params) else None


def with_confidence(calibrator: Any, params: Any) -> Any:
    """Return ``calibrator`` wrapped in a ``ConfidenceEstimator`` when asked for.

    Wrapped in a ``projfusion_core.confidence.ConfidenceEstimator`` with
    ``params.confidence_hypotheses`` hypotheses when that is > 1 (the fitted confidence: the
    mapping of the checkpoint's metadata, else the hand-set default); as it is when it is 1
    (the calibrator's own convergence confidence) or already an estimator.
    """
    k = int(getattr(params, "confidence_hypotheses", 1))
    if k <= 1:
        return calibrator
    from projfusion_core.confidence import ConfidenceEstimator
    if isinstance(calibrator, ConfidenceEstimator):
        return calibrator
    return ConfidenceEstimator(calibrator, hypotheses=k)


def base_calibrator(calibrator: Any) -> Any:
    """Return the ``Calibrator`` inside a ``ConfidenceEstimator`` (else ``calibrator`` itself)."""
    inner = getattr(calibrator, "calibrator", None)
    return inner if inner is not None and hasattr(inner, "calibrate") else calibrator


def fusion_from_params(params: Any, T_initial: np.ndarray | None = None) -> Fusion:
    """Return the fusion of a ``PipelineParams``.

    With ``refine.enabled`` the :class:`RefinementGateAdapter` (``min_confidence``,
    ``refine.deadband_sigma``, ``refine.step_fraction``, ``fusion.max_step_*``);
    else :class:`TemporalFusionAdapter`
    (``fusion.*``, ``min_confidence``, starting at ``T_initial``, default the params'
    ``initial_extrinsic``) when ``fusion.window_size`` > 1, else :class:`ThresholdFusion`
    (``min_confidence``).
    """
    if getattr(params, "refine_enabled", False):
        return RefinementGateAdapter(
            params.initial_extrinsic_matrix() if T_initial is None else T_initial,
            min_confidence=params.min_confidence, deadband_sigma=params.refine_deadband_sigma,
            max_step_rot_deg=params.fusion_max_step_rot_deg,
            max_step_trans_m=params.fusion_max_step_trans_m,
            step_fraction=params.refine_step_fraction)
    if int(params.fusion_window_size) <= 1:
        return ThresholdFusion(params.min_confidence)
    return TemporalFusionAdapter(
        params.initial_extrinsic_matrix() if T_initial is None else T_initial,
        window_size=params.fusion_window_size, max_age_s=params.fusion_max_age_s,
        min_confidence=params.min_confidence, min_agree=params.fusion_min_agree,
        agree_rot_deg=params.fusion_agree_rot_deg, agree_trans_m=params.fusion_agree_trans_m,
        max_step_rot_deg=params.fusion_max_step_rot_deg,
        max_step_trans_m=params.fusion_max_step_trans_m)
