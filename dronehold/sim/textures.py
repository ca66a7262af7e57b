"""Procedural grey-level textures for the simulator's scene surfaces.

`make_texture(spec, size_m, rng, base_dir)` turns one texture table of a scene
file (see `dronehold.sim.scene`) into a uint8 image covering a surface of
`size_m` = (width, height) metres. Called only by `Scene` at load time; the
renderer samples the result through a mip pyramid. Textures are deliberately
soft (smooth noise, blurred edges, low contrast options) so that a dim room gives
AR.Drone-like images with a few hundred FAST corners, not crisp pixel noise.

Kinds: noise, plain, checker, bricks, tiles, wood, posters, image (a file,
relative to the scene file).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from dronehold.errors import ConfigError

KINDS = ("noise", "plain", "checker", "bricks", "tiles", "wood", "posters", "image")
DEFAULT_PX_PER_M = 160.0
MAX_SIDE_PX = 2048   # keeps a big floor's texture (and its memory) bounded


def _smooth_noise(rng: np.random.Generator, h: int, w: int, feature_px: float, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise with unit standard deviation; features ≈ feature_px."""
    out = np.zeros((h, w), np.float32)
    amp, size = 1.0, max(feature_px, 1.0)
    for _ in range(octaves):
        gh, gw = max(2, int(h / size) + 2), max(2, int(w / size) + 2)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        amp *= 0.5
        size /= 2.0
        if size < 1.5:
            break
    out -= out.mean()
    return out / max(float(out.std()), 1e-6)


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(x, 0, 255).astype(np.uint8)


def _num(spec: dict, key: str, default: float, where: str, lo: float | None = None, hi: float | None = None) -> float:
    v = spec.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: key '{key}' must be a number, got {v!r}")
    v = float(v)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ConfigError(f"{where}: key '{key}' = {v} must be within [{lo}, {hi}]")
    return v


ALLOWED_KEYS = {"type", "mean", "contrast", "scale_m", "px_per_m", "seed", "file", "mortar", "count", "blur_px"}


def make_texture(spec: dict | str, size_m: tuple[float, float], rng: np.random.Generator,
                 base_dir: Path, where: str) -> tuple[np.ndarray, float]:
    """The texture image (uint8, rows = the surface's v direction) and its px/m."""
    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: a texture must be a table or a kind name, got {spec!r}")
    unknown = sorted(set(spec) - ALLOWED_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown texture key '{unknown[0]}' (known: {', '.join(sorted(ALLOWED_KEYS))})")
    kind = spec.get("type", "noise")
    if kind not in KINDS:
        raise ConfigError(f"{where}: texture type {kind!r} is not one of {', '.join(KINDS)}")
    if "seed" in spec:
        rng = np.random.default_rng(int(_num(spec, "seed", 0, where)))
    mean = _num(spec, "mean", 128.0, where, 0, 255)
    contrast = _num(spec, "contrast", 0.5, where, 0, 2)
    scale_m = _num(spec, "scale_m", 0.1, where, 0.005, 100)
    px_per_m = _num(spec, "px_per_m", DEFAULT_PX_PER_M, where, 4, 2000)
    w_m, h_m = size_m
    # bound the texture size: large surfaces get fewer px/m
    px_per_m = min(px_per_m, MAX_SIDE_PX / max(w_m, h_m, 1e-3))
    w, h = max(4, int(round(w_m * px_per_m))), max(4, int(round(h_m * px_per_m)))
    scale_px = scale_m * px_per_m
    amp = 60.0 * contrast

    if kind == "image":
        if "file" not in spec or not isinstance(spec["file"], str):
            raise ConfigError(f"{where}: texture type 'image' needs key 'file' (a path relative to the scene file)")
        path = Path(spec["file"])
        path = path if path.is_absolute() else base_dir / path
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ConfigError(f"{where}: key 'file': cannot read image {path}")
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        # contrast/mean re-map keeps images consistent with the scene's lighting
        f = img.astype(np.float32)
        f = mean + (f - f.mean()) * contrast * 2.0
        return _to_u8(f), px_per_m

    if kind == "noise":
        tex = mean + amp * _smooth_noise(rng, h, w, scale_px)
    elif kind == "plain":
        # a painted wall: very low-frequency shading plus faint grain
        tex = mean + amp * 0.25 * _smooth_noise(rng, h, w, max(scale_px, 0.5 * px_per_m), octaves=2) \
            + 1.5 * _smooth_noise(rng, h, w, 2.0, octaves=1)
    elif kind == "checker":
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        sq = np.floor(xx / scale_px) + np.floor(yy / scale_px)
        tex = np.where(sq % 2 == 0, mean + amp, mean - amp).astype(np.float32)
    elif kind in ("bricks", "tiles"):
        brick_h = scale_px
        brick_w = scale_px * (2.2 if kind == "bricks" else 1.0)
        mortar = max(1.0, _num(spec, "mortar", 0.1, where, 0, 0.5) * brick_h)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        row = np.floor(yy / brick_h)
        shift = (row % 2) * 0.5 * brick_w if kind == "bricks" else 0.0
        col = np.floor((xx + shift) / brick_w)
        ids = (row * 7919 + col).astype(np.int64)
        shades = rng.standard_normal(int(ids.max()) + 1 if ids.size else 1).astype(np.float32)
        tex = mean + amp * 0.6 * shades[np.clip(ids, 0, None)] + amp * 0.3 * _smooth_noise(rng, h, w, scale_px / 3)
        in_mortar = (np.mod(yy, brick_h) < mortar) | (np.mod(xx + shift, brick_w) < mortar)
        tex = np.where(in_mortar, mean - 1.2 * amp, tex)
    elif kind == "wood":
        grain = _smooth_noise(rng, max(4, h // 8), w, scale_px, octaves=3)
        grain = cv2.resize(grain, (w, h), interpolation=cv2.INTER_LINEAR)
        tex = mean + amp * (0.7 * np.sin(grain * 3.0) + 0.3 * _smooth_noise(rng, h, w, scale_px * 2))
    else:  # posters: a plain backdrop with framed pictures, blocks of "text" and stripes
        tex = mean + amp * 0.15 * _smooth_noise(rng, h, w, px_per_m * 0.5, octaves=2)
        count = int(_num(spec, "count", max(1, round(w_m * h_m * 1.5)), where, 0, 500))
        for _ in range(count):
            pw = int(rng.uniform(0.15, 0.6) * px_per_m)
            ph = int(rng.uniform(0.15, 0.6) * px_per_m)
            x0, y0 = int(rng.uniform(0, max(1, w - pw))), int(rng.uniform(0, max(1, h - ph)))
            patch_kind = rng.integers(0, 3)
            if patch_kind == 0:
                patch = mean + amp * 1.5 * _smooth_noise(rng, ph, pw, max(3.0, 0.05 * px_per_m), octaves=3)
            elif patch_kind == 1:
                patch = np.full((ph, pw), mean + rng.choice([-1.5, 1.5]) * amp, np.float32)
                line_h = max(2, int(0.02 * px_per_m))
                for ly in range(line_h * 2, ph - line_h, line_h * 3):
                    for lx in range(line_h * 2, pw - line_h * 4, line_h * 5):
                        if rng.random() < 0.8:
                            patch[ly:ly + line_h, lx:lx + line_h * 4] = mean - np.sign(patch[0, 0] - mean) * amp * 1.5
            else:
                yy = np.arange(ph, dtype=np.float32)[:, None]
                period = max(4.0, rng.uniform(0.03, 0.12) * px_per_m)
                patch = mean + amp * 1.3 * np.sign(np.sin(2 * math.pi * yy / period)) * np.ones((1, pw), np.float32)
            tex[y0:y0 + ph, x0:x0 + pw] = patch[: tex.shape[0] - y0, : tex.shape[1] - x0]
    blur = _num(spec, "blur_px", 0.8, where, 0, 20)
    tex = tex.astype(np.float32)
    if blur > 0:
        tex = cv2.GaussianBlur(tex, (0, 0), blur)
    return _to_u8(tex), px_per_m


def flow_quality(texture: np.ndarray, px_per_m: float) -> float:
    """How well the bottom camera's optical flow can lock onto this texture, 0..1:
    band-pass energy at ~1 cm scale (the bottom camera sees ≈ 1 m at 1 m height)."""
    scale = min(1.0, 100.0 / max(px_per_m, 1e-6))
    img = texture.astype(np.float32)
    if scale < 1.0:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    band = cv2.GaussianBlur(img, (0, 0), 1.0) - cv2.GaussianBlur(img, (0, 0), 4.0)
    energy = float(np.std(band))
    return float(np.clip(energy / 6.0, 0.0, 1.0))
