"""Camera preprocessing, the one implementation training and the vehicle share.

``resize_image`` turns a camera frame of any size into the model's (H, W) RGB uint8 image (what
sample shards store); ``normalise_image`` turns that into the float32 (3, H, W) model input,
(x / 255 - mean) / std per RGB channel. Segmentation labels are resized with nearest neighbour
by ``resize_labels`` so class ids never blend.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from . import tick_loops
from .config import PLOPConfig
from .errors import InputError

COLOR_ORDERS = ("rgb", "bgr")


def check_image(image: np.ndarray) -> np.ndarray:
    """Validate a camera frame: uint8 (H, W, 3) with H, W >= 2. Returns it as an ndarray."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise InputError(f"camera image must be uint8 (H, W, 3), got dtype {img.dtype} shape {img.shape}; "
                         "convert it with np.clip(x, 0, 255).astype(np.uint8)")
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"camera image must have shape (H, W, 3), got dtype {img.dtype} shape {img.shape}")
    if img.shape[0] < 2 or img.shape[1] < 2:
        raise InputError(f"camera image must be at least 2x2 pixels, got dtype {img.dtype} shape {img.shape}")
    return img


def resize_image(image: np.ndarray, config: PLOPConfig, color: str = "rgb") -> np.ndarray:
    """Camera frame uint8 (h, w, 3) in ``color`` order -> RGB uint8 (H, W, 3) at config.image_size.

    Shrinking follows config.image_resize (see :func:`_shrink`): "area" averages pixel areas (no
    aliasing), "linear" interpolates bilinearly for the last step of less than 2x. Enlarging is
    bilinear either way. The result is a new C-contiguous array, never a view of the input.
    """
    if color not in COLOR_ORDERS:
        raise InputError(f"image colour order must be one of {COLOR_ORDERS}, got {color!r}")
    img = check_image(image)
    h, w = config.image_size
    if img.shape[:2] == (h, w):
        out = np.array(img, order="C")
    elif img.shape[0] >= h and img.shape[1] >= w:
        out = _shrink(np.ascontiguousarray(img), h, w, config.image_resize)
    else:
        out = cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=cv2.INTER_LINEAR)
    if color == "bgr":
        # Swapping after the resize touches H*W pixels, not the full camera frame.
        out = cv2.cvtColor(out, cv2.COLOR_BGR2RGB)
    return out  # (H, W, 3)


def _shrink(img: np.ndarray, h: int, w: int, method: str = "area") -> np.ndarray:
    """Shrink (h0, w0, 3) to (h, w, 3) by ``method`` (config.image_resize).

    OpenCV's area resize has a fast path for an exact integer ratio (about 3x faster than its
    general path: 1600x900 -> 400x224 takes ~4 ms the general way). When the frame divides by
    an integer k leaving less than 2x to go on each axis (1600x900: k = 4 -> 400x225), the k x k
    average is done that way and the small remainder bilinearly, whatever the method. Otherwise
    "area" takes the general area path (1 - 1.5 ms at 640x360 -> 400x224 on one core), and
    "linear" interpolates bilinearly when less than 2x is left on some axis (0.16 ms there; at
    1.6x, bilinear taps 2 x 2 of the 1.6 x 1.6 pixels each output covers, a mild aliasing the
    model is trained with, since the samples use this same function) and takes the general area
    path when 2x or more is left on both axes.
    """
    h0, w0 = img.shape[:2]
    k = min(h0 // h, w0 // w)
    if k >= 2 and h0 % k == 0 and w0 % k == 0 and h0 // k < 2 * h and w0 // k < 2 * w:
        img = cv2.resize(img, (w0 // k, h0 // k), interpolation=cv2.INTER_AREA)
        if img.shape[:2] == (h, w):
            return img
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    if method == "linear" and k < 2:
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def normalise_image(resized: np.ndarray, config: PLOPConfig, out: np.ndarray | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) at config.image_size -> float32 (3, H, W), (x / 255 - mean) / std.

    ``out`` (3, H, W) float32 is written in place when given (the streaming runtime reuses one).
    """
    img = check_image(resized)
    h, w = config.image_size
    if img.shape[:2] != (h, w):
        raise InputError(f"normalise_image expects the resized image {(h, w, 3)}, got {img.shape}; call resize_image first")
    if out is None:
        out = np.empty((3, h, w), np.float32)
    elif out.shape != (3, h, w) or out.dtype != np.float32:
        raise InputError(f"out buffer must be float32 {(3, h, w)}, got {out.dtype} {out.shape}")
    # A uint8 pixel has 256 values: look each channel up in a table of the float32 results
    # (x * scale - bias, the same float32 operations as the elementwise form, so bit-identical),
    # about 2x faster than the arithmetic over the image; compiled, one pass over the HWC image
    # with no split planes (0.09 ms at 224 x 400 where split + cv2.LUT take 0.15).
    mean, std = tuple(config.image_mean), tuple(config.image_std)
    img = np.ascontiguousarray(img)
    if tick_loops.compiled is not None and out.flags.c_contiguous:
        tick_loops.compiled.normalise(out, img, _stacked_tables(mean, std))
        return out
    planes = cv2.split(img)  # 3 x (H, W) uint8
    for c, table in enumerate(_normalise_tables(mean, std)):
        if out[c].flags.c_contiguous:
            cv2.LUT(planes[c], table, dst=out[c])  # (H, W) float32, written in place
        else:  # OpenCV would write a new array rather than a strided view
            out[c] = cv2.LUT(planes[c], table)
    return out


@functools.lru_cache(maxsize=16)
def _normalise_tables(mean: tuple[float, ...], std: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    """Per RGB channel, the (1, 256) float32 table of (v / 255 - mean) / std as normalise_image computes it."""
    std32 = np.asarray(std, np.float32)
    scale = (1.0 / (255.0 * std32)).reshape(3, 1)  # (3, 1) float32
    bias = (np.asarray(mean, np.float32) / std32).reshape(3, 1)
    tables = np.multiply(np.arange(256, dtype=np.uint8)[None, :], scale)  # (3, 256) float32
    tables -= bias
    out = tuple(np.ascontiguousarray(t).reshape(1, 256) for t in tables)
    for t in out:
        t.setflags(write=False)  # shared by every call
    return out


@functools.lru_cache(maxsize=16)
def _stacked_tables(mean: tuple[float, ...], std: tuple[float, ...]) -> np.ndarray:
    """The three tables of :func:`_normalise_tables` as one (3, 256) float32 array (the compiled lookup's)."""
    out = np.ascontiguousarray(np.concatenate(_normalise_tables(mean, std)))
    out.setflags(write=False)
    return out


def preprocess_image(image: np.ndarray, config: PLOPConfig, color: str = "rgb",
                     out: np.ndarray | None = None) -> np.ndarray:
    """Camera frame of any size -> model input float32 (3, H, W): normalise(resize(image))."""
    return normalise_image(resize_image(image, config, color), config, out)


def resize_labels(labels: np.ndarray, config: PLOPConfig) -> np.ndarray:
    """Segmentation class ids uint8 (h, w) -> uint8 (H, W) at config.image_size, nearest neighbour."""
    seg = np.asarray(labels)
    if seg.ndim != 2 or seg.dtype.kind not in "iu" or seg.shape[0] < 1 or seg.shape[1] < 1:
        raise InputError(f"segmentation labels must be integer (H, W), got dtype {seg.dtype} shape {seg.shape}")
    if seg.size and (seg.min() < 0 or seg.max() > 255):
        raise InputError(f"segmentation labels must be class ids in 0..255, got {seg.min()}..{seg.max()}")
    h, w = config.image_size
    seg = np.ascontiguousarray(seg, np.uint8)
    if seg.shape == (h, w):
        return seg.copy()
    return cv2.resize(seg, (w, h), interpolation=cv2.INTER_NEAREST)  # (H, W)
