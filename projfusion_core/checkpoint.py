"""Self-contained checkpoints, and import of the authors' released ProjFusion checkpoints.

Our format: one ``torch.save`` file ``{"format": "projfusion", "version": 1, "config": {...},
"state_dict": {...}, "state_sha256": "...", "metadata": {...}}`` loaded strictly: a mismatch
lists every missing and unexpected key, and weights that do not match their digest (a corrupt
file) are refused. Files written before the digest existed load without it; a
``<file>.sha256`` next to one (the shipped model has one) is checked against its bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import math
import os
from pathlib import Path
import re
import subprocess
import sys

import torch

from .config import (AggregationConfig, AlignmentConfig, AttentionConfig, CompatConfig, from_dict,
                     HeadConfig, ImageEncoderConfig, ModelConfig, PointEncoderConfig)
from .models.point_encoder import (convert_reference_point_encoder_state_dict,
                                   infer_point_encoder_config)
from .models.projfusion import ProjFusion

FORMAT = "projfusion"
VERSION = 1
REF_IMAGE = "encoder.fnet_2d.module._net."
REF_POINT = "encoder.fnet_3d.module."
REF_HARMONIC = "encoder.harmonic_embedding."


def git_commit() -> str:
    """Return the current git commit of this source tree, or "" outside a checkout."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def state_digest(state_dict: dict) -> str:
    """SHA-256 (hex) of a state dict: every tensor's name, dtype, shape and bytes, in key order.

    Stored with the weights by ``save_checkpoint``; a corrupt file no longer loads silently.
    """
    h = hashlib.sha256()
    for key in sorted(state_dict):
        t = state_dict[key].detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: str | Path, model: ProjFusion, metadata: dict | None = None) -> Path:
    """Write config, weights, their :func:`state_digest` and metadata to ``path``.

    The metadata: training data, range, metrics, git commit.
    """
    meta = dict(metadata or {})
    meta.setdefault("git_commit", git_commit())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")   # readers never see a partial file
    torch.save({"format": FORMAT, "version": VERSION, "config": model.config.to_dict(),
                "state_dict": state, "state_sha256": state_digest(state), "metadata": meta}, tmp)
    tmp.replace(path)
    return path


def file_sha256(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_sidecar(path: Path) -> None:
    """Check a ``<checkpoint>.sha256`` file next to the checkpoint against its bytes.

    The file (``sha256sum`` format: the hex digest first) must match the checkpoint's bytes (how
    the shipped model, saved before ``state_sha256`` existed, is protected).
    """
    side = path.with_name(path.name + ".sha256")
    if not side.is_file():
        return
    words = side.read_text().split()
    if not words or len(words[0]) != 64:
        raise ValueError(f"checkpoint {path}: {side.name} does not start with a SHA-256 digest")
    actual = file_sha256(path)
    if actual != words[0].lower():
        raise ValueError(f"checkpoint {path}: its SHA-256 {actual[:12]}… does not match "
                         f"{side.name} ({words[0][:12]}…): the file is corrupt or was replaced")


def load_state_dict_strict(model: torch.nn.Module, state_dict: dict, source: str = "") -> None:
    """``load_state_dict(strict=True)`` whose error lists missing/unexpected keys and bad shapes."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
              for k in sorted(set(own) & set(state_dict)) if own[k].shape != state_dict[k].shape]
    if missing or unexpected or shapes:
        where = f" from {source}" if source else ""
        parts = []
        if missing:
            parts.append(f"missing keys ({len(missing)}): {', '.join(missing)}")
        if unexpected:
            parts.append(f"unexpected keys ({len(unexpected)}): {', '.join(unexpected)}")
        if shapes:
            parts.append(f"shape mismatches ({len(shapes)}): {'; '.join(shapes)}")
        raise RuntimeError(f"cannot load state dict{where}: " + " | ".join(parts))
    model.load_state_dict(state_dict, strict=True)


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> tuple[ProjFusion, dict]:
    """Read a checkpoint written by ``save_checkpoint`` → (model in eval mode, metadata)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    _check_sidecar(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a bad file
        raise ValueError(f"checkpoint {path}: cannot be read ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        hint = (" (it looks like an authors' checkpoint: convert it with "
                "projfusion-import-reference)"
                if isinstance(ckpt, dict) and "model" in ckpt else "")
        raise ValueError(f"checkpoint {path}: not a {FORMAT} checkpoint{hint}")
    if ckpt.get("version") != VERSION:
        raise ValueError(f"checkpoint {path}: version {ckpt.get('version')} is not supported "
                         f"(expected {VERSION})")
    digest = ckpt.get("state_sha256")
    if digest is not None and state_digest(ckpt["state_dict"]) != digest:
        raise ValueError(f"checkpoint {path}: the weights do not match the SHA-256 stored with "
                         "them: the file is corrupt (copy or download it again)")
    config = from_dict(ModelConfig, ckpt["config"])
    model = ProjFusion(config)
    load_state_dict_strict(model, ckpt["state_dict"], str(path))
    return model.eval(), dict(ckpt.get("metadata", {}))


# ---------------------------------------------------------------------- reference import
def _head_key(key: str) -> str | None:
    """Map one reference head key (everything after the encoders) to ours.

    None if it is not a head key.
    """
    m = re.fullmatch(r"encoder\.(rot|tsl)_cross_attention\.(.+)", key)
    if m:
        names = {"norm.gamma": "query_norm.weight", "norm.beta": "query_norm.bias",
                 "q_norm.gamma": "q_gain", "k_norm.gamma": "k_gain", "to_q.weight": "q_proj.weight",
                 "to_kv.weight": "kv_proj.weight", "to_out.0.weight": "out_proj.weight"}
        return f"{m[1]}_attention.{names[m[2]]}" if m[2] in names else None
    m = re.fullmatch(r"(rot|tsl)_aggregation\.head_conv\.(\d+)\.(.+)", key)
    if m:
        rest = m[3].replace("downsample.", "shortcut.")
        return f"{m[1]}_aggregation.blocks.{m[2]}.{rest}"
    m = re.fullmatch(r"(rot|tsl)_mlp\.head_mlps\.(\d+)\.(weight|bias)", key)
    if m:
        return m[1], int(m[2]), m[3]  # resolved once the depth of the MLP is known
    return None


def convert_reference_state_dict(reference: dict, image_size: tuple[int, int] = (224, 448),
                                 margin: float = 2.0) -> tuple[ModelConfig, dict, dict]:
    """Convert the authors' ``ckpt['model']`` (or the whole ckpt) to ours.

    Returns (our config, our state dict, report).

    The architecture (depths, widths, heads, harmonic frequencies) is inferred from the keys and
    shapes; the compatibility switches are set. Every reference key is either mapped or listed in
    ``report["unused"]`` (PointGPT parts that inference never runs); any other key is an error.
    """
    sd = reference.get("model", reference) if isinstance(reference, dict) else reference
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}
    image = {k[len(REF_IMAGE):]: v for k, v in sd.items() if k.startswith(REF_IMAGE)}
    point = {k[len(REF_POINT):]: v for k, v in sd.items() if k.startswith(REF_POINT)}
    harmonic = {k[len(REF_HARMONIC):]: v for k, v in sd.items() if k.startswith(REF_HARMONIC)}
    rest = {k: v for k, v in sd.items()
            if not k.startswith((REF_IMAGE, REF_POINT, REF_HARMONIC))}
    if not image or not point:
        raise ValueError("not a ProjFusion reference checkpoint: expected keys under "
                         f"{REF_IMAGE!r} and {REF_POINT!r}")

    # Image encoder: DINOv2 names are ours.
    embed = image["cls_token"].shape[-1]
    depth = 1 + max(int(m[1]) for k in image if (m := re.match(r"blocks\.(\d+)\.", k)))
    patch = image["patch_embed.proj.weight"].shape[-1]
    grid = math.isqrt(image["pos_embed"].shape[1] - 1)
    image_cfg = ImageEncoderConfig(embed_dim=embed, depth=depth, num_heads=max(1, embed // 64),
                                   patch_size=patch, img_size=grid * patch,
                                   mlp_ratio=image["blocks.0.mlp.fc1.weight"].shape[0] / embed)
    # Point encoder.
    point_ours, unused = convert_reference_point_encoder_state_dict(point)
    pinfo = infer_point_encoder_config(point)
    point_cfg = PointEncoderConfig(**{k: v for k, v in pinfo.items()
                                      if k in PointEncoderConfig.__dataclass_fields__})
    # Harmonic embedding: constants, checked against the config they imply.
    freqs = harmonic.get("_frequencies")
    if freqs is None:
        raise ValueError("reference checkpoint has no encoder.harmonic_embedding._frequencies")
    omega0 = float(freqs[0]) / math.pi
    half_pi = harmonic.get("_zero_half_pi")
    if half_pi is not None and not torch.allclose(half_pi.float(),
                                                  torch.tensor([0.0, math.pi / 2])):
        raise ValueError(f"unexpected harmonic _zero_half_pi {half_pi.tolist()}")
    # Head.
    head, mlp = {}, {}
    for key, value in rest.items():
        mapped = _head_key(key)
        if mapped is None:
            raise ValueError(f"reference key {key!r} is not known to the converter")
        if isinstance(mapped, tuple):
            mlp[mapped] = value
        else:
            head[mapped] = value
    for branch in ("rot", "tsl"):
        indices = sorted({i for (b, i, _) in mlp if b == branch})
        if not indices:
            raise ValueError(f"reference checkpoint has no {branch}_mlp.head_mlps.* keys")
        for n, i in enumerate(indices):
            name = "out" if i == indices[-1] else f"hidden.{n}"
            for kind in ("weight", "bias"):
                if (branch, i, kind) in mlp:
                    head[f"{branch}_head.{name}.{kind}"] = mlp[(branch, i, kind)]
    heads_shape = rest["encoder.rot_cross_attention.q_norm.gamma"].shape  # (heads, 1, head_dim)
    planes = rest["rot_aggregation.head_conv.1.conv1.weight"].shape[0]
    agg_in = rest["rot_mlp.head_mlps.0.weight"].shape[1]
    pool = (2, 4) if agg_in == planes * 8 else (1, agg_in // planes)
    hidden = tuple(head[f"rot_head.hidden.{n}.weight"].shape[0]
                   for n in range(len([k for k in head if k.startswith("rot_head.hidden.")
                                       and k.endswith(".weight")])))
    config = ModelConfig(
        name="reference_import", image_size=tuple(image_size), image_encoder=image_cfg,
        point_encoder=point_cfg,
        alignment=AlignmentConfig(margin=margin, num_harmonics=len(freqs), omega0=omega0),
        attention=AttentionConfig(num_heads=heads_shape[0], head_dim=heads_shape[-1],
                                  dual_branch=True),
        aggregation=AggregationConfig(planes=planes, pool=pool), head=HeadConfig(hidden=hidden),
        compat=CompatConfig(translation_scale_quirk=True, mirror_behind_camera=True,
                            index_grid=True))
    ours = {f"image_encoder.{k}": v for k, v in image.items()}
    ours |= {f"point_encoder.{k}": v for k, v in point_ours.items()}
    ours |= head
    ours = {k: (v.float() if v.is_floating_point() else v) for k, v in ours.items()}
    report = {"mapped": len(sd) - len(unused) - len(harmonic), "unused": sorted(unused),
              "constants": sorted(REF_HARMONIC + k for k in harmonic)}
    return config, ours, report


def import_reference(src: str | Path, dst: str | Path, image_size: tuple[int, int] = (224, 448),
                     margin: float = 2.0) -> dict:
    """Convert an authors' checkpoint file into ours; returns the conversion report."""
    src = Path(src)
    try:
        reference = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"{src}: cannot be read as a torch checkpoint ({exc})") from exc
    config, state, report = convert_reference_state_dict(reference, image_size, margin)
    model = ProjFusion(config)
    load_state_dict_strict(model, state, str(src))
    extra = {k: reference[k] for k in ("epoch", "best_loss")
             if isinstance(reference, dict) and k in reference}
    save_checkpoint(dst, model, {"source": f"reference checkpoint {src.name}", "reference": extra,
                                 "conversion": report})
    return report


def import_reference_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="projfusion-import-reference",
        description="Convert an authors' ProjFusion checkpoint (model_kitti_r10_t0.5.pth, …) "
                    "into a projfusion checkpoint that Calibrator.from_checkpoint loads.")
    parser.add_argument("input", help="the authors' .pth file")
    parser.add_argument("output", help="where to write our checkpoint")
    parser.add_argument("--image-size", type=int, nargs=2, default=(224, 448), metavar=("H", "W"))
    parser.add_argument("--margin", type=float, default=2.0,
                        help="projection margin r_p (default 2)")
    args = parser.parse_args(argv)
    try:
        report = import_reference(args.input, args.output, tuple(args.image_size), args.margin)
    except (ValueError, KeyError, RuntimeError, FileNotFoundError) as exc:
        print(f"projfusion-import-reference: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.output}: {report['mapped']} keys mapped, {len(report['unused'])} unused at "
          f"inference, {len(report['constants'])} constants checked")
    return 0


if __name__ == "__main__":
    sys.exit(import_reference_main())
