#!/usr/bin/env python3
"""Writes tests/data/gradient-{baseline,progressive}.jpg: OpenCV's (libjpeg's) encoding of the
64x48 gradient that the image_decode tests build by hand (`gradient` in src/image_decode.rs),
so the decoder is checked on files a real-world encoder wrote, progressive included."""
import cv2
import numpy as np

W, H = 64, 48
img = np.zeros((H, W, 3), np.uint8)
for y in range(H):
    for x in range(W):
        r = x * 255 // (W - 1)
        g = y * 255 // (H - 1)
        b = 255 - (x + y) * 255 // (W + H - 2)
        img[y, x] = (b, g, r)  # OpenCV orders channels BGR
for name, progressive in [("baseline", 0), ("progressive", 1)]:
    ok, buf = cv2.imencode(
        ".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_PROGRESSIVE, progressive]
    )
    assert ok
    with open(f"tests/data/gradient-{name}.jpg", "wb") as f:
        f.write(buf.tobytes())
