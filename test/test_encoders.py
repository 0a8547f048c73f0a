"""Image (DINOv2 ViT) and point (PointGPT-style) encoders against the reference fixtures.

Fixtures: ``../shared/fixtures/{dinov2_vit_s14_depth2.pt, pointgpt_encoder.pt, *.tsv}``
(see that directory's README, sections 1, 2 and 4).
"""
from __future__ import annotations

import ast
import os
from pathlib import Path
import sys

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

try:
    from conftest import require_shared
except ImportError:  # stand-alone fallback with the same behaviour
    def require_shared(relpath=""):
        p = REPO_ROOT.parent / "shared" / relpath
        if not p.exists():
            msg = f"reference data not found: {p}"
            if os.environ.get("CI", "").strip().lower() == "true":
                pytest.fail(msg, pytrace=False)
            pytest.skip(msg)
        return p

from projfusion_core.models.grouping import (  # noqa: E402
    chain_order,
    farthest_point_sample,
    knn_indices,
)
from projfusion_core.models.image_encoder import (  # noqa: E402
    build_image_encoder,
    convert_reference_image_encoder_state_dict,
    DinoVisionTransformer,
    ImageNormalizer,
    normalize_image,
    vit_small,
    vit_tiny_cpu,
)
from projfusion_core.models.layers import sine_position_embedding  # noqa: E402
from projfusion_core.models.point_encoder import (  # noqa: E402
    convert_reference_point_encoder_state_dict,
    infer_point_encoder_config,
    point_encoder_cpu,
    PointEncoder,
    pointgpt_tiny,
    REFERENCE_POINT_ENCODER_PREFIX,
)

ENC_ATOL = 2e-5


def _load(name):
    return torch.load(require_shared(f"fixtures/{name}"), weights_only=True)


def _read_tsv(name):
    rows = []
    for line in require_shared(f"fixtures/{name}").read_text().splitlines():
        if line.strip():
            key, shape = line.split("\t")
            rows.append((key, tuple(ast.literal_eval(shape))))
    return rows


def _maxdiff(a, b):
    return (a.float() - b.float()).abs().max().item()


# ============================================================================ DINOv2
@pytest.fixture(scope="module")
def dino():
    return _load("dinov2_vit_s14_depth2.pt")


@pytest.fixture(scope="module")
def dino_model(dino):
    cfg = dino["config"]
    m = build_image_encoder(cfg["embed_dim"], cfg["depth"], cfg["num_heads"], cfg["mlp_ratio"],
                            patch_size=cfg["patch_size"], img_size=cfg["img_size"],
                            init_values=cfg["init_values"],
                            interpolate_offset=cfg["interpolate_offset"],
                            interpolate_antialias=cfg["interpolate_antialias"])
    sd = convert_reference_image_encoder_state_dict(dino["state_dict"], model=m)
    m.load_state_dict(sd, strict=True)
    return m.eval()


def test_dinov2_fixture(dino, dino_model):
    m, x, inter = dino_model, dino["input"], dino["intermediates"]
    assert m.patch_grid(*x.shape[-2:]) == (16, 32)
    with torch.inference_mode():
        pos = m.interpolate_pos_encoding(16, 32)
        patch = m.patch_embed(x)
        t = m.prepare_tokens(x)
        b0 = m.blocks[0](t)
        b1 = m.blocks[1](b0)
        out = m(x)
        cls = m.forward_tokens(x)[:, 0]
    diffs = {
        "pos_embed_interpolated": _maxdiff(pos, inter["pos_embed_interpolated"]),
        "patch_embed_out": _maxdiff(patch, inter["patch_embed_out"]),
        "tokens_after_prepare": _maxdiff(t, inter["tokens_after_prepare"]),
        "block0_out": _maxdiff(b0, inter["block0_out"]),
        "block1_out": _maxdiff(b1, inter["block1_out"]),
        "x_norm_patchtokens": _maxdiff(out, dino["x_norm_patchtokens"]),
        "x_norm_clstoken": _maxdiff(cls, dino["x_norm_clstoken"]),
    }
    print("\nDINOv2 max abs diffs:", {k: f"{v:.2e}" for k, v in diffs.items()})
    assert out.shape == (1, 512, 384)
    assert diffs["pos_embed_interpolated"] <= 1e-5
    for k in ("patch_embed_out", "tokens_after_prepare", "block0_out", "block1_out",
              "x_norm_patchtokens", "x_norm_clstoken"):
        assert diffs[k] <= ENC_ATOL, k


def test_dinov2_wrong_interpolation_is_detectable(dino, dino_model):
    """Resizing with size=(16, 32) (scale 37/16) instead of the +0.1 offsets is visibly wrong."""
    import torch.nn.functional as F
    pe = dino_model.pos_embed[:, 1:].reshape(1, 37, 37, -1).permute(0, 3, 1, 2)
    with torch.no_grad():
        wrong = F.interpolate(pe, size=(16, 32), mode="bicubic", align_corners=False)
    wrong = wrong.permute(0, 2, 3, 1).reshape(1, 512, -1)
    assert _maxdiff(wrong, dino["intermediates"]["pos_embed_interpolated"][:, 1:]) > 1e-2


def test_image_preprocessing(dino):
    x = dino["input"]
    u8 = dino["input_uint8_hwc"]
    assert u8.dtype == torch.uint8
    assert _maxdiff(normalize_image(u8), x) <= 1e-6
    assert _maxdiff(DinoVisionTransformer.preprocess(u8.unsqueeze(0)), x) <= 1e-6
    assert _maxdiff(ImageNormalizer()(u8.permute(2, 0, 1).float() / 255), x) <= 1e-6


def test_pos_embed_cache_invalidation(dino, dino_model):
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    m = build_image_encoder(64, 1, 2).eval()
    with torch.no_grad():
        a = m.interpolate_pos_encoding(16, 32)
        assert m.interpolate_pos_encoding(16, 32) is a  # cached in eval
        m.pos_embed.add_(1.0)  # in-place change → new version
        b = m.interpolate_pos_encoding(16, 32)
        assert torch.allclose(b, a + 1.0, atol=1e-5)
        m.load_state_dict({k: v.clone() for k, v in m.state_dict().items()})
        assert not m._pos_cache
        m.interpolate_pos_encoding(16, 32)
    m.train()
    assert not m._pos_cache
    c = m.interpolate_pos_encoding(16, 32)
    assert c.requires_grad and not m._pos_cache  # no caching while training
    # the native 37x37 grid is used as stored
    assert m.interpolate_pos_encoding(37, 37) is m.pos_embed
    # a model built under inference_mode (inference-tensor parameters) works too
    with torch.inference_mode():
        mi = build_image_encoder(64, 1, 2).eval()
        y = mi(torch.randn(1, 3, 28, 56))
        assert y.shape == (1, 8, 64) and mi(torch.randn(1, 3, 28, 56)).shape == (1, 8, 64)


def test_vit_small_official_keys_strict():
    rows = _read_tsv("dinov2_vits14_keys.tsv")
    assert len(rows) == 175
    m = vit_small()
    ours = m.state_dict()
    assert set(ours) == {k for k, _ in rows}
    for k, shape in rows:
        assert tuple(ours[k].shape) == shape, k
    g = torch.Generator().manual_seed(0)
    official = {k: torch.randn(shape, generator=g) for k, shape in rows}
    sd = convert_reference_image_encoder_state_dict(official, model=m)
    loaded = m.load_state_dict(sd, strict=True)
    assert (loaded.missing_keys, loaded.unexpected_keys) == ([], [])
    # every tensor arrived as it was (the names are DINOv2's: nothing renamed or reshaped)
    got = m.state_dict()
    assert set(got) == set(official)
    changed = [k for k in official if not torch.equal(got[k], official[k])]
    assert not changed, changed[:5]
    assert torch.equal(m.pos_embed, official["pos_embed"])
    missing = dict(official)
    del missing["blocks.11.ls2.gamma"]
    with pytest.raises(RuntimeError, match="blocks.11.ls2.gamma"):
        m.load_state_dict(missing, strict=True)
    with pytest.raises(ValueError, match="blocks.11.ls2.gamma"):
        convert_reference_image_encoder_state_dict(missing, model=m)
    with pytest.raises(KeyError):
        convert_reference_image_encoder_state_dict(
            {"encoder.fnet_2d.module._net.norm.weight": torch.ones(384)})
    # parameter count of the official model (pos_embed, cls_token and mask_token included)
    assert sum(p.numel() for p in m.parameters()) == 22_056_576
    assert sum(n for _, s in rows for n in [torch.Size(s).numel()]) == 22_056_576


def test_vit_tiny_cpu_forward():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    m = vit_tiny_cpu().eval()
    with torch.no_grad():
        y = m(torch.randn(2, 3, 112, 224))
    assert y.shape == (2, 8 * 16, 128)
    assert m.pos_embed.shape == (1, 1 + 37 * 37, 128)
    with pytest.raises(ValueError):
        m(torch.randn(1, 3, 100, 224))


# ============================================================================ PointGPT
@pytest.fixture(scope="module")
def pgpt():
    return _load("pointgpt_encoder.pt")


@pytest.fixture(scope="module")
def pgpt_model(pgpt):
    sd, unused = convert_reference_point_encoder_state_dict(pgpt["state_dict"])
    assert set(unused) == {"cls_token", "cls_pos", "sos_pos", "norm.weight", "norm.bias",
                           "blocks.sos",
                           "blocks.increase_dim.0.weight", "blocks.increase_dim.0.bias",
                           "generator_blocks.sos", "generator_blocks.ln_f.weight",
                           "generator_blocks.ln_f.bias", "generator_blocks.increase_dim.0.weight",
                           "generator_blocks.increase_dim.0.bias"}
    cfg = infer_point_encoder_config(pgpt["state_dict"])
    used = pgpt["config"]["used"]
    assert (cfg["width"], cfg["depth"], cfg["num_heads"], cfg["encoder_dims"]) == (
        used["trans_dim"], used["depth"], used["num_heads"], used["encoder_dims"])
    cfg.update(num_groups=used["num_group"], group_size=used["group_size"])
    m = PointEncoder(**cfg)
    m.load_state_dict(sd, strict=True)
    return m.eval()


def test_pointgpt_grouping_exact(pgpt, pgpt_model):
    pts = pgpt["input_points"]
    assert torch.equal(pgpt["input_points_m"] / 50.0, pts)  # the caller's division
    with torch.inference_mode():
        nb, centers, fps_idx, knn_idx, order = pgpt_model.group(pts)
    assert fps_idx.dtype == knn_idx.dtype == order.dtype == torch.int64
    assert torch.equal(fps_idx, pgpt["fps_idx"])
    assert torch.equal(knn_idx, pgpt["knn_idx"])
    assert torch.equal(order, pgpt["sort_order"])
    assert torch.equal(farthest_point_sample(pts, 128, backend="torch"), pgpt["fps_idx"])
    d_c, d_n = (_maxdiff(centers, pgpt["centers"]),
                _maxdiff(nb, pgpt["intermediates"]["neighborhood"]))
    print(f"\nPointGPT centers {d_c:.2e}, neighborhood {d_n:.2e}")
    assert d_c <= 1e-7 and d_n <= 1e-7


def test_pointgpt_features(pgpt, pgpt_model):
    m, inter = pgpt_model, pgpt["intermediates"]
    with torch.inference_mode():
        tokens = m.embed(inter["neighborhood"])
        pos = m.pos_embed(pgpt["centers"])
        l0 = m.blocks[0](tokens, pos)
        l1 = m.blocks[1](l0, pos)
        feats, centers = m(pgpt["input_points"])
    diffs = {
        "group_tokens": _maxdiff(tokens, inter["group_tokens"]),
        "pos": _maxdiff(pos, inter["pos"]),
        "layer0_out": _maxdiff(l0, inter["layer0_out"]),
        "layer1_out": _maxdiff(l1, inter["layer1_out"]),
        "features": _maxdiff(feats, pgpt["features"]),
    }
    print("\nPointGPT max abs diffs:", {k: f"{v:.2e}" for k, v in diffs.items()})
    assert feats.shape == (1, 128, 384) and torch.equal(centers, pgpt["centers"])
    for k, v in diffs.items():
        assert v <= ENC_ATOL, k


def test_minipointnet_train_path_matches_eval_path(pgpt, pgpt_model):
    """The training code path (unfolded BN) gives the eval path's result with frozen BN stats."""
    mp = pgpt_model.mini_pointnet
    nb = pgpt["intermediates"]["neighborhood"]
    with torch.no_grad():
        ev = mp(nb)
        mp.train()
        mp.bn1.eval()
        mp.bn2.eval()
        tr = mp(nb)
        mp.eval()
    assert _maxdiff(ev, tr) <= 1e-5


def test_point_encoder_batch_consistency(pgpt, pgpt_model):
    pts = pgpt["input_points"][0]
    g = torch.Generator().manual_seed(1)
    other = pts[torch.randperm(pts.shape[0], generator=g)][:5000] * 0.9
    with torch.no_grad():
        f0, c0 = pgpt_model(pts[None, :5000])
        f1, c1 = pgpt_model(other[None])
        fb, cb = pgpt_model(torch.stack([pts[:5000], other]))
    assert torch.equal(cb, torch.cat([c0, c1]))
    assert _maxdiff(fb, torch.cat([f0, f1])) <= 1e-5


def _ref_fps(xyz, n):
    idx, dist, far = [], torch.full((xyz.shape[0],), 1e10), 0
    for _ in range(n):
        idx.append(far)
        d = ((xyz[:, 0] - xyz[far, 0]) ** 2 + (xyz[:, 1] - xyz[far, 1]) ** 2
             + (xyz[:, 2] - xyz[far, 2]) ** 2)
        dist = torch.minimum(dist, d)
        far = int(dist.argmax())
    return torch.tensor(idx)


def test_fps_ties_and_backends():
    g = torch.Generator().manual_seed(0)
    # integer lattice points (many exact ties), some duplicated
    base = torch.randint(0, 4, (2, 300, 3), generator=g).float()
    for backend in ("numpy", "torch"):
        got = farthest_point_sample(base, 40, backend=backend)
        for b in range(2):
            assert torch.equal(got[b], _ref_fps(base[b], 40)), backend
    x = torch.randn(3, 2000, 3, generator=g)
    assert torch.equal(farthest_point_sample(x, 64, backend="numpy"),
                       farthest_point_sample(x, 64, backend="torch"))


def _sqd(q, r):
    """Squared distances accumulated x, then y, then z (the reference's order)."""
    dd = (q[:, :, None, :] - r[:, None, :, :]) ** 2
    return dd[..., 0] + dd[..., 1] + dd[..., 2]


def test_knn_ties_match_stable_sort():
    g = torch.Generator().manual_seed(0)
    ref = torch.randint(0, 5, (2, 400, 3), generator=g).float()  # many equal distances
    q = torch.randint(0, 5, (2, 30, 3), generator=g).float()
    d = _sqd(q, ref)
    expect = d.sort(dim=-1, stable=True)[1][..., :17]
    assert torch.equal(knn_indices(q, ref, 17), expect)
    # continuous data (no ties)
    ref = torch.rand(2, 3000, 3, generator=g)
    q = ref[:, :50]
    d = _sqd(q, ref)
    assert torch.equal(knn_indices(q, ref, 32), d.sort(dim=-1, stable=True)[1][..., :32])
    assert torch.equal(knn_indices(q, ref, 3000), d.sort(dim=-1, stable=True)[1])


def test_chain_order_matches_naive():
    g = torch.Generator().manual_seed(0)
    c = torch.rand(2, 40, 3, generator=g)
    got = chain_order(c)
    assert torch.equal(chain_order(c, backend="torch"), got)
    for b in range(2):
        visited, cur, order = {0}, 0, [0]
        for _ in range(39):
            d = ((c[b] - c[b, cur]) ** 2).sum(-1)
            d[list(visited)] = float("inf")
            cur = int(d.argmin())
            visited.add(cur)
            order.append(cur)
        assert got[b].tolist() == order
    assert sorted(got[0].tolist()) == list(range(40))


def test_sine_position_embedding_general():
    xyz = torch.tensor([[0.1, -0.2, 0.35]])
    e = sine_position_embedding(xyz, 384)
    a = xyz * (2 * torch.pi)
    for c in range(3):
        assert torch.allclose(e[0, c * 128: (c + 1) * 128: 2], a[0, c].sin().expand(64))
        assert torch.allclose(e[0, c * 128 + 1: (c + 1) * 128: 2], a[0, c].cos().expand(64))
    e = sine_position_embedding(xyz, 128)  # 42 per coordinate, 2 zero channels
    assert e.shape == (1, 128) and torch.all(e[0, 126:] == 0)
    assert torch.allclose(e[0, 42:84:2], a[0, 1].sin().expand(21))


def test_pointgpt_tiny_matches_reference_checkpoint_keys():
    rows = [(k[len(REFERENCE_POINT_ENCODER_PREFIX):], s)
            for k, s in _read_tsv("reference_checkpoint_keys.tsv")
            if k.startswith(REFERENCE_POINT_ENCODER_PREFIX)]
    assert len(rows) == 153
    sd = {k: (torch.zeros(s, dtype=torch.int64) if k.endswith("num_batches_tracked")
              else torch.zeros(s))
          for k, s in rows}
    ours, unused = convert_reference_point_encoder_state_dict(sd)
    assert all(k.startswith("generator_blocks.") or k in (
        "cls_token", "cls_pos", "sos_pos", "norm.weight", "norm.bias", "blocks.sos",
        "blocks.increase_dim.0.weight", "blocks.increase_dim.0.bias") for k in unused)
    cfg = infer_point_encoder_config(sd)
    assert (cfg["width"], cfg["depth"], cfg["num_heads"]) == (384, 6, 6)
    m = pointgpt_tiny()
    m.load_state_dict(ours, strict=True)
    buffers = ("running_mean", "running_var", "num_batches_tracked")
    used_params = sum(v.numel() for k, v in ours.items() if not k.endswith(buffers))
    n_params = sum(p.numel() for p in m.parameters())
    print(f"\npointgpt_tiny params {n_params:,} (reference used fnet_3d params {used_params:,})")
    assert n_params == used_params
    with pytest.raises(KeyError, match="foo.bar"):
        convert_reference_point_encoder_state_dict({**sd, "foo.bar": torch.zeros(1)})
    with pytest.raises(KeyError):
        convert_reference_point_encoder_state_dict(
            {"encoder.fnet_3d.module.norm.weight": torch.ones(384)})


def test_point_encoder_cpu_forward():
    torch.manual_seed(0)  # random weights / inputs: the same on every run, in any order
    m = point_encoder_cpu().eval()
    with torch.no_grad():
        f, c = m(torch.rand(2, 4096, 3))
    assert f.shape == (2, 64, 128) and c.shape == (2, 64, 3)
    with pytest.raises(ValueError):
        m(torch.rand(1, 16, 3))  # fewer points than group_size


# (the FPS / kNN / chain-order timings: scripts/bench_micro.py)
