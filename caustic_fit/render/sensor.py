"""The sensor: from the linear image to the photo's pixel values, and the photo's file.

``sensor.exposure`` is the pixel value of a white surface at E_ref (the irradiance unit of
``shading``).
"""

from pathlib import Path

import cv2
import numpy as np

from caustic_fit import errors, files

__all__ = ["expose", "write_image"]


def expose(scene, radiance, glints=None):
    """The sensor: exposure, PSF, glints, light falloff, noise, saturation, gamma, quantisation.

    Arguments:
        radiance: (H, W) float32 from ``shade``. glints: (K, 2) glint pixels or None.

    Returns:
        (H, W) uint8 or uint16 image (JPEG-compressed and decoded if jpeg_quality is set).
    """
    sen, ex = scene.sensor, scene.extras
    H, W = radiance.shape
    img = radiance * np.float32(sen["exposure"])
    if glints is not None and len(glints) and ex["glint"] > 0:
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        g = ex["glint_sigma_px"] or 1.0
        for gu, gv in glints:
            if -3 * g < gu < W + 3 * g and -3 * g < gv < H + 3 * g:
                img += np.float32(ex["glint"]) * np.exp(-((u - gu) ** 2 + (v - gv) ** 2)
                                                        / (2 * g * g))
    if sen["psf_sigma_px"] > 0:
        img = cv2.GaussianBlur(img, (0, 0), sen["psf_sigma_px"], borderType=cv2.BORDER_REFLECT)
    if ex["vignetting"] > 0:
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = (((u - (W - 1) / 2) ** 2 + (v - (H - 1) / 2) ** 2)
              / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2))
        img = img * (1 - np.float32(ex["vignetting"]) * r2)
    rng = np.random.default_rng([scene.seed, 1])
    img = np.clip(img, 0, None)
    if sen["full_well"] > 0:
        img = rng.poisson(img * sen["full_well"]).astype(np.float32) / np.float32(sen["full_well"])
    if sen["read_noise"] > 0:
        img = img + rng.normal(0, sen["read_noise"], img.shape).astype(np.float32)
    img = np.clip(img, 0, 1) ** np.float32(1 / sen["gamma"])
    top = 2 ** sen["bit_depth"] - 1
    out = np.round(img * top).astype(np.uint8 if sen["bit_depth"] == 8 else np.uint16)
    if sen["jpeg_quality"]:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, sen["jpeg_quality"]])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


def write_image(path, image, scene):
    """Write ``image`` to ``path`` (.png, or .jpg/.jpeg at sensor.jpeg_quality, default 95)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        ok, buf = cv2.imencode(".png", image)
    elif suffix in (".jpg", ".jpeg"):
        if image.dtype != np.uint8:
            raise errors.InputError("a JPEG is 8-bit: set sensor.bit_depth = 8 or write a .png")
        ok, buf = cv2.imencode(".jpg", image,
                               [cv2.IMWRITE_JPEG_QUALITY, scene.sensor["jpeg_quality"] or 95])
    else:
        raise errors.InputError(f"output {path}: expected a .png, .jpg or .jpeg file name")
    if not ok:
        raise errors.RunError(f"could not encode {path}")
    files.write_atomic(path, lambda f: f.write(buf.tobytes()))
