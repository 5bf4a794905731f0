"""Small text captions drawn into frames with a built-in 5x7 bitmap font (no font files needed)."""

from __future__ import annotations

from functools import cache

import numpy as np

_GLYPHS: dict[str, tuple[str, ...]] = {
    "L": ("#....", "#....", "#....", "#....", "#....", "#....", "#####"),
    "R": ("####.", "#...#", "#...#", "####.", "#.#..", "#..#.", "#...#"),
    "e": (".....", ".....", ".###.", "#...#", "#####", "#....", ".###."),
    "f": ("..##.", ".#...", ".#...", "####.", ".#...", ".#...", ".#..."),
    "g": (".....", ".####", "#...#", "#...#", ".####", "....#", ".###."),
    "h": ("#....", "#....", "#.##.", "##..#", "#...#", "#...#", "#...#"),
    "i": ("..#..", ".....", ".##..", "..#..", "..#..", "..#..", ".###."),
    "t": (".#...", ".#...", "####.", ".#...", ".#...", ".#..#", "..##."),
    " ": (".....",) * 7,
}
"""The letters of the captions rune draws, as 7 rows of 5 columns (`#` is ink)."""

GLYPH_HEIGHT, GLYPH_WIDTH = 7, 5


@cache
def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """`text` as a boolean ink mask, 7 * scale rows high, a blank column between letters."""
    missing = sorted(set(text) - set(_GLYPHS))
    if missing:
        raise ValueError(f"no glyph for {''.join(missing)!r}; the font has {''.join(sorted(_GLYPHS))!r}")
    blank = np.zeros((GLYPH_HEIGHT, 1), bool)
    columns: list[np.ndarray] = []
    for char in text:
        columns += [np.array([[c == "#" for c in row] for row in _GLYPHS[char]]), blank]
    mask = np.hstack(columns[:-1]) if columns else np.zeros((GLYPH_HEIGHT, 0), bool)
    mask = mask.repeat(scale, axis=0).repeat(scale, axis=1)
    mask.setflags(write=False)
    return mask


def caption_scale(frame_height: int) -> int:
    """Letter size for a frame: 7 px tall up to 160 px frames, 14 px at 224, and so on."""
    return max(1, frame_height // 112)


def draw_caption(frame: np.ndarray, text: str, x: int, y: int, scale: int = 1) -> None:
    """Write white `text` on a darkened box with its top-left corner at (x, y), in place."""
    mask = text_mask(text, scale)
    pad = scale
    box = frame[y : y + mask.shape[0] + 2 * pad, x : x + mask.shape[1] + 2 * pad]
    box //= 2  # darken the background so the letters read on any scene
    ink = box[pad : pad + mask.shape[0], pad : pad + mask.shape[1]]
    ink[mask[: ink.shape[0], : ink.shape[1]]] = 255
