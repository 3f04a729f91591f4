"""Procedural onion skins for the PyBullet scene (numpy only; no imaging library).

:func:`onion_texture` paints a golden-brown skin with veins, mottling and a darker root
and neck; blemished onions carry dark patches on one part of the surface only, and the
patch's main direction (body frame) is returned so the scene can turn it towards or away
from the camera.  :func:`write_png` stores an image for ``p.loadTexture``.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["TEX_H", "TEX_W", "onion_texture", "texel_directions", "write_png"]


def write_png(path: Path, img: np.ndarray) -> None:
    """Write an ``[H, W, 3]`` uint8 image as a PNG (no third-party imaging library)."""
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    path.write_bytes(png)


TEX_H, TEX_W = 64, 128


def texel_directions() -> np.ndarray:
    """Unit vectors ``[TEX_H, TEX_W, 3]`` (body frame) of the texels of PyBullet's sphere.

    The TinyRenderer's sphere maps ``v`` to the polar angle from +y (``v = 0`` at +y) and
    ``u`` to the longitude about y (``u = 0.5`` at +z, ``u = 0.75`` at +x).
    """
    v = (np.arange(TEX_H) + 0.5) / TEX_H
    u = (np.arange(TEX_W) + 0.5) / TEX_W
    th = np.pi * v[:, None]
    ph = 2 * np.pi * (u[None, :] - 0.5)
    return np.stack([np.sin(th) * np.sin(ph), np.cos(th) * np.ones_like(ph),
                     np.sin(th) * np.cos(ph)], -1)


def _unit(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(size=3)
    return x / np.linalg.norm(x)


def onion_texture(rng: np.random.Generator, blemished: bool
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """A procedural onion skin ``[TEX_H, TEX_W, 3]`` uint8, and the blemish's main
    direction in the body frame (``None`` for a good onion)."""
    d = texel_directions()
    base = np.array([0.74, 0.53, 0.25]) * rng.uniform(0.92, 1.08) + rng.normal(0, 0.015, 3)
    u = (np.arange(TEX_W) + 0.5) / TEX_W
    veins = 1.0 + 0.05 * np.sin(2 * np.pi * (rng.integers(10, 16) * u
                                             + rng.uniform())[None, :]
                                + 0.8 * rng.normal(size=(TEX_H, 1)))
    shade = np.ones((TEX_H, TEX_W))
    for _ in range(6):  # smooth light / dark mottling
        n = _unit(rng)
        shade += rng.uniform(-0.06, 0.06) * np.exp(6.0 * (d @ n - 1.0))
    caps = 1.0 - 0.25 * np.clip((np.abs(d[..., 1]) - 0.9) / 0.08, 0.0, 1.0)  # root, neck
    img = base[None, None, :] * (veins * shade * caps)[..., None]
    direction = None
    if blemished:
        direction = _unit(rng)
        dark = np.array([0.20, 0.14, 0.08]) * rng.uniform(0.8, 1.2)
        spots = [(direction, rng.uniform(0.5, 0.8))]
        for _ in range(int(rng.integers(1, 3))):  # satellites near the main patch
            n = direction + 0.7 * _unit(rng)
            spots.append((n / np.linalg.norm(n), rng.uniform(0.18, 0.32)))
        wobble = np.zeros((TEX_H, TEX_W))
        for _ in range(4):
            wobble += 0.08 * rng.normal() * np.sin(d @ (6 * _unit(rng)) + rng.uniform(0, 6))
        alpha = np.zeros((TEX_H, TEX_W))
        for n, radius in spots:
            ang = np.arccos(np.clip(d @ n, -1.0, 1.0))
            alpha = np.maximum(alpha, np.clip((radius * (1 + wobble) - ang) / 0.06, 0, 1))
        img = img * (1 - alpha[..., None]) + dark[None, None, :] * alpha[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8), direction
