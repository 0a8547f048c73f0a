"""Coordinate alignment and harmonic embedding (paper Sec. "Cross-Attention").

Image patch tokens and LiDAR group centres are placed in ONE normalised coordinate system of
the patch grid: a token at grid column c, row r sits at (2c/(W_p−1) − 1, 2r/(H_p−1) − 1); a centre
is transformed by the current ``T_cl``, projected with K, converted to the same patch units and
normalised the same way, then clamped to ±(1 + r_p) so that out-of-frame geometry is kept.
"""
from __future__ import annotations

import math

import torch
from torch import nn


class HarmonicEmbedding(nn.Module):
    """NeRF-style harmonic embedding of 2-D coordinates with the raw coordinate appended.

    Args:
        num_harmonics: n_h, the number of frequencies ω0·2^k·π, k = 0 … n_h − 1.
        omega0: base frequency; the paper sets ω0 = 1/(1 + r_p) so the longest period spans
            the clamped range.

    Output per (x, y): [sin(x·f), sin(y·f), cos(x·f), cos(y·f), x, y] → 2·(2·n_h + 1) values.
    The constants are buffers derived from the config, not parameters.
    """

    def __init__(self, num_harmonics: int = 6, omega0: float = 1.0 / 3.0) -> None:
        super().__init__()
        self.num_harmonics = num_harmonics
        self.omega0 = omega0
        freqs = (2.0 ** torch.arange(num_harmonics, dtype=torch.float32) * omega0) * math.pi
        self.register_buffer("frequencies", freqs, persistent=False)
        self.register_buffer("half_pi", torch.tensor(math.pi / 2, dtype=torch.float32),
                             persistent=False)

    @property
    def out_dim(self) -> int:
        return 2 * (2 * self.num_harmonics + 1)

    def forward(self, xy: torch.Tensor) -> torch.Tensor:
        """Embed xy (..., 2) → (..., 2·(2·n_h + 1))."""
        angles = (xy[..., None] * self.frequencies.to(xy.dtype)).flatten(-2)
        # cos(a) written as sin(a + π/2): one transcendental kernel, as the reference computes it.
        return torch.cat([angles.sin(), (angles + self.half_pi.to(xy.dtype)).sin(), xy], dim=-1)


def normalise_patch_coordinates(uv_patch: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """Patch-grid coordinates (column, row) → [−1, 1] with the (N − 1) convention."""
    h, w = grid_hw
    scale = uv_patch.new_tensor([2.0 / (w - 1), 2.0 / (h - 1)])
    return uv_patch * scale - 1.0


def patch_grid_coordinates(grid_hw: tuple[int, int], device=None,
                           dtype=torch.float32) -> torch.Tensor:
    """Normalised coordinates of every patch token, row-major: (H_p·W_p, 2).

    Token = row·W_p + col.
    """
    h, w = grid_hw
    rows, cols = torch.meshgrid(torch.arange(h, device=device, dtype=dtype),
                                torch.arange(w, device=device, dtype=dtype), indexing="ij")
    uv = torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1)
    return normalise_patch_coordinates(uv, grid_hw)


class CoordinateAlignment(nn.Module):
    """Project group centres into the normalised patch grid under the current extrinsic.

    Args:
        patch_size: image pixels per patch token.
        margin: r_p; the output is clamped to ±(1 + r_p).
        point_scale: metres per point-encoder unit (centres arrive in model units).
        min_depth: metres; centres with camera z below it are behind the camera.
        translation_scale_quirk / mirror_behind_camera / index_grid: the reference's behaviour
            (see ``CompatConfig``).
    """

    def __init__(self, patch_size: int, margin: float = 2.0, point_scale: float = 50.0,
                 min_depth: float = 0.1, translation_scale_quirk: bool = False,
                 mirror_behind_camera: bool = False, index_grid: bool = False) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.margin = margin
        self.point_scale = point_scale
        self.min_depth = min_depth
        self.translation_scale_quirk = translation_scale_quirk
        self.mirror_behind_camera = mirror_behind_camera
        self.index_grid = index_grid

    def project(self, centers: torch.Tensor, T_cl: torch.Tensor, K: torch.Tensor,
                grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        """Project the group centres into the model image.

        centers (B, G, 3) model units, T_cl (B, 4, 4) metres, K (B, 3, 3) of the model image.

        Returns ``xyz_cam`` (B, G, 3), ``uv_patch`` (B, G, 2) and ``uv`` (B, G, 2) normalised and
        clamped, and ``in_front`` (B, G) bool.

        Always computed in float32 with autocast off: under bf16 inference the projection of a
        50 m point would otherwise carry errors of a fraction of a metre.
        """
        with torch.autocast(device_type=centers.device.type, enabled=False):
            return self._project(centers.float(), T_cl.float(), K.float(), grid_hw, image_hw)

    def _project(self, centers: torch.Tensor, T_cl: torch.Tensor, K: torch.Tensor,
                 grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> dict[str, torch.Tensor]:
        R = T_cl[:, :3, :3]
        t = T_cl[:, :3, 3]
        xyz = centers if self.translation_scale_quirk else centers * self.point_scale
        xyz_cam = xyz @ R.transpose(1, 2) + t[:, None, :]
        h, w = grid_hw
        img_h, img_w = image_hw
        kx, ky = w / img_w, h / img_h  # python doubles, as the reference
        fx = K[:, 0, 0] * kx
        fy = K[:, 1, 1] * ky
        cx = K[:, 0, 2] * kx
        cy = K[:, 1, 2] * ky
        x, y, z = xyz_cam.unbind(-1)
        min_z = self.min_depth / (self.point_scale if self.translation_scale_quirk else 1.0)
        in_front = z > min_z
        if not self.mirror_behind_camera:
            # A centre behind the camera is pushed to the far side of its (x, y) direction: with
            # the depth floored at min_depth it projects far outside and is clamped to the margin.
            z = z.clamp_min(min_z)
        u = cx[:, None] + (fx[:, None] / z) * x
        v = cy[:, None] + (fy[:, None] / z) * y
        if not self.index_grid:
            # Token c covers pixels [p·c, p·(c+1)); its centre p·c + (p − 1)/2 is grid column c.
            offset = (self.patch_size - 1) / 2.0 / self.patch_size
            u = u - offset
            v = v - offset
        uv_patch = torch.stack([u, v], dim=-1)
        bound = 1.0 + self.margin
        uv = normalise_patch_coordinates(uv_patch, grid_hw).clamp(-bound, bound)
        return {"xyz_cam": xyz_cam, "uv_patch": uv_patch, "uv": uv, "in_front": in_front}
