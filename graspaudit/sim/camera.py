"""A RealSense-D435-like RGB-D camera rendered by pybullet: intrinsics, pose, noise, holes."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
from graspaudit.sim._pybullet import pb, quiet

from graspaudit.observation import Intrinsics

#: OpenCV camera axes (x right, y down, z forward) to OpenGL's (x right, y up, z backward)
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class CameraSpec:
    """Camera settings of a scene spec; defaults: a D435 colour stream, 640x480, 0.7 m above the table."""

    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    cx: float | None = None
    cy: float | None = None
    height_m: float = 0.70  #: above the table top, looking straight down (eye-to-hand)
    offset_xy_m: tuple[float, float] = (0.0, 0.0)
    near_m: float = 0.1
    far_m: float = 3.0
    depth_noise_m: float = 0.0  #: std of Gaussian depth noise
    hole_fraction: float = 0.0  #: share of pixels that lose depth, in small blobs
    mode: str = "fixed"  #: "fixed" (eye-to-hand) or "eye_in_hand" (movable with the gripper)
    renderer: str = "tiny"  #: "tiny" (ER_TINY_RENDERER) or "egl" where the EGL plugin loads

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.cx if self.cx is not None else self.width / 2,
                          self.cy if self.cy is not None else self.height / 2, self.width, self.height)


def look_down_pose(x: float, y: float, z: float) -> np.ndarray:
    """T_world_camera of a camera at (x, y, z) looking straight down, image right = world +x."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = (x, y, z)
    return T


@dataclass
class Frame:
    """One rendered frame: RGB, metric depth (z along the optical axis), body ids per pixel."""

    rgb: np.ndarray
    depth_m: np.ndarray
    body_ids: np.ndarray
    T_world_camera: np.ndarray
    intrinsics: Intrinsics
    clean_depth_m: np.ndarray = field(repr=False, default=None)


class Camera:
    """Renders a pybullet client from a pose with pinhole intrinsics."""

    def __init__(self, client: int, spec: CameraSpec, T_world_camera: np.ndarray):
        self.client = client
        self.spec = spec
        self.K = spec.intrinsics()
        self.T_world_camera = np.array(T_world_camera, dtype=np.float64)
        self._renderer = pb.ER_BULLET_HARDWARE_OPENGL if spec.renderer == "egl" else pb.ER_TINY_RENDERER
        self.renderer_name = spec.renderer

    def use_tiny_renderer(self) -> None:
        """Fall back to pybullet's software renderer (where the EGL plugin did not load)."""
        self._renderer = pb.ER_TINY_RENDERER
        self.renderer_name = "tiny (egl did not load)"

    def move_to(self, T_world_camera: np.ndarray) -> None:
        """Move an eye-in-hand camera."""
        if self.spec.mode != "eye_in_hand":
            raise ValueError("this camera is fixed (eye-to-hand); set camera mode = 'eye_in_hand' to move it")
        self.T_world_camera = np.array(T_world_camera, dtype=np.float64)

    def projection(self) -> list[float]:
        k, n, f = self.K, self.spec.near_m, self.spec.far_m
        w, h = k.width, k.height
        P = np.array([
            [2 * k.fx / w, 0.0, 1.0 - 2 * k.cx / w, 0.0],
            [0.0, 2 * k.fy / h, 2 * k.cy / h - 1.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ])
        return P.T.reshape(-1).tolist()  # pybullet takes column-major matrices

    def view(self) -> list[float]:
        T_world_gl = self.T_world_camera @ CV_TO_GL
        return np.linalg.inv(T_world_gl).T.reshape(-1).tolist()

    def render(self, rng: np.random.Generator | None = None) -> Frame:
        k, n, f = self.K, self.spec.near_m, self.spec.far_m
        with quiet() if self._renderer == pb.ER_BULLET_HARDWARE_OPENGL else contextlib.nullcontext():
            _, _, rgba, zbuf, seg = pb.getCameraImage(
                k.width, k.height, self.view(), self.projection(), renderer=self._renderer,
                flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX, physicsClientId=self.client)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(k.height, k.width, 4)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(k.height, k.width)
        seg = np.asarray(seg, dtype=np.int64).reshape(k.height, k.width)
        depth = (f * n / (f - (f - n) * zbuf)).astype(np.float32)
        body_ids = np.where(seg >= 0, seg & 0xFFFFFF, -1).astype(np.int32)
        clean = depth.copy()
        if rng is not None:
            depth = self._degrade(depth, rng)
        return Frame(np.ascontiguousarray(rgba[:, :, :3]), depth, body_ids, self.T_world_camera.copy(), self.K, clean)

    def _degrade(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        spec = self.spec
        if spec.depth_noise_m > 0:
            depth = depth + rng.normal(0.0, spec.depth_noise_m, size=depth.shape).astype(np.float32)
        if spec.hole_fraction > 0:
            import cv2

            seeds = (rng.random(depth.shape) < spec.hole_fraction / 9.0).astype(np.uint8)
            holes = cv2.dilate(seeds, np.ones((3, 3), np.uint8)).astype(bool)
            depth = np.where(holes, 0.0, depth).astype(np.float32)
        return depth

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N×3) to pixel (row, col) and depth (N×3)."""
        T_camera_world = np.linalg.inv(self.T_world_camera)
        p = (T_camera_world[:3, :3] @ np.asarray(points_world, dtype=np.float64).T).T + T_camera_world[:3, 3]
        col = self.K.fx * p[:, 0] / p[:, 2] + self.K.cx - 0.5
        row = self.K.fy * p[:, 1] / p[:, 2] + self.K.cy - 0.5
        return np.stack([row, col, p[:, 2]], axis=1)

    def deproject(self, row: float, col: float, depth_m: float) -> np.ndarray:
        """A pixel and its depth back to a world point (Eq 3.8 of the thesis, then the camera pose)."""
        x = (col + 0.5 - self.K.cx) * depth_m / self.K.fx
        y = (row + 0.5 - self.K.cy) * depth_m / self.K.fy
        return (self.T_world_camera @ np.array([x, y, depth_m, 1.0]))[:3]
