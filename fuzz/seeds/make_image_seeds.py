"""Writes the image_decode fuzz target's seeds (OpenCV as an independent encoder).

    pip install opencv-python-headless numpy && python3 make_image_seeds.py
"""
import struct

import cv2
import numpy as np

rng = np.random.default_rng(1)
img = np.zeros((12, 16, 3), np.uint8)
img[:, :8] = (200, 40, 30)
img[:6, 8:] = (20, 180, 90)
img[6:, 8:] = rng.integers(0, 255, (6, 8, 3))
out = "image_decode/"
cv2.imwrite(out + "baseline.jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
cv2.imwrite(out + "progressive.jpg", img,
            [cv2.IMWRITE_JPEG_QUALITY, 80, cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
cv2.imwrite(out + "grey.jpg", img[:, :, 0])
cv2.imwrite(out + "colour.png", img)
cv2.imwrite(out + "grey16.png", img[:, :, 0].astype(np.uint16) * 257)
# Raw images as the target reads them: width, height, step (u16 LE), encoding index, pixels.
for name, step, enc, size in [("raw-rgb8", 24, 0, 96), ("raw-yuyv", 16, 7, 64),
                              ("raw-bayer", 8, 8, 32)]:
    with open(out + name, "wb") as f:
        f.write(struct.pack("<HHHB", 8, 4, step, enc)
                + bytes(rng.integers(0, 255, size, dtype=np.uint8)))
