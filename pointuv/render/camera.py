"""Protocol cameras: on a sphere looking at the origin, +y up, OpenGL conventions.

Azimuth is measured about +y from the +z axis towards +x; elevation upwards from the
x-z plane. The camera-to-world matrix maps camera space (x right, y up, looking down -z)
to world space, as OpenGL and pyrender expect.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

PAPER_FOVY_DEG = math.degrees(2.0 * math.atan(16.0 / 35.0))  # ~49.13 deg (35 mm lens, 32 mm sensor)


@dataclass(frozen=True)
class Camera:
    """One perspective view. Angles in degrees, radius in normalised-mesh units."""

    azimuth: float
    elevation: float
    radius: float = 1.2
    fovy: float = PAPER_FOVY_DEG

    @property
    def position(self) -> np.ndarray:
        """(3,) float64 world-space camera centre."""
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        return self.radius * np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])

    def cam_to_world(self) -> np.ndarray:
        """(4, 4) float64 camera-to-world matrix (OpenGL: camera looks down its -z)."""
        eye = self.position
        forward = -eye / np.linalg.norm(eye)  # towards the origin
        up = np.array([0.0, 1.0, 0.0])
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-8:  # looking straight up/down
            right = np.array([1.0, 0.0, 0.0])
        right /= np.linalg.norm(right)
        true_up = np.cross(right, forward)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, -forward, eye
        return m

    def rays(self, resolution: int) -> tuple[np.ndarray, np.ndarray]:
        """Primary rays through pixel centres.

        Returns:
            origins (H*W, 3) float64 and unit directions (H*W, 3) float64, row-major with
            row 0 at the top of the image.
        """
        h = w = resolution
        t = math.tan(math.radians(self.fovy) / 2.0)
        xs = ((np.arange(w) + 0.5) / w * 2.0 - 1.0) * t * (w / h)
        ys = (1.0 - (np.arange(h) + 0.5) / h * 2.0) * t
        gx, gy = np.meshgrid(xs, ys)
        d_cam = np.stack([gx, gy, -np.ones_like(gx)], axis=-1).reshape(-1, 3)
        c2w = self.cam_to_world()
        d = d_cam @ c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(c2w[:3, 3], d.shape).copy()
        return o, d

    def to_json(self) -> dict:
        return {**asdict(self), "cam_to_world": self.cam_to_world().tolist()}
