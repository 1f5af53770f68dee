"""Images on disk: OpenEXR (float32, linear) and PNG previews (tone-mapped sRGB), written atomically."""

from __future__ import annotations

import os

import numpy as np

from jaxrt.errors import JaxrtError, SceneError
from jaxrt.io.files import Writer, atomic_write


def write_exr(path: str, image: np.ndarray, *, extra_channels: dict | None = None, attributes: dict | None = None) -> None:
    """Write `(H, W, 3)` linear radiance as float32 R, G, B (+ `extra_channels` of shape (H, W))."""
    atomic_write(path, exr_writer(image, extra_channels=extra_channels, attributes=attributes, where=path))


def exr_writer(image: np.ndarray, *, extra_channels: dict | None = None, attributes: dict | None = None,
               where: str = "EXR") -> Writer:
    """What `write_exr` writes, as a function of the path to write it to (`files.write_together`)."""
    import OpenEXR

    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise JaxrtError(f"{where}: expected an image of shape (H, W, 3), got {img.shape}")
    channels = {c: np.ascontiguousarray(img[..., i]) for i, c in enumerate("RGB")}
    for name, ch in (extra_channels or {}).items():
        channels[name] = np.ascontiguousarray(np.asarray(ch, np.float32))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update({k: str(v) for k, v in (attributes or {}).items()})

    def write(tmp):
        with OpenEXR.File(header, channels) as f:
            f.write(tmp)

    return write


def read_exr(path: str) -> tuple[np.ndarray, dict]:
    """Read an EXR: (image (H, W, 3) float32, header dict). Other channels are in header['channels_data']."""
    import OpenEXR

    with OpenEXR.File(os.fspath(path), separate_channels=True) as f:
        ch = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
        header = dict(f.header())
    image = np.stack([ch.pop(c) for c in "RGB"], axis=-1).astype(np.float32)
    header["channels_data"] = ch
    return image, header


def tonemap_srgb(image: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB: exposure scale, clamp to [0, 1], sRGB transfer curve.

    Non-finite values show as magenta so they cannot hide in a preview. Computed in float64 a
    block of rows at a time, so its temporaries stay small beside a large image's own arrays."""
    image = np.asarray(image)
    out = np.empty(image.shape, np.uint8)
    rows = max(1, (1 << 20) // max(1, int(np.prod(image.shape[1:]))))  # about a million values per block
    for start in range(0, image.shape[0], rows):
        out[start:start + rows] = _tonemap_block(image[start:start + rows], exposure)
    return out


def _tonemap_block(image: np.ndarray, exposure: float) -> np.ndarray:
    x = np.asarray(image, np.float64) * (2.0 ** exposure)
    bad = ~np.isfinite(x).all(axis=-1)
    x = np.clip(np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    out = np.round(srgb * 255).astype(np.uint8)
    out[bad] = (255, 0, 255)
    return out


def write_png(path: str, image: np.ndarray, exposure: float = 0.0) -> None:
    atomic_write(path, png_writer(image, exposure))


def png_writer(image: np.ndarray, exposure: float = 0.0) -> Writer:
    """What `write_png` writes (the tone-mapped sRGB preview), as a function of the path."""
    from PIL import Image

    rgb = tonemap_srgb(image, exposure)
    return lambda tmp: Image.fromarray(rgb, "RGB").save(tmp, format="PNG")


def read_linear_image(path: str, where: str) -> np.ndarray:
    """Linear RGB float32 (H, W, 3) from an EXR, or a PNG/JPEG decoded from sRGB; errors name `where`."""
    if not os.path.isfile(path):
        raise SceneError(where, f"image file not found: {path}")
    try:
        if path.lower().endswith(".exr"):
            return np.asarray(read_exr(path)[0], np.float32)
        from PIL import Image

        srgb = np.asarray(Image.open(path).convert("RGB"), np.float64) / 255.0
    except SceneError:
        raise
    except Exception as e:
        raise SceneError(where, f"cannot read image {path}: {e}") from None
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)  # sRGB decode
    return linear.astype(np.float32)
