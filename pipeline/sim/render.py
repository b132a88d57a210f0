"""Animated GIFs of a trial from pybullet's CPU renderer (``ER_TINY_RENDERER``, no display)."""

from __future__ import annotations

from pathlib import Path
from typing import List

import numpy as np
import pybullet as pb

WIDTH, HEIGHT = 320, 240


class GifRecorder:
    """Grabs a frame every ``every_s`` of simulated time; ``save`` writes the GIF (Pillow)."""

    def __init__(self, client: int, target: tuple, every_s: float = 0.1) -> None:
        self.client = client
        self.every_s = float(every_s)
        self.next_t = 0.0
        self.frames: List[np.ndarray] = []
        self.view = pb.computeViewMatrixFromYawPitchRoll(list(target), 0.45, 50.0, -20.0, 0.0, 2)
        self.proj = pb.computeProjectionMatrixFOV(50.0, WIDTH / HEIGHT, 0.01, 3.0)

    def maybe_grab(self, t: float) -> None:
        if t + 1e-9 >= self.next_t:
            self.next_t += self.every_s
            _, _, rgba, _, _ = pb.getCameraImage(WIDTH, HEIGHT, self.view, self.proj,
                                                 renderer=pb.ER_TINY_RENDERER, physicsClientId=self.client)
            self.frames.append(np.reshape(np.asarray(rgba, dtype=np.uint8), (HEIGHT, WIDTH, 4))[:, :, :3])

    def save(self, path: Path | str) -> Path:
        from PIL import Image

        if not self.frames:
            raise ValueError("render: no frames were grabbed")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(f) for f in self.frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(self.every_s * 1000), loop=0)
        return path
