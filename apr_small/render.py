"""A tiny vectorised ray caster: textured rectangles, nearest hit, Lambertian shading.

The world is a list of ``P`` planar rectangles ("quads"). Quad ``p`` has a corner
``p0``, two edge vectors ``a`` (texture right) and ``b`` (texture down), a texture and a
tint. A point ``X`` of its plane has texture coordinates::

    s = (X - p0) . a / |a|^2,    r = (X - p0) . b / |b|^2,

and lies on the quad when both are in [0, 1]. For the camera ray ``X(lambda) = o +
lambda d`` with ``d = R_wc K^{-1} [u, v, 1]^T`` (camera-z component 1, so ``lambda`` *is*
the z-depth), the hit is at ``lambda = (p0 - o) . n / (d . n)`` (ray-plane intersection).
All ``d . w`` are linear in ``(u, v, 1)``, so one matrix product gives them for every
pixel, frame and quad at once; the nearest valid hit is a ``min`` over quads. No Python
loop over pixels or quads. Shading is Lambert's cosine law with one point (or
directional) light plus ambient light; there are no shadows or reflections.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .camera import pixel_centres

__all__ = ["Quads", "Light", "raycast", "shade", "render_quads", "RENDERER_VERSION"]

#: bump when the images a given scene and seed produce change (invalidates caches)
RENDERER_VERSION = "1"


@dataclass
class Quads:
    """``P`` textured rectangles: corners ``p0`` (P, 3), edges ``a``, ``b`` (P, 3), texture ids (P,),
    texture repeats (P, 2) along ``a`` and ``b``, tints (P, 3)."""

    p0: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    tex: torch.Tensor
    repeat: torch.Tensor
    tint: torch.Tensor

    def __len__(self) -> int:
        return self.p0.shape[0]


@dataclass
class Light:
    """One light plus ambient. ``position`` (3,) makes it a point light; else ``direction`` (3,)
    (pointing *from* the light) makes it a sun. ``intensity`` and ``ambient`` scale the
    diffuse and ambient terms, ``color`` (3,) tints both."""

    position: tuple | None = (0.0, 0.0, 3.0)
    direction: tuple | None = None
    intensity: float = 0.75
    ambient: float = 0.35
    color: tuple = (1.0, 1.0, 1.0)
    sky: tuple = ((0.55, 0.7, 0.95), (0.85, 0.9, 0.97))  # zenith, horizon colours when no hit
    extra: dict = field(default_factory=dict)


def raycast(T_wc: torch.Tensor, K: torch.Tensor, height: int, width: int, p0: torch.Tensor,
            a: torch.Tensor, b: torch.Tensor, near: float = 1e-3):
    """Nearest hit of every pixel ray with every quad.

    ``T_wc`` (N, 4, 4); ``K`` (3, 3); ``p0, a, b`` (P, 3) or per frame (N, P, 3).
    Returns ``depth`` (N, HW) (z-depth, ``inf`` where nothing is hit), ``idx`` (N, HW) the
    quad hit, ``s, r`` (N, HW) its texture coordinates, ``dn`` (N, HW) the ``d . n`` of the hit
    (its sign says which side of the quad was seen) and the ray directions ``d`` (N, HW, 3).
    """
    N = T_wc.shape[0]
    n = torch.linalg.cross(a, b, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True)
    a_ = a / (a * a).sum(-1, keepdim=True)
    b_ = b / (b * b).sum(-1, keepdim=True)
    M = T_wc[:, :3, :3] @ torch.linalg.inv(K)  # (N, 3, 3): [u, v, 1] -> world direction
    o = T_wc[:, :3, 3]  # (N, 3)
    Wv = torch.stack([n, a_, b_], dim=-2).expand(N, -1, 3, 3) if n.dim() == 2 else torch.stack([n, a_, b_], -2)
    # coefficients: d . w = [u, v, 1] M^T w  -> C (N, 3, P*3)
    C = (M.transpose(1, 2)[:, None] @ Wv.transpose(-1, -2))  # (N, P, 3, 3)
    P = C.shape[1]
    C = C.permute(0, 2, 1, 3).reshape(N, 3, P * 3)
    pix = torch.cat([pixel_centres(height, width), torch.ones(height, width, 1)], -1).reshape(-1, 3)
    G = (pix @ C).reshape(N, -1, P, 3)  # (N, HW, P, 3): d.n, d.a_, d.b_
    rel = p0 - o[:, None, :]  # (N, P, 3)
    num = (rel * n).sum(-1)  # (N, P)
    s0 = -(rel * a_).sum(-1)
    r0 = -(rel * b_).sum(-1)
    dn = G[..., 0]
    lam = num[:, None] / dn  # (N, HW, P) z-depth of each plane hit
    s = s0[:, None] + lam * G[..., 1]
    r = r0[:, None] + lam * G[..., 2]
    ok = (lam > near) & (s >= 0) & (s <= 1) & (r >= 0) & (r <= 1)
    lam = torch.where(ok, lam, torch.full_like(lam, float("inf")))
    depth, idx = lam.min(dim=-1)  # nearest hit
    take = idx[..., None]
    s = s.gather(-1, take)[..., 0]
    r = r.gather(-1, take)[..., 0]
    dn = dn.gather(-1, take)[..., 0]
    d = pix @ M.transpose(1, 2)  # (N, HW, 3)
    return depth, idx, s, r, dn, d


def _sample(atlas: torch.Tensor, tex: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear, wrapping lookup in ``atlas`` (T, S, S, 3) at texel coords ``x, y`` (M,) of textures ``tex``."""
    S = atlas.shape[1]
    flat = atlas.reshape(-1, 3)
    x = x * S - 0.5
    y = y * S - 0.5
    x0, y0 = x.floor(), y.floor()
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0 = x0.long() % S
    y0 = y0.long() % S
    x1, y1 = (x0 + 1) % S, (y0 + 1) % S
    base = tex * S * S
    c00 = flat[base + y0 * S + x0]
    c01 = flat[base + y0 * S + x1]
    c10 = flat[base + y1 * S + x0]
    c11 = flat[base + y1 * S + x1]
    return (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy


def shade(depth, idx, s, r, dn, d, o, quads: Quads, n, atlas, light: Light, light_scale=None):
    """Colour (N, HW, 3) of each hit: ``albedo * color * (ambient + intensity * max(0, dot(n, l)))``.

    ``n`` (P, 3) or (N, P, 3) unit normals, flipped towards the camera; ``l`` the unit vector
    to the light. Rays that hit nothing get the sky colour.
    """
    N, HW = depth.shape
    hit = torch.isfinite(depth)
    fi = idx.reshape(-1)
    tex = quads.tex[fi]
    rep = quads.repeat[fi]
    albedo = _sample(atlas, tex, s.reshape(-1) * rep[:, 0], r.reshape(-1) * rep[:, 1])
    albedo = (albedo * quads.tint[fi]).reshape(N, HW, 3)
    if n.dim() == 2:
        nh = n[idx]  # (N, HW, 3)
    else:
        nh = n.gather(1, idx[..., None].expand(-1, -1, 3))
    nh = nh * torch.where(dn > 0, -1.0, 1.0)[..., None]  # face the camera
    X = o[:, None, :] + torch.where(hit, depth, torch.zeros_like(depth))[..., None] * d
    if light.position is not None:
        lv = torch.tensor(light.position, dtype=X.dtype) - X
        lv = lv / lv.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    else:
        lv = -torch.tensor(light.direction, dtype=X.dtype)
        lv = (lv / lv.norm()).expand_as(X)
    lam = (nh * lv).sum(-1).clamp_min(0.0)
    scale = torch.ones(N) if light_scale is None else torch.as_tensor(light_scale, dtype=X.dtype)
    gain = light.ambient + light.intensity * lam * scale[:, None]
    col = albedo * gain[..., None] * torch.tensor(light.color, dtype=X.dtype)
    up = (d[..., 2] / d.norm(dim=-1)).clamp(0, 1)[..., None]
    zen, hor = torch.tensor(light.sky[0]), torch.tensor(light.sky[1])
    sky = hor + (zen - hor) * up
    return torch.where(hit[..., None], col, sky).clamp(0.0, 1.0)


def render_quads(quads: Quads, atlas: torch.Tensor, light: Light, T_wc: torch.Tensor, K: torch.Tensor,
                 height: int, width: int, offsets: torch.Tensor | None = None, light_scale=None,
                 max_elems: int = 3_000_000):
    """Render ``T_wc`` (N, 4, 4) views: ``rgb`` (N, 3, H, W) in [0, 1] and ``depth`` (N, 1, H, W).

    ``offsets`` (N, P, 3) moves the quads per frame (dynamic scenes). Frames are processed
    in chunks so that a chunk touches at most ``max_elems`` ray-quad pairs.
    """
    T_wc = torch.as_tensor(T_wc, dtype=torch.float32)
    if T_wc.dim() == 2:
        T_wc = T_wc[None]
    if T_wc.shape[-2:] != (4, 4):
        raise ValueError(f"T_wc must have shape (N, 4, 4), got {tuple(T_wc.shape)}")
    K = torch.as_tensor(K, dtype=torch.float32)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {tuple(K.shape)}")
    N, P = T_wc.shape[0], len(quads)
    chunk = max(1, max_elems // (height * width * P))
    n_all = torch.linalg.cross(quads.a, quads.b, dim=-1)
    n_all = n_all / n_all.norm(dim=-1, keepdim=True)
    rgbs, depths = [], []
    for i in range(0, N, chunk):
        T = T_wc[i:i + chunk]
        p0 = quads.p0 if offsets is None else quads.p0 + offsets[i:i + chunk]
        ls = None if light_scale is None else torch.as_tensor(light_scale)[i:i + chunk]
        depth, idx, s, r, dn, d = raycast(T, K, height, width, p0, quads.a, quads.b)
        rgb = shade(depth, idx, s, r, dn, d, T[:, :3, 3], quads, n_all, atlas, light, ls)
        rgbs.append(rgb.reshape(-1, height, width, 3).permute(0, 3, 1, 2))
        depths.append(torch.where(torch.isfinite(depth), depth, torch.zeros_like(depth)).reshape(-1, 1, height, width))
    return torch.cat(rgbs).contiguous(), torch.cat(depths).contiguous()
