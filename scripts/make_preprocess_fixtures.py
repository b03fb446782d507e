"""cv2.resize(INTER_LINEAR) references for the preprocessing test.

Needs: pip install numpy opencv-python-headless pillow
Writes tests/fixtures/preprocess/: a synthetic photo-like source image (src.png) and
OpenCV's resizes of it (cv2_<W>x<H>.png) to sizes that downscale, upscale and mix.
"""
import os

import cv2
import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "preprocess")


def source(w, h, seed=3):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([
        128 + 100 * np.sin(x / 9.0) * np.cos(y / 13.0),
        128 + 90 * np.cos((x + y) / 17.0),
        255 * (x / w) * (y / h),
    ], axis=-1)
    for _ in range(12):  # hard edges, where resampling differences show
        cx, cy, r = rng.integers(0, w), rng.integers(0, h), rng.integers(4, 30)
        img[(x - cx) ** 2 + (y - cy) ** 2 < r * r] = rng.integers(0, 256, 3)
    img += rng.normal(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def main():
    os.makedirs(OUT, exist_ok=True)
    src = source(320, 240)
    cv2.imwrite(os.path.join(OUT, "src.png"), cv2.cvtColor(src, cv2.COLOR_RGB2BGR))
    for w, h in ((224, 224), (140, 98), (700, 700), (160, 120), (333, 250)):
        out = cv2.resize(src, (w, h), interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(os.path.join(OUT, f"cv2_{w}x{h}.png"), cv2.cvtColor(out, cv2.COLOR_RGB2BGR))
    print("opencv", cv2.__version__)


if __name__ == "__main__":
    main()
