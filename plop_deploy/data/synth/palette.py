"""The colour table shared by the layout, the traffic and the camera.

Every colour the camera can draw is an entry of :data:`COLOURS` with the segmentation class it
stands for in :data:`COLOUR_CLASS`. No two entries of different classes share an RGB value, so the
class of any pixel of a render is recoverable from its colour alone (what the tests check against
the label image). A solid (box) colour has :data:`SHADES` consecutive entries: top face, then the
side faces from lit to dark.
"""

from __future__ import annotations

import numpy as np

from plop_runtime.config import SEG_CLASSES

VOID, VEHICLE, PEDESTRIAN, TRAFFIC_SIGN, LANE_MARKING, ROAD, SIDEWALK = (
    SEG_CLASSES.index(n) for n in ("void", "vehicle", "pedestrian", "traffic_sign", "lane_marking", "road", "sidewalk"))

SHADES = 4
_SHADE_GAIN = (1.0, 0.86, 0.72, 0.58)

# name -> (segmentation class, base RGB colours, shaded: solids get SHADES entries per colour)
_TABLE: dict[str, tuple[int, list[tuple[int, int, int]], bool]] = {
    "sky": (VOID, [(135, 180, 235), (165, 195, 225), (115, 150, 205)], False),
    "terrain": (VOID, [(78, 112, 60), (104, 118, 72), (122, 110, 84)], False),
    "building": (VOID, [(176, 160, 140), (150, 92, 80), (196, 190, 172), (120, 124, 132), (210, 200, 160), (140, 150, 120)], True),
    "pole": (VOID, [(112, 112, 118)], True),
    "road": (ROAD, [(82, 82, 88), (96, 94, 92)], False),
    "sidewalk": (SIDEWALK, [(172, 166, 158), (190, 178, 160)], False),
    "marking": (LANE_MARKING, [(236, 236, 230), (232, 196, 56)], False),
    "vehicle": (VEHICLE, [(200, 30, 36), (30, 60, 160), (230, 230, 226), (24, 24, 28), (150, 152, 158), (40, 120, 70),
                          (220, 170, 30), (110, 40, 110), (60, 140, 190), (170, 100, 50)], True),
    "pedestrian": (PEDESTRIAN, [(200, 60, 140), (60, 60, 200), (220, 120, 40), (40, 160, 160), (90, 60, 40), (250, 210, 90)], True),
    "sign_post": (TRAFFIC_SIGN, [(150, 150, 156)], True),
    "sign_plate": (TRAFFIC_SIGN, [(206, 24, 24), (248, 248, 248), (24, 80, 200), (250, 200, 0)], True),
    "light_housing": (TRAFFIC_SIGN, [(34, 36, 30)], True),
    "lamp": (TRAFFIC_SIGN, [(255, 40, 30), (255, 190, 0), (40, 255, 90), (70, 64, 60)], True),
}

LAMP_RED, LAMP_YELLOW, LAMP_GREEN, LAMP_OFF = range(4)


def _build() -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    colours: list[tuple[int, int, int]] = []
    classes: list[int] = []
    start: dict[str, int] = {}
    owner: dict[tuple[int, int, int], int] = {}
    for name, (cls, bases, shaded) in _TABLE.items():
        start[name] = len(colours)
        for base in bases:
            for gain in (_SHADE_GAIN if shaded else (1.0,)):
                rgb = tuple(int(min(255, round(c * gain))) for c in base)
                # Nudge a colour that another class already owns: the pixel -> class map must be a function.
                while owner.get(rgb, cls) != cls:
                    rgb = (rgb[0], rgb[1], (rgb[2] + 1) % 256)
                owner[rgb] = cls
                colours.append(rgb)
                classes.append(cls)
    return np.asarray(colours, np.uint8), np.asarray(classes, np.uint8), start


COLOURS, COLOUR_CLASS, _START = _build()  # (C, 3) RGB uint8, (C,) class id


def colour(name: str, variant: int = 0, shade: int = 0) -> int:
    """Index into COLOURS of ``name``'s ``variant``-th base colour at ``shade`` (0 for flat colours)."""
    _, bases, shaded = _TABLE[name]
    if not 0 <= variant < len(bases):
        raise IndexError(f"{name} has {len(bases)} colours, asked for {variant}")
    return _START[name] + variant * (SHADES if shaded else 1) + shade


def variants(name: str) -> int:
    return len(_TABLE[name][1])


def class_of_rgb(image: np.ndarray) -> np.ndarray:
    """Segmentation class of every pixel of an (H, W, 3) RGB render, 255 where the colour is in no table entry."""
    key = (image[..., 0].astype(np.int64) << 16) | (image[..., 1].astype(np.int64) << 8) | image[..., 2]
    lut_keys = (COLOURS[:, 0].astype(np.int64) << 16) | (COLOURS[:, 1].astype(np.int64) << 8) | COLOURS[:, 2]
    order = np.argsort(lut_keys)
    sk = lut_keys[order]
    pos = np.clip(np.searchsorted(sk, key), 0, len(sk) - 1)
    out = COLOUR_CLASS[order][pos]
    return np.where(sk[pos] == key, out, 255).astype(np.uint8)
