"""Robots the runner drives, all with LeRobot's robot interface (connect, get_observation,
send_action, disconnect): LeRobot's SO-101 follower (lazy import: lerobot is needed for nothing
else) or the simulator (envs/sim_robot.py)."""
from __future__ import annotations

import numpy as np


def make_so101_follower(port: str, cameras: dict[str, str | int], robot_id: str | None = None,
                        width: int = 640, height: int = 480, fps: int = 30):
    """LeRobot's SO101Follower in degree units (use_degrees=True: the units the simulator and the
    policies use) with OpenCV cameras {name: index or path}."""
    try:
        from lerobot.cameras.opencv.configuration_opencv import OpenCVCameraConfig
        from lerobot.robots.so101_follower import SO101Follower, SO101FollowerConfig
    except ImportError as err:
        raise ValueError(f"run-arm --robot so101 needs LeRobot (pip install lerobot): {err}") from None
    cams = {name: OpenCVCameraConfig(index_or_path=index, width=width, height=height, fps=fps)
            for name, index in cameras.items()}
    return SO101Follower(SO101FollowerConfig(port=port, id=robot_id, cameras=cams, use_degrees=True))


def make_sim_follower(task: str, camera: str | None, image_size: int, seed: int = 0):
    from envs.sim_robot import SimSO101Follower

    return SimSO101Follower(task, cameras={camera: image_size} if camera else None, seed=seed)


def fit_image(image: np.ndarray, size: int, where: str) -> np.ndarray:
    """(H, W, 3) uint8 camera frame -> (size, size, 3): centre crop to a square, then area resize (OpenCV)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{where}: frame of shape {image.shape}; expected (H, W, 3) RGB")
    if image.shape[:2] == (size, size):
        return image
    h, w = image.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    square = image[top : top + side, left : left + side]
    try:
        import cv2
    except ImportError:
        raise ValueError(f"{where}: frames of {w}x{h} need resizing to {size}x{size}, which needs OpenCV "
                         "(pip install opencv-python; LeRobot installs it)") from None
    return cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA)
