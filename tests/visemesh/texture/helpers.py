"""Synthetic scenes for the texture tests: a camera looking at a curved sheet, its pattern."""

from __future__ import annotations

import numpy as np

from visemesh.texture.camera import parse_camera


def look_camera(
    size=320,
    centre=(0.03, 0.0, 0.0),
    target=(0.0, 0.0, -0.5),
    f=None,
    k1=-0.08,
    k2=0.02,
    p1=0.0005,
    p2=-0.0003,
):
    """A camera at ``centre`` looking at ``target`` (scanner frame), OpenCV axes."""
    c, tgt = np.asarray(centre, float), np.asarray(target, float)
    z = (tgt - c) / np.linalg.norm(tgt - c)
    x = np.cross(z, [0.0, -1.0, 0.0])  # camera y is down, so world up is -y_cam
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    f = f or size * 2.0
    return parse_camera(
        {
            "width": size,
            "height": size,
            "fx": f,
            "fy": f,
            "cx": size / 2 - 0.5,
            "cy": size / 2 - 0.5,
            "k1": k1,
            "k2": k2,
            "p1": p1,
            "p2": p2,
            "k3": 0.0,
            "rotation": rot.tolist(),
            "translation": (-rot @ c).tolist(),
        }
    )


def surface(grid=48, occluder=True):
    """A curved sheet at z ~ -0.5 (uv = its own parameters) and, optionally, a small plate in
    front of its left half that hides part of it from the camera (uv in a separate chart)."""
    s = np.linspace(-1, 1, grid)
    gx, gy = np.meshgrid(s, s[::-1])
    v = np.c_[0.08 * gx.ravel(), 0.08 * gy.ravel(), -0.5 + 0.02 * (1 - gx.ravel() ** 2)]
    uv = np.c_[(gx.ravel() + 1) / 2 * 0.6 + 0.02, (gy.ravel() + 1) / 2 * 0.96 + 0.02]
    idx = np.arange(grid * grid).reshape(grid, grid)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.r_[np.c_[a.ravel(), c.ravel(), b.ravel()], np.c_[b.ravel(), c.ravel(), d.ravel()]]
    part = np.zeros(len(v), np.uint8)
    if occluder:
        n = len(v)
        plate = np.array(
            [
                [-0.07, -0.02, -0.44],
                [-0.03, -0.02, -0.44],
                [-0.07, 0.02, -0.44],
                [-0.03, 0.02, -0.44],
            ]
        )
        v = np.r_[v, plate]
        uv = np.r_[uv, [[0.7, 0.3], [0.95, 0.3], [0.7, 0.55], [0.95, 0.55]]]
        faces = np.r_[faces, [[n, n + 2, n + 1], [n + 1, n + 2, n + 3]]]
        part = np.r_[part, np.full(4, 4, np.uint8)]
    return v, faces.astype(np.int32), uv.astype(np.float32), part


def pattern(size):
    t = (np.arange(size) + 0.5) / size
    u, v = np.meshgrid(t, t[::-1])
    return np.stack(
        [
            0.4 + 0.3 * np.sin(2 * np.pi * (2 * u + v)),
            0.4 + 0.3 * np.cos(2 * np.pi * 3 * v),
            0.3 + 0.2 * np.sin(2 * np.pi * 4 * u),
        ],
        axis=-1,
    ).astype(np.float32)


def psnr(a, b):
    return 10 * np.log10(1 / np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2))


def good_calibration():
    cam = look_camera()
    return {
        "width": cam.width,
        "height": cam.height,
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
        "k1": cam.k1,
        "k2": cam.k2,
        "p1": cam.p1,
        "p2": cam.p2,
        "k3": cam.k3,
        "rotation": [list(r) for r in cam.rotation],
        "translation": list(cam.translation),
    }
