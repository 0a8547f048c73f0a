"""Model configuration: YAML files in ``config/`` loaded into dataclasses.

Loading is strict: an unknown or mistyped key is an error that names it (with its path), so a
typo in a user's file never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import yaml

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


@dataclass
class ImageEncoderConfig:
    """DINOv2 ViT. ``embed_dim``/``depth``/``num_heads`` pick the size (ViT-S/14: 384/12/6)."""

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    patch_size: int = 14
    mlp_ratio: float = 4.0
    img_size: int = 518  # pos_embed grid = img_size / patch_size = 37×37, as the official weights
    pretrained: str = ""  # optional path to an official dinov2_*_pretrain.pth (strict load)


@dataclass
class PointEncoderConfig:
    """PointGPT-style point encoder. Points are divided by ``point_scale`` (metres) first."""

    num_points: int = 8192
    num_groups: int = 128
    group_size: int = 64
    width: int = 384
    depth: int = 6
    num_heads: int = 6
    mlp_ratio: float = 4.0
    point_scale: float = 50.0


@dataclass
class AlignmentConfig:
    """Coordinate alignment and harmonic embedding.

    ``margin`` is the paper's r_p: normalised coordinates are clamped to ±(1 + r_p).
    ``omega0`` defaults to 1/(1 + r_p) (the paper); the reference code used 0.33.
    ``min_depth`` (metres): points nearer than this in z are treated as behind the camera.
    """

    margin: float = 2.0
    num_harmonics: int = 6
    omega0: float | None = None
    min_depth: float = 0.1


@dataclass
class AttentionConfig:
    """Extrinsic-aware cross-attention.

    ``dual_branch=False`` is the paper's single-branch ablation.
    """

    num_heads: int = 6
    head_dim: int = 64
    dual_branch: bool = True


@dataclass
class AggregationConfig:
    planes: int = 96
    pool: tuple[int, int] = (2, 4)


@dataclass
class HeadConfig:
    hidden: tuple[int, ...] = (128, 128)


@dataclass
class CompatConfig:
    """Switches that reproduce the authors' code where its checkpoints need it (all off by default).

    ``translation_scale_quirk``: project group centres in 1/point_scale units with a metric
    translation (the reference's effective 50× translation). ``mirror_behind_camera``: project
    points with z ≤ 0 with their signed depth, no depth handling. ``index_grid``: patch tokens sit
    at pixel 14·c instead of their centre 14·c + 6.5.
    """

    translation_scale_quirk: bool = False
    mirror_behind_camera: bool = False
    index_grid: bool = False


@dataclass
class ModelConfig:
    name: str = "paper_kitti"
    image_size: tuple[int, int] = (224, 448)  # (height, width) the image is resized to
    image_encoder: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    point_encoder: PointEncoderConfig = field(default_factory=PointEncoderConfig)
    alignment: AlignmentConfig = field(default_factory=AlignmentConfig)
    attention: AttentionConfig = field(default_factory=AttentionConfig)
    aggregation: AggregationConfig = field(default_factory=AggregationConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    compat: CompatConfig = field(default_factory=CompatConfig)
    # when a frame has more points than needed, prefer the T_init frustum ×this
    crop_widen: float = 2.5

    @property
    def harmonic_omega0(self) -> float:
        a = self.alignment
        return a.omega0 if a.omega0 is not None else 1.0 / (1.0 + a.margin)

    def to_dict(self) -> dict:
        return _to_plain(dataclasses.asdict(self))


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    return value


def from_dict(cls: type, data: dict | None, path: str = "") -> Any:
    """Build dataclass ``cls`` from a nested dict; unknown keys raise ``KeyError`` naming them."""
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise TypeError(f"config {path or cls.__name__}: expected a mapping, "
                        f"got {type(data).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = path + "." if path else ""
        raise KeyError(f"unknown config key(s) {', '.join(where + k for k in unknown)}; "
                       f"expected one of: {', '.join(sorted(names))}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        sub = f"{path}.{name}" if path else name
        if dataclasses.is_dataclass(hint):
            kwargs[name] = from_dict(hint, value, sub)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def load_model_config(name_or_path: str | Path) -> ModelConfig:
    """Load a model config by name (``paper_kitti``, ``small_cpu``, …) or by YAML path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"model config {path} does not exist")
    with open(path) as f:
        try:
            data = yaml.safe_load(f)
        except yaml.YAMLError as exc:
            raise ValueError(f"model config {path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict) or "model" not in data:
        raise ValueError(f"model config {path}: expected a top-level 'model:' mapping")
    try:
        return from_dict(ModelConfig, data["model"], "model")
    except (KeyError, TypeError) as exc:
        raise ValueError(f"model config {path}: {exc.args[0]}") from exc
