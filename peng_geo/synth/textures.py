"""Procedural textures of the synthetic city and the mip-mapped atlas they are sampled from.

Every surface the renderer shows is a texture in one :class:`TextureAtlas`: each building wall (window grids, storefronts,
signs, weathering: unique per building, repetitive within it as real facades are), each vehicle side, the city-wide
ground raster (asphalt, lane markings, crosswalks, sidewalk slabs, shadows) and the sky. Sampling is trilinear over a
mip pyramid with the level chosen from each pixel's footprint, so far or oblique surfaces are low-pass filtered instead
of aliasing (nearest-texel lookups make half of the SIFT matches between neighbouring views wrong; see the GUIDE).

Texture coordinates are normalised: ``u`` in [0, 1] left to right as seen from outside, ``v`` in [0, 1] top to bottom.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from peng_geo.synth.layout import Building, CityLayout, Road, Vehicle
from peng_geo.graph.model import polyline_lengths


# ---------------------------------------------------------------------------------------------------- atlas
class TextureAtlas:
    """All textures with their mip pyramids, sampled trilinearly for arbitrary point sets.

    ``add`` returns a texture id. ``sample`` groups the points by (texture, level) and lets ``cv2.remap`` do the
    bilinear lookups of each group (C speed; ~20x a numpy gather), then blends the two levels. Pyramids are plain
    arrays shared read-only, so forked worker processes share them copy-on-write.
    """

    MAX_LEVELS = 12
    _ROW = 1024          # cv2.remap wants maps narrower than 32767 pixels: point sets are folded into rows

    def __init__(self) -> None:
        self.pyramids: list[list[np.ndarray]] = []
        self._density: list[float] = []
        self.density = np.zeros(0, np.float32)
        self.levels = np.zeros(0, np.int64)

    def add(self, image: np.ndarray, density_px_per_m: float = 1.0) -> int:
        """Add an RGB uint8 image (h, w, 3); builds its mip pyramid (area filter, halving until 1x1)."""
        img = np.ascontiguousarray(image[:, :, :3], dtype=np.uint8)
        pyr = [img]
        while len(pyr) < self.MAX_LEVELS and (pyr[-1].shape[0] > 1 or pyr[-1].shape[1] > 1):
            h, w = pyr[-1].shape[:2]
            pyr.append(cv2.resize(pyr[-1], (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
                       .reshape(max(1, h // 2), max(1, w // 2), 3))
        self.pyramids.append(pyr)
        self._density.append(float(density_px_per_m))
        return len(self.pyramids) - 1

    def freeze(self) -> "TextureAtlas":
        """Fix the per-texture arrays ``density`` (T,) texels per metre at level 0 and ``levels`` (T,)."""
        self.density = np.asarray(self._density, np.float32)
        self.levels = np.array([len(p) for p in self.pyramids], np.int64)
        return self

    @property
    def nbytes(self) -> int:
        return int(sum(p.nbytes for pyr in self.pyramids for p in pyr))

    def _lookup(self, img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Bilinear lookups of one image at normalised (u, v) (n,) -> (n, 3) uint8; edges clamp."""
        n = len(u)
        rows = -(-n // self._ROW)
        mx = np.empty(rows * self._ROW, np.float32)
        my = np.empty(rows * self._ROW, np.float32)
        mx[:n] = u * img.shape[1] - 0.5
        my[:n] = v * img.shape[0] - 0.5
        mx[n:] = 0
        my[n:] = 0
        out = cv2.remap(img, mx.reshape(rows, self._ROW), my.reshape(rows, self._ROW), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 3)[:n]

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, footprint_texels: np.ndarray) -> np.ndarray:
        """Trilinear samples (P, 3) float32 in [0, 1] of textures ``tex`` (P,) at (u, v) (P,), each filtered over
        ``footprint_texels`` (P,) level-0 texels (the pixel's extent on the surface times the texture density)."""
        P = len(tex)
        out = np.empty((P, 3), np.float32)
        if P == 0:
            return out
        lam = np.log2(np.maximum(footprint_texels, 1e-6)).astype(np.float32)
        lam = np.clip(lam, 0.0, (self.levels[tex] - 1).astype(np.float32))
        l0 = lam.astype(np.int64)
        frac = lam - l0
        key = tex.astype(np.int64) * 16 + l0
        order = np.argsort(key, kind="stable")
        ks = key[order]
        cuts = np.flatnonzero(ks[1:] != ks[:-1]) + 1
        starts = np.concatenate([[0], cuts])
        ends = np.concatenate([cuts, [P]])
        us, vs, fs = u[order].astype(np.float32), v[order].astype(np.float32), frac[order][:, None]
        srt = np.empty((P, 3), np.float32)
        for s0, s1 in zip(starts.tolist(), ends.tolist()):
            t, lv = divmod(int(ks[s0]), 16)
            pyr = self.pyramids[t]
            c0 = self._lookup(pyr[lv], us[s0:s1], vs[s0:s1]).astype(np.float32)
            if lv + 1 < len(pyr):
                c1 = self._lookup(pyr[lv + 1], us[s0:s1], vs[s0:s1]).astype(np.float32)
                c0 += (c1 - c0) * fs[s0:s1]
            srt[s0:s1] = c0
        out[order] = srt
        out *= 1.0 / 255.0
        return out


# ---------------------------------------------------------------------------------------------------- helpers
def _smooth_noise(rng: np.random.Generator, h: int, w: int, cell_px: float) -> np.ndarray:
    """Band-limited noise (h, w) float32, unit-ish std, features ~``cell_px`` texels across (bicubic upsampling)."""
    gh, gw = max(2, int(np.ceil(h / cell_px)) + 2), max(2, int(np.ceil(w / cell_px)) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(g, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return big[:h, :w] if big.shape[0] >= h and big.shape[1] >= w else cv2.resize(g, (w, h),
                                                                                   interpolation=cv2.INTER_CUBIC)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


# Facade families: base wall colours (RGB in [0, 1]) and trim colours.
_WALLS = {
    "brick": ([0.55, 0.27, 0.2], [0.62, 0.33, 0.24], [0.47, 0.24, 0.19], [0.66, 0.42, 0.3], [0.4, 0.22, 0.18]),
    "stone": ([0.78, 0.72, 0.6], [0.7, 0.66, 0.58], [0.83, 0.79, 0.7], [0.62, 0.6, 0.56], [0.74, 0.65, 0.5]),
    "stucco": ([0.88, 0.84, 0.74], [0.8, 0.7, 0.55], [0.72, 0.78, 0.74], [0.86, 0.74, 0.7], [0.9, 0.88, 0.82]),
    "glass": ([0.25, 0.36, 0.42], [0.2, 0.3, 0.3], [0.35, 0.4, 0.45], [0.3, 0.38, 0.34], [0.42, 0.45, 0.5]),
    "concrete": ([0.6, 0.6, 0.58], [0.5, 0.5, 0.5], [0.68, 0.66, 0.62], [0.45, 0.46, 0.47], [0.56, 0.55, 0.52]),
}
_FAMILIES = ("brick", "stone", "stucco", "glass", "concrete", "brick")
_SIGN = np.array([[0.75, 0.1, 0.1], [0.1, 0.25, 0.6], [0.1, 0.45, 0.2], [0.95, 0.75, 0.1], [0.1, 0.1, 0.1],
                  [0.9, 0.9, 0.88], [0.55, 0.1, 0.45], [0.95, 0.45, 0.1], [0.05, 0.45, 0.55]])


@dataclass(frozen=True)
class FacadeStyle:
    """Per-building parameters shared by all its walls (so the walls of one building match)."""

    family: str
    wall: np.ndarray           # (3,)
    trim: np.ndarray           # (3,) window frames, sills, cornice
    ground_floor_m: float
    floor_m: float
    bay_m: float
    window_w: float            # fraction of the bay
    window_h: float            # fraction of the floor
    sill_m: float
    cornice_m: float
    shops: bool
    blind_rate: float


def facade_style(b: Building, rng: np.random.Generator) -> FacadeStyle:
    family = _FAMILIES[b.style % len(_FAMILIES)]
    if family == "glass" and b.height_m < 20.0:
        family = "concrete"
    palette = _WALLS[family]
    wall = np.array(palette[rng.integers(len(palette))]) * rng.uniform(0.85, 1.12, 3) ** 0.5
    trim = np.array([0.9, 0.9, 0.86]) if rng.random() < 0.6 else np.array([0.22, 0.22, 0.22])
    if family == "stone":
        trim = np.clip(wall * 1.12, 0, 1)
    glassy = family == "glass"
    return FacadeStyle(
        family=family, wall=np.clip(wall, 0, 1).astype(np.float32), trim=trim.astype(np.float32),
        ground_floor_m=float(rng.uniform(3.8, 5.2)), floor_m=float(rng.uniform(3.6, 4.2) if glassy
                                                                    else rng.uniform(2.9, 3.6)),
        bay_m=float(rng.uniform(1.4, 1.8) if glassy else rng.uniform(2.2, 4.2)),
        window_w=float(0.92 if glassy else rng.uniform(0.38, 0.62)),
        window_h=float(0.72 if glassy else rng.uniform(0.45, 0.62)), sill_m=float(rng.uniform(0.75, 1.0)),
        cornice_m=float(rng.uniform(0.4, 1.3) if not glassy else 0.3), shops=bool(rng.random() < 0.8),
        blind_rate=float(rng.uniform(0.2, 0.7)))


def facade_texture(style: FacadeStyle, width_m: float, height_m: float, density: float, front: bool,
                   rng: np.random.Generator) -> np.ndarray:
    """One wall's texture (h, w, 3) uint8, ``density`` texels per metre, row 0 at the top of the wall.

    Window grid from the style; per-window random glass brightness, blinds and reflections make every window
    different; a front wall gets storefronts with signs, side walls are often blank party walls (sometimes with a
    painted sign), as in Manhattan.
    """
    w = max(2, int(np.ceil(width_m * density)))
    h = max(2, int(np.ceil(height_m * density)))
    xs = ((np.arange(w) + 0.5) / density).astype(np.float32)           # metres from the left edge
    zs = (height_m - (np.arange(h) + 0.5) / density).astype(np.float32)  # metres above the ground
    # Wall material: colour, blotchy weathering, fine grain, horizontal courses for brick.
    img = np.empty((h, w, 3), np.float32)
    img[:] = style.wall
    shade = 1.0 + 0.07 * _smooth_noise(rng, h, w, 4.0 * density) + 0.035 * rng.standard_normal((h, w)).astype(
        np.float32)
    if style.family == "brick":
        course = rng.uniform(-1, 1, int(height_m / 0.3) + 2).astype(np.float32)
        shade += 0.04 * course[(zs / 0.3).astype(int)][:, None]
    # Stains and patches (~1 m): unique per wall, what lets a matcher tell two similar facades apart.
    stain = _smooth_noise(rng, h, w, 1.0 * density)
    shade -= 0.12 * np.clip(stain - 0.9, 0, 1.2)
    # Grime: darker near the ground and below the cornice.
    shade *= (1.0 - 0.12 * np.exp(-zs / 1.2))[:, None]
    img *= shade[..., None]

    side_blank = (not front) and style.family != "glass" and rng.random() < 0.55
    if side_blank:
        if rng.random() < 0.35 and height_m > 9:
            _painted_sign(img, xs, zs, width_m, height_m, rng)
    else:
        _window_grid(img, xs, zs, width_m, height_m, style, front, rng)
    if front and style.shops and style.family != "glass":
        _storefronts(img, xs, zs, width_m, style, rng)
    elif front:
        _lobby(img, xs, zs, width_m, style, rng)
    # Cornice / parapet cap.
    top = zs > height_m - style.cornice_m
    img[top] = style.trim * 0.9 * (1.0 + 0.05 * rng.standard_normal((int(top.sum()), 1, 1))).astype(np.float32)
    if style.family != "glass":
        dentil = ((xs / 0.35).astype(int) % 2 == 0)[None, :] & (zs > height_m - style.cornice_m - 0.25)[:, None] \
            & ~top[:, None]
        img[dentil] *= 0.8
    return _to_uint8(img)


def _window_grid(img, xs, zs, width_m, height_m, style: FacadeStyle, front: bool, rng) -> None:
    """Paint floors x bays of windows with frames, sills and per-window glass/blind states."""
    g, fh = style.ground_floor_m, style.floor_m
    n_floors = int((height_m - g - style.cornice_m) // fh)
    margin = 0.6 if style.family != "glass" else 0.0
    n_bays = max(1, int(round((width_m - 2 * margin) / style.bay_m)))
    if n_floors < 1 or width_m < 2.0:
        return
    bay = (width_m - 2 * margin) / n_bays
    fz = (zs - g) / fh
    kf = np.floor(fz).astype(int)
    frac_z = fz - kf
    bx = (xs - margin) / bay
    kb = np.floor(bx).astype(int)
    frac_x = bx - kb
    in_floor = (kf >= 0) & (kf < n_floors)
    in_bay = (kb >= 0) & (kb < n_bays)
    z0 = style.sill_m / fh if style.family != "glass" else 0.12
    z1 = z0 + style.window_h
    hw = style.window_w / 2.0
    frame = 0.09 / bay, 0.09 / fh
    win_x = np.abs(frac_x - 0.5) < hw
    win_z = (frac_z > z0) & (frac_z < z1)
    frm_x = np.abs(frac_x - 0.5) < hw + frame[0]
    frm_z = (frac_z > z0 - frame[1]) & (frac_z < z1 + frame[1])
    rows, cols = in_floor & frm_z, in_bay & frm_x
    frame_mask = rows[:, None] & cols[None, :]
    glass_mask = (in_floor & win_z)[:, None] & (in_bay & win_x)[None, :]
    if style.family == "glass":
        img[frame_mask & ~glass_mask] = np.array([0.55, 0.57, 0.6], np.float32)   # mullions and spandrels
    else:
        img[frame_mask & ~glass_mask] = style.trim
        sill = ((frac_z > z0 - frame[1] - 0.12 / fh) & (frac_z <= z0 - frame[1]) & in_floor)[:, None] \
            & (in_bay & (np.abs(frac_x - 0.5) < hw + 2 * frame[0]))[None, :]
        img[sill] = style.trim * 0.92
    # Per-window state: glass brightness, blind fraction, reflection tint.
    nf, nb = n_floors, n_bays
    bright = rng.uniform(0.05, 0.3, (nf, nb)).astype(np.float32)
    blind = np.where(rng.random((nf, nb)) < style.blind_rate, rng.uniform(0.15, 0.9, (nf, nb)), 0.0)
    curtains = np.array([[0.85, 0.82, 0.74], [0.92, 0.92, 0.9], [0.45, 0.55, 0.7], [0.65, 0.3, 0.28],
                         [0.4, 0.55, 0.38], [0.55, 0.42, 0.3], [0.8, 0.7, 0.45]])
    blind_col = curtains[rng.integers(len(curtains), size=(nf, nb))] * rng.uniform(0.75, 1.05, (nf, nb, 1))
    tint = np.array([0.85, 0.95, 1.1], np.float32) if style.family != "glass" else style.wall / style.wall.mean()
    r_idx, c_idx = np.nonzero(glass_mask)
    f_i, b_i = kf[r_idx], kb[c_idx]
    local_z = (frac_z[r_idx] - z0) / (z1 - z0)                 # 0 at sill, 1 at top
    local_x = (frac_x[c_idx] - 0.5 + hw) / (2 * hw)
    glass = bright[f_i, b_i][:, None] * tint * (0.7 + 0.6 * local_z[:, None])
    if style.family == "glass":
        # Curtain wall: a large smooth reflection pattern across the whole facade (reflected sky and buildings).
        density = 1.0 / float(xs[1] - xs[0]) if len(xs) > 1 else 10.0
        refl = _smooth_noise(rng, img.shape[0], img.shape[1], 9.0 * density)
        glass = glass * 1.1 + 0.1 * np.clip(refl[r_idx, c_idx], -1.5, 1.5)[:, None] * tint + 0.1
    else:
        # Sash bar across the middle of double-hung windows.
        bar = np.abs(local_z - 0.5) < 0.035
        glass[bar] = style.trim * 0.9
        covered = (1.0 - local_z) < blind[f_i, b_i]
        glass[covered] = blind_col[f_i, b_i][covered] * (0.92 + 0.08 * np.cos(local_z[covered] * 60.0))[:, None]
        if style.family in ("stone", "brick") and rng.random() < 0.5:
            mullion = np.abs(local_x - 0.5) < 0.04
            glass[mullion] = style.trim * 0.9
    img[r_idx, c_idx] = glass
    if style.family != "glass":
        _window_extras(img, xs, zs, g, fh, margin, bay, n_floors, n_bays, z0, hw, style, rng)


def _window_extras(img, xs, zs, g, fh, margin, bay, n_floors, n_bays, z0, hw, style: FacadeStyle, rng) -> None:
    """What makes real windows differ: air-conditioning units, plants on the sill, a replaced frame."""
    for f in range(n_floors):
        for k in range(n_bays):
            r = rng.random()
            if r > 0.2:
                continue
            cx = margin + (k + 0.5) * bay
            zb = g + (f + z0) * fh                      # sill height of this window
            half = hw * bay
            if r < 0.1:       # an AC unit in the lower sash
                cols = np.abs(xs - cx - rng.uniform(-0.2, 0.2) * half) < 0.32
                rows = (zs > zb) & (zs < zb + 0.42)
                img[np.ix_(rows, cols)] = np.array([0.8, 0.8, 0.78]) * rng.uniform(0.8, 1.0)
                grille = rows & ((np.round((zs - zb) / 0.1) % 2) == 0)
                img[np.ix_(grille, cols)] *= 0.75
            elif r < 0.16:    # plants in a window box
                cols = np.abs(xs - cx) < half + 0.05
                rows = (zs > zb - 0.1) & (zs < zb + 0.3)
                sub = img[np.ix_(rows, cols)]
                blob = rng.random(sub.shape[:2]) < 0.7
                sub[blob] = np.array([0.2, 0.4, 0.15]) * rng.uniform(0.6, 1.3, (int(blob.sum()), 1))
                img[np.ix_(rows, cols)] = sub
            else:             # a replaced window frame in another colour
                cols = (np.abs(xs - cx) < half + 0.09) & (np.abs(xs - cx) > half - 0.02)
                rows = (zs > zb - 0.09) & (zs < zb + style.window_h * fh + 0.09)
                img[np.ix_(rows, cols)] = rng.choice([0.15, 0.55, 0.95]) * np.array([1.0, 0.98, 0.95])


def _glyph_sign(img, xs, zs, x0, x1, z0, z1, colour, ink, rng) -> None:
    """A shop sign: a coloured board with pseudo-lettering (random 3x5 glyphs), unique per shop."""
    cols = (xs >= x0) & (xs < x1)
    rows = (zs >= z0) & (zs < z1)
    if not cols.any() or not rows.any():
        return
    img[np.ix_(rows, cols)] = colour
    height = (z1 - z0) * 0.6
    char_w = height * 0.7
    n_chars = int(min(14, max(2, (x1 - x0 - 0.6) / (char_w * 1.2))) * rng.uniform(0.5, 1.0))
    start = x0 + (x1 - x0 - n_chars * char_w * 1.2) / 2.0
    glyphs = rng.random((n_chars, 5, 3)) < 0.55
    r = np.flatnonzero(rows)
    c = np.flatnonzero(cols)
    lz = (zs[r] - (z0 + (z1 - z0 - height) / 2)) / height       # 0..1 inside the text line
    lx = (xs[c] - start) / (char_w * 1.2)
    ci = np.floor(lx).astype(int)
    gx = ((lx - ci) * 1.2 * 3).astype(int)                       # 0..2 inside the glyph, 3 = spacing
    gz = np.clip((4.999 - lz * 5).astype(int), 0, 4)
    ok_c = (ci >= 0) & (ci < n_chars) & (gx < 3)
    ok_r = (lz >= 0) & (lz < 1)
    if not ok_c.any() or not ok_r.any():
        return
    rr, cc = np.meshgrid(np.flatnonzero(ok_r), np.flatnonzero(ok_c), indexing="ij")
    on = glyphs[ci[cc], gz[rr], gx[cc]]
    img[r[rr[on]], c[cc[on]]] = ink


def _storefronts(img, xs, zs, width_m, style: FacadeStyle, rng) -> None:
    """Ground-floor shops: pillars, display windows with interior clutter, a door, a sign board, sometimes an
    awning."""
    g = style.ground_floor_m
    x = 0.0
    while x < width_m - 1.0:
        shop_w = min(float(rng.uniform(4.0, 10.0)), width_m - x)
        x0, x1 = x + 0.35, x + shop_w - 0.35
        sign = _SIGN[rng.integers(len(_SIGN))] * rng.uniform(0.8, 1.05)
        ink = np.array([0.95, 0.95, 0.92]) if sign.mean() < 0.5 else np.array([0.08, 0.08, 0.1])
        _glyph_sign(img, xs, zs, x0, x1, g - 1.15, g - 0.3, sign, ink, rng)
        cols = (xs >= x0) & (xs < x1)
        rows = (zs >= 0.45) & (zs < g - 1.35)
        if cols.any() and rows.any():
            sub = img[np.ix_(rows, cols)]
            hh, ww = sub.shape[:2]
            dens = 1.0 / float(xs[1] - xs[0])
            interior = 0.1 + 0.04 * np.clip(_smooth_noise(rng, hh, ww, 1.5 * dens), -2, 2)
            sub[:] = interior[..., None] * np.array([0.9, 0.95, 1.05])
            for _ in range(int(rng.integers(1, 4))):       # posters and displays behind the glass
                pw, ph = int(rng.uniform(0.4, 1.0) * dens), int(rng.uniform(0.4, 1.0) * dens)
                if ww > pw + 1 and hh > ph + 1:
                    px, py = int(rng.integers(0, ww - pw)), int(rng.integers(0, hh - ph))
                    sub[py:py + ph, px:px + pw] = _SIGN[rng.integers(len(_SIGN))] * rng.uniform(0.4, 0.8)
            sub[: max(1, hh // 8)] += 0.08                          # reflection band at the top of the glass
            img[np.ix_(rows, cols)] = sub
        door_x = float(rng.uniform(x0, max(x0, x1 - 1.2)))
        door = (xs >= door_x) & (xs < door_x + 1.1)
        img[np.ix_(zs < 2.3, door)] = np.array([0.22, 0.16, 0.12]) * rng.uniform(0.6, 1.4)
        if rng.random() < 0.35:
            aw = (zs >= g - 1.75) & (zs < g - 1.15)
            stripe = ((xs / 0.5).astype(int) % 2 == 0)
            colour = _SIGN[rng.integers(len(_SIGN))]
            img[np.ix_(aw, cols & stripe)] = colour
            img[np.ix_(aw, cols & ~stripe)] = colour * 0.5 + 0.45
        x += shop_w


def _lobby(img, xs, zs, width_m, style: FacadeStyle, rng) -> None:
    """A glass lobby or a residential entrance for fronts without shops."""
    g = style.ground_floor_m
    rows = zs < g - 0.4
    cols = (xs > 0.5) & (xs < width_m - 0.5)
    img[np.ix_(rows, cols)] = img[np.ix_(rows, cols)] * 0.35 + 0.06
    pier = ((xs / 2.5).astype(int) % 2 == 0) & ((xs % 2.5) < 0.3)
    img[np.ix_(rows, pier)] = style.trim * 0.8
    mid = width_m / 2.0
    _glyph_sign(img, xs, zs, mid - 2.0, mid + 2.0, g - 0.4, g + 0.3, style.trim * 0.7, np.array([0.1, 0.1, 0.1]),
                rng)


def _painted_sign(img, xs, zs, width_m, height_m, rng) -> None:
    """A faded painted advertisement on a blank party wall."""
    w = min(width_m * 0.8, rng.uniform(5.0, 12.0))
    x0 = rng.uniform(0.0, max(0.0, width_m - w))
    z0 = rng.uniform(height_m * 0.45, height_m * 0.75)
    colour = _SIGN[rng.integers(len(_SIGN))] * 0.7 + 0.2
    _glyph_sign(img, xs, zs, x0, x0 + w, z0, z0 + min(4.0, w / 3), colour, np.array([0.92, 0.9, 0.85]), rng)


# ---------------------------------------------------------------------------------------------------- vehicles
def vehicle_texture(v: Vehicle, length_m: float, density: float, rng: np.random.Generator) -> np.ndarray:
    """A vehicle wall (side or end) (h, w, 3): body colour, glass band, wheels, lights."""
    h_m = v.height_m
    w, h = max(2, int(np.ceil(length_m * density))), max(2, int(np.ceil(h_m * density)))
    xs = (np.arange(w) + 0.5) / density
    zs = h_m - (np.arange(h) + 0.5) / density
    img = np.empty((h, w, 3), np.float32)
    body = np.asarray(v.colour, np.float32)
    img[:] = body * (0.9 + 0.2 * (zs / h_m))[:, None, None]
    van = h_m > 1.9
    glass_rows = (zs > h_m * (0.62 if not van else 0.55)) & (zs < h_m * 0.93)
    if length_m > 3:   # side: the cabin sits between bonnet and boot (vans: almost the whole length)
        glass_cols = (xs > length_m * (0.27 if not van else 0.08)) & (xs < length_m * (0.78 if not van else 0.7))
    else:
        glass_cols = (xs > 0.15) & (xs < length_m - 0.15)
    img[np.ix_(glass_rows, glass_cols)] = np.array([0.1, 0.12, 0.15]) + 0.15 * (zs[glass_rows] / h_m)[:, None, None]
    if length_m > 3:  # side: wheels and a pillar between doors
        for cx in (0.85, length_m - 0.85):
            r = np.hypot(xs[None, :] - cx, zs[:, None] - 0.33)
            img[r < 0.33] = 0.06
            img[r < 0.17] = 0.45
        img[np.ix_(glass_rows, np.abs(xs - length_m * 0.52) < 0.08)] = body * 0.7
    else:             # end: lights and plate
        lights = (zs > h_m * 0.45) & (zs < h_m * 0.55)
        light_col = np.array([0.8, 0.1, 0.08]) if rng.random() < 0.5 else np.array([0.95, 0.95, 0.85])
        img[np.ix_(lights, (xs < 0.35) | (xs > length_m - 0.35))] = light_col
        plate = (zs > h_m * 0.28) & (zs < h_m * 0.38)
        img[np.ix_(plate, np.abs(xs - length_m / 2) < 0.25)] = np.array([0.9, 0.85, 0.4])
    img[zs < 0.12] = 0.05
    img *= (1.0 + 0.03 * rng.standard_normal((h, w, 1))).astype(np.float32)
    return _to_uint8(img)


# ---------------------------------------------------------------------------------------------------- sky
def sky_texture(rng: np.random.Generator, sun_azimuth_deg: float, sun_elevation_deg: float, cloudiness: float,
                width: int = 2048, height: int = 384) -> np.ndarray:
    """Upper hemisphere, world-fixed (column 0 faces north, columns clockwise; row 0 the zenith, last row the
    horizon): a blue gradient, a sun glow and soft clouds."""
    az = (np.arange(width) + 0.5) / width * 2 * np.pi
    el = (1.0 - (np.arange(height) + 0.5) / height) * np.pi / 2
    t = np.sin(el)[:, None, None]
    zenith, horizon = np.array([0.3, 0.5, 0.85]), np.array([0.78, 0.84, 0.92])
    img = horizon + (zenith - horizon) * t ** 0.6
    sa, se = np.radians(sun_azimuth_deg), np.radians(sun_elevation_deg)
    cosang = np.sin(el)[:, None] * np.sin(se) + np.cos(el)[:, None] * np.cos(se) * np.cos(az[None, :] - sa)
    img = img + 0.25 * np.clip(cosang, 0, 1)[..., None] ** 8
    # Clouds: noise drawn ``blend`` columns wider than the sky, its overhang cross-faded into the first columns so
    # that the last column continues into the first (north, where azimuth wraps) without a seam.
    blend = 128
    wide = sum(_smooth_noise(rng, height, width + blend, cell) * a for cell, a in ((96, 1.0), (40, 0.5), (16, 0.25)))
    ramp = np.linspace(0, 1, blend, dtype=np.float32)
    n = wide[:, :width].copy()
    n[:, :blend] = wide[:, :blend] * ramp + wide[:, width:] * (1 - ramp)
    cover = np.clip((n - (1.2 - 2.0 * cloudiness)) * 0.8, 0, 1) * (0.3 + 0.7 * t[..., 0])
    img = img * (1 - cover[..., None]) + np.array([0.93, 0.93, 0.95]) * cover[..., None] * (0.85 + 0.1 * n[..., None])
    return _to_uint8(img)


# ---------------------------------------------------------------------------------------------------- ground
@dataclass(frozen=True)
class GroundRaster:
    """The city-wide ground texture: ``image`` (h, w, 3) uint8 covering ``rect`` = (xmin, ymin, xmax, ymax) metres
    at ``density`` texels per metre, north up (row 0 at ymax)."""

    image: np.ndarray
    rect: tuple[float, float, float, float]
    density: float


class _Canvas:
    """Metres -> raster pixels for cv2 drawing with sub-pixel precision (``shift`` bits)."""

    SHIFT = 3

    def __init__(self, rect: tuple[float, float, float, float], density: float) -> None:
        self.rect, self.density = rect, density
        self.w = int(np.ceil((rect[2] - rect[0]) * density))
        self.h = int(np.ceil((rect[3] - rect[1]) * density))

    def px(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) metres -> (N, 2) int32 fixed-point pixel coordinates (OpenCV centre convention)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        col = (xy[:, 0] - self.rect[0]) * self.density - 0.5
        row = (self.rect[3] - xy[:, 1]) * self.density - 0.5
        return np.round(np.stack([col, row], 1) * (1 << self.SHIFT)).astype(np.int32)

    def poly(self, img: np.ndarray, pts: np.ndarray, colour) -> None:
        cv2.fillPoly(img, [self.px(pts)], colour, cv2.LINE_AA, self.SHIFT)

    def fill_convex(self, img: np.ndarray, pts: np.ndarray, colour) -> None:
        """Fill a convex polygon (N, 2) metres with exact geometry and analytic anti-aliasing: each pixel's coverage
        is 0.5 + its signed distance (pixels) to the nearest edge, clipped to [0, 1] (exact along straight edges).
        cv2.fillPoly rounds boundaries outwards by up to a pixel, which would make roofs too big."""
        xy = np.asarray(pts, float).reshape(-1, 2)
        p = np.stack([(xy[:, 0] - self.rect[0]) * self.density - 0.5, (self.rect[3] - xy[:, 1]) * self.density - 0.5],
                     1)
        c0, r0 = np.floor(p.min(axis=0)).astype(int) - 1
        c1, r1 = np.ceil(p.max(axis=0)).astype(int) + 2
        c0, r0 = max(c0, 0), max(r0, 0)
        c1, r1 = min(c1, img.shape[1]), min(r1, img.shape[0])
        if c1 <= c0 or r1 <= r0:
            return
        gc, gr = np.meshgrid(np.arange(c0, c1, dtype=float), np.arange(r0, r1, dtype=float))
        e = np.roll(p, -1, axis=0) - p
        area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
        sign = 1.0 if area > 0 else -1.0
        dist = np.full(gc.shape, np.inf)
        for (ax, ay), (ex, ey) in zip(p, e):
            n = np.hypot(ex, ey)
            if n < 1e-12:
                continue
            dist = np.minimum(dist, sign * (ex * (gr - ay) - ey * (gc - ax)) / n)
        cov = np.clip(dist + 0.5, 0.0, 1.0).astype(np.float32)
        if img.ndim == 3:
            cov = cov[..., None]
        patch = img[r0:r1, c0:c1].astype(np.float32)
        img[r0:r1, c0:c1] = np.clip(patch * (1 - cov) + np.asarray(colour, np.float32) * cov + 0.5, 0, 255).astype(
            img.dtype)

    def line(self, img, p, q, colour, width_m: float) -> None:
        """A straight stripe from p to q, ``width_m`` wide with square ends (drawn as a polygon)."""
        p, q = np.asarray(p, float), np.asarray(q, float)
        d = q - p
        n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9) * width_m / 2
        self.poly(img, np.stack([p - n, q - n, q + n, p + n]), colour)


def _offset(shape: np.ndarray, dist: float) -> np.ndarray:
    """A polyline (M, 2) offset ``dist`` metres to its left (miter-free: per-vertex averaged normals)."""
    d = np.diff(shape, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    n = np.stack([-d[:, 1], d[:, 0]], 1)
    nv = np.concatenate([n[:1], n[:-1] + n[1:], n[-1:]])
    nv /= np.maximum(np.linalg.norm(nv, axis=1, keepdims=True), 1e-9)
    return shape + nv * dist


def _sub_polyline(shape: np.ndarray, s0: float, s1: float) -> np.ndarray | None:
    """The part of a polyline between arc lengths s0 and s1 (None when empty)."""
    cum = polyline_lengths(shape)
    if s1 - s0 < 0.2:
        return None
    inner = (cum > s0) & (cum < s1)
    pts = [np.array([np.interp(s0, cum, shape[:, 0]), np.interp(s0, cum, shape[:, 1])])]
    pts += list(shape[inner])
    pts.append(np.array([np.interp(s1, cum, shape[:, 0]), np.interp(s1, cum, shape[:, 1])]))
    return np.array(pts)


def ground_raster(layout: CityLayout, density: float, sun_azimuth_deg: float, sun_elevation_deg: float,
                  margin_m: float = 60.0) -> GroundRaster:
    """Draw the ground: pavement everywhere, sidewalk slab joints and kerbs, asphalt carriageways with patches,
    manholes and cracks, lane markings, stop lines and zebra crosswalks at junctions, parked-car-free building
    shadows; then multiplicative grain and weathering noise."""
    rng = np.random.default_rng(np.random.SeedSequence([layout.seed, 2]))
    xmin, ymin, xmax, ymax = layout.bounds
    rect = (xmin - margin_m, ymin - margin_m, xmax + margin_m, ymax + margin_m)
    cv = _Canvas(rect, density)
    img = np.empty((cv.h, cv.w, 3), np.uint8)
    img[:] = (150, 147, 140)                                              # pavement concrete
    graph = layout.graph
    half_cross = np.zeros(graph.num_nodes)
    for r in layout.roads:
        e = graph.edges[r.edge]
        for end in (e.u, e.v):
            half_cross[end] = max(half_cross[end], r.width_m / 2)
    # Sidewalk slab joints perpendicular to each road, and kerb stones.
    for r in layout.roads:
        _sidewalk(img, cv, r)
    for r in layout.roads:
        pts = cv.px(r.shape_xy).reshape(-1, 1, 2)
        thick = max(1, int(round((r.width_m + 0.5) * density)))
        cv2.polylines(img, [pts], False, (178, 176, 170), thick, cv2.LINE_AA, cv.SHIFT)   # kerb
    for r in layout.roads:
        pts = cv.px(r.shape_xy).reshape(-1, 1, 2)
        tone = int(rng.integers(62, 84))
        cv2.polylines(img, [pts], False, (tone, tone, tone + 2), max(1, int(round(r.width_m * density))),
                      cv2.LINE_AA, cv.SHIFT)
    for r in layout.roads:
        e = graph.edges[r.edge]
        _asphalt_details(img, cv, r, rng)
        _markings(img, cv, r, half_cross[e.u], half_cross[e.v])
    _shadows_and_grain(img, cv, layout, sun_azimuth_deg, sun_elevation_deg, rng, density)
    return GroundRaster(image=img, rect=rect, density=float(density))


def _sidewalk(img, cv: _Canvas, r: Road) -> None:
    cum = polyline_lengths(r.shape_xy)
    s = np.arange(0.75, cum[-1], 1.5)
    if len(s) == 0:
        return
    p = np.stack([np.interp(s, cum, r.shape_xy[:, 0]), np.interp(s, cum, r.shape_xy[:, 1])], 1)
    k = np.clip(np.searchsorted(cum, s) - 1, 0, len(cum) - 2)
    d = r.shape_xy[k + 1] - r.shape_xy[k]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    n = np.stack([-d[:, 1], d[:, 0]], 1)
    for side in (1, -1):
        a = p + n * side * (r.width_m / 2)
        b = p + n * side * r.setback_m
        for pa, pb in zip(cv.px(a), cv.px(b)):
            cv2.line(img, tuple(pa), tuple(pb), (128, 126, 120), 1, cv2.LINE_AA, cv.SHIFT)


def _asphalt_details(img, cv: _Canvas, r: Road, rng) -> None:
    """Repair patches, manholes and cracks: the unique, sparse features real road surfaces have."""
    cum = polyline_lengths(r.shape_xy)
    length = cum[-1]
    for _ in range(int(rng.poisson(length / 25.0))):
        s = rng.uniform(0, length)
        c = np.array([np.interp(s, cum, r.shape_xy[:, 0]), np.interp(s, cum, r.shape_xy[:, 1])])
        k = int(np.clip(np.searchsorted(cum, s) - 1, 0, len(cum) - 2))
        d = r.shape_xy[k + 1] - r.shape_xy[k]
        d = d / max(np.linalg.norm(d), 1e-9)
        n = np.array([-d[1], d[0]])
        c = c + n * rng.uniform(-r.width_m / 2 + 1, r.width_m / 2 - 1)
        kind = rng.random()
        if kind < 0.4:
            a, b = rng.uniform(0.8, 3.5), rng.uniform(0.6, 2.5)
            tone = int(rng.integers(45, 100))
            cv.poly(img, np.stack([c - d * a - n * b, c + d * a - n * b, c + d * a + n * b, c - d * a + n * b]),
                    (tone, tone, tone))
        elif kind < 0.65:
            cen = cv.px(c)[0]
            rad = int(0.35 * cv.density * (1 << cv.SHIFT))
            cv2.circle(img, tuple(cen), rad, (48, 46, 44), -1, cv2.LINE_AA, cv.SHIFT)
            cv2.circle(img, tuple(cen), int(rad * 0.7), (70, 68, 64), 1, cv2.LINE_AA, cv.SHIFT)
        else:
            pts = [c]
            for _ in range(int(rng.integers(3, 8))):
                pts.append(pts[-1] + rng.normal(0, 0.6, 2))
            cv2.polylines(img, [cv.px(np.array(pts)).reshape(-1, 1, 2)], False, (40, 40, 40), 1, cv2.LINE_AA,
                          cv.SHIFT)


def _markings(img, cv: _Canvas, r: Road, half_cross_u: float, half_cross_v: float) -> None:
    """Lane lines, stop lines and zebra crosswalks. Markings stop short of the junction box."""
    white, yellow = (215, 215, 210), (205, 170, 40)
    shape = r.shape_xy
    length = polyline_lengths(shape)[-1]
    s0, s1 = half_cross_u + 5.0, length - half_cross_v - 5.0
    lanes = 4 if r.major else 2
    lane_w = (r.width_m - 4.4) / lanes                      # 2.2 m parking lane on each side
    for k in range(1, lanes):
        off = -r.width_m / 2 + 2.2 + k * lane_w
        line = _sub_polyline(_offset(shape, off), s0, s1)
        if line is None:
            continue
        if not r.major and k == lanes // 2:                 # double yellow centre line on two-way streets
            for dd in (-0.12, 0.12):
                cv2.polylines(img, [cv.px(_offset(line, dd)).reshape(-1, 1, 2)], False, yellow,
                              max(1, int(round(0.12 * cv.density))), cv2.LINE_AA, cv.SHIFT)
        else:                                               # dashed white lane line: 3 m dash, 6 m gap
            cum = polyline_lengths(line)
            for a in np.arange(0.0, cum[-1] - 3.0, 9.0):
                seg = _sub_polyline(line, a, a + 3.0)
                if seg is not None:
                    cv.line(img, seg[0], seg[-1], white, 0.15)
    for off in (-r.width_m / 2 + 2.2, r.width_m / 2 - 2.2):  # parking lane edge lines
        line = _sub_polyline(_offset(shape, off), s0, s1)
        if line is not None:
            cv2.polylines(img, [cv.px(line).reshape(-1, 1, 2)], False, white,
                          max(1, int(round(0.1 * cv.density))), cv2.LINE_AA, cv.SHIFT)
    for end, half in ((0, half_cross_u), (1, half_cross_v)):
        if half <= 0:
            continue
        _crosswalk(img, cv, shape if end == 0 else shape[::-1], r.width_m, half, white)


def _crosswalk(img, cv: _Canvas, shape: np.ndarray, width: float, half_cross: float, colour) -> None:
    """Zebra stripes (0.6 m wide, 0.6 m apart, 3 m long along the road) starting 0.8 m outside the crossing
    carriageway, and a stop line behind them."""
    cum = polyline_lengths(shape)
    if cum[-1] < half_cross + 8.0:
        return
    a = half_cross + 0.8
    p0 = np.array([np.interp(a, cum, shape[:, 0]), np.interp(a, cum, shape[:, 1])])
    p1 = np.array([np.interp(a + 3.0, cum, shape[:, 0]), np.interp(a + 3.0, cum, shape[:, 1])])
    d = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-9)
    n = np.array([-d[1], d[0]])
    for off in np.arange(-width / 2 + 0.6, width / 2 - 0.3, 1.2):
        q0, q1 = p0 + n * (off + 0.3), p1 + n * (off + 0.3)
        cv.line(img, q0, q1, colour, 0.6)
    stop = p0 + d * 4.2
    cv.line(img, stop - n * (width / 2 - 0.3), stop + n * (width / 2 - 0.3), colour, 0.4)


def shadow_polygons(layout: CityLayout, sun_azimuth_deg: float, sun_elevation_deg: float) -> list[np.ndarray]:
    """Ground shadows of buildings: convex hull of the footprint and its translate along the shadow direction."""
    sa = np.radians(sun_azimuth_deg)
    away = -np.array([np.sin(sa), np.cos(sa)])               # shadows fall away from the sun
    tan_e = np.tan(np.radians(sun_elevation_deg))
    out = []
    for b in layout.buildings:
        pts = np.concatenate([b.footprint, b.footprint + away * b.height_m / tan_e])
        out.append(cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(float))
    return out


def _shadows_and_grain(img, cv: _Canvas, layout: CityLayout, sun_azimuth_deg: float, sun_elevation_deg: float,
                       rng, density: float, stripe: int = 1024) -> None:
    """Darken (and slightly blue) the ground in building shadows, then apply multiplicative aggregate grain (per
    texel) and weathering blotches (~2 m). The blotch field is one continuous low-resolution grid upsampled stripe by
    stripe (no seams); work is in float32 stripes to bound memory."""
    mask = np.zeros(img.shape[:2], np.uint8)
    for poly in shadow_polygons(layout, sun_azimuth_deg, sun_elevation_deg):
        cv.poly(mask, poly, 255)
    mask = cv2.GaussianBlur(mask, (0, 0), max(0.8, 0.15 * cv.density))
    h, w = img.shape[:2]
    cell = 2.0 * density
    grid = rng.standard_normal((int(h / cell) + 4, int(w / cell) + 4)).astype(np.float32)
    gx = ((np.arange(w) + 0.5) / cell).astype(np.float32)
    tint = np.array([0.52, 0.5, 0.45], np.float32)          # shadow strength per channel: skylight is bluish
    for r0 in range(0, h, stripe):
        r1 = min(h, r0 + stripe)
        gy = ((np.arange(r0, r1) + 0.5) / cell).astype(np.float32)
        mx, my = np.meshgrid(gx, gy)
        blot = cv2.remap(grid, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        n = rng.standard_normal((r1 - r0, w), dtype=np.float32)
        n *= 0.06
        n += 1.0
        n += 0.07 * blot
        m = mask[r0:r1].astype(np.float32) * (1.0 / 255.0)
        f = n[..., None] * (1.0 - m[..., None] * tint)
        img[r0:r1] = cv2.convertScaleAbs(img[r0:r1].astype(np.float32) * f)
