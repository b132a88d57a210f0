"""Object cross-sections in the cutting (Y-Z) plane and their pybullet bodies.

The knife cuts a class's object along the blade plane (world Y-Z).  What the force law
needs from the shape is, as a function of the depth ``s`` below the object's top:

* ``L_mat(s)``  the edge length in contact with material at depth ``s`` (m),
* ``L_skin(s)`` the part of it that lies in the skin/peel (m),
* ``A_cut(s)``  the material area of the slot above depth ``s`` (m^2), which the blade's
  flanks are pressed against (friction grows with it).

Shapes (``ClassConfig.shape``): ``cylinder`` an ellipse of ``width`` x ``height``;
``box`` a rectangle; ``shell`` a hollow ellipse with wall ``wall`` (pepper: the blade cuts
the top wall, crosses the hollow, then cuts the bottom wall).  The skin is the outer layer
of ``material.skin_thickness``.  The profiles are tabulated once per trial on a fine depth
grid (plain Python lists) so the per-step lookup is a few float operations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Sequence

import numpy as np

from pipeline.config import ClassConfig, SizeConfig

SHAPES = ("cylinder", "box", "shell")
SIZE_KEYS = ("width", "height", "length", "wall")
GRID = 400  # depth samples over the object's height


def sample_size(cls: ClassConfig, rng: np.random.Generator) -> Dict[str, float]:
    """One object's size, uniform in the class's ranges (``size.width`` etc., m)."""
    s: SizeConfig = cls.size
    return {k: float(rng.uniform(*getattr(s, k))) for k in SIZE_KEYS}


def _ellipse_chord(s: np.ndarray, height: float, a: float, b: float) -> np.ndarray:
    """Chord along Y of an ellipse with semi-axes (a along Y, b along Z), centred at mid-height
    of an object of ``height``; ``s`` is the depth below the object's top."""
    if a <= 0 or b <= 0:
        return np.zeros_like(s)
    zc = (s - 0.5 * height) / b  # normalized offset from the ellipse centre
    return np.where(np.abs(zc) < 1.0, 2.0 * a * np.sqrt(np.clip(1.0 - zc * zc, 0.0, None)), 0.0)


def _box_chord(s: np.ndarray, height: float, width: float, inset: float) -> np.ndarray:
    """Width of the box shrunk by ``inset`` on every side, at depth ``s``."""
    inside = (s >= inset) & (s <= height - inset)
    return np.where(inside, max(width - 2.0 * inset, 0.0), 0.0)


@dataclass
class CrossSection:
    """Tabulated cutting profile of one object (see module docstring)."""

    shape: str
    width: float
    height: float
    ds: float
    l_mat: List[float]
    l_skin: List[float]
    a_cut: List[float]

    @classmethod
    def build(cls, shape: str, size: Dict[str, float], skin_thickness: float) -> "CrossSection":
        if shape not in SHAPES:
            raise ValueError(f"shape: '{shape}' is not one of {', '.join(SHAPES)}")
        missing = [k for k in ("width", "height") if k not in size]
        if missing or (shape == "shell" and "wall" not in size):
            raise ValueError(f"size: missing {missing or ['wall']} for shape '{shape}'")
        w, h = float(size["width"]), float(size["height"])
        if w <= 0 or h <= 0:
            raise ValueError(f"size: width and height must be > 0, got {w}, {h}")
        s = np.linspace(0.0, h, GRID + 1)
        t = float(skin_thickness)
        if shape == "box":
            outer = _box_chord(s, h, w, 0.0)
            inner = _box_chord(s, h, w, t)
            hollow = np.zeros_like(s)
        else:
            a, b = 0.5 * w, 0.5 * h
            outer = _ellipse_chord(s, h, a, b)
            inner = _ellipse_chord(s, h, a - t, b - t)
            wall = float(size.get("wall", 0.0))
            if shape == "shell":
                if not 0 < wall < min(a, b):
                    raise ValueError(f"size.wall: {wall} m must be in (0, {min(a, b)}) for a shell")
                hollow = _ellipse_chord(s, h, a - wall, b - wall)
            else:
                hollow = np.zeros_like(s)
        l_mat = np.clip(outer - hollow, 0.0, None)
        l_skin = np.clip(np.minimum(outer - inner, l_mat), 0.0, None)
        # Slot area above depth s: cumulative trapezoid of the material chord.
        a_cut = np.concatenate([[0.0], np.cumsum(0.5 * (l_mat[1:] + l_mat[:-1]) * np.diff(s))])
        return cls(shape, w, h, h / GRID, l_mat.tolist(), l_skin.tolist(), a_cut.tolist())

    def lookup(self, depth: float) -> tuple[float, float, float]:
        """``(L_mat, L_skin, A_cut)`` at ``depth`` below the top (linear interpolation; 0 above
        the top, the full slot below the bottom)."""
        if depth <= 0.0:
            return 0.0, 0.0, 0.0
        x = depth / self.ds
        i = int(x)
        if i >= GRID:
            return 0.0, 0.0, self.a_cut[GRID]
        f = x - i
        lm, ls, ac = self.l_mat, self.l_skin, self.a_cut
        return (lm[i] + f * (lm[i + 1] - lm[i]), ls[i] + f * (ls[i + 1] - ls[i]), ac[i] + f * (ac[i + 1] - ac[i]))

    @property
    def area(self) -> float:
        return self.a_cut[GRID]


# ----------------------------------------------------------------------------- bodies
_COLORS = {"cylinder": (0.35, 0.6, 0.25, 1.0), "box": (0.9, 0.8, 0.5, 1.0), "shell": (0.85, 0.15, 0.1, 1.0)}


def _prism_mesh(width: float, height: float, length: float, n: int = 24) -> tuple[list, list]:
    """Vertices and triangle indices of an elliptical prism along X (cross-section in Y-Z)."""
    verts: list = []
    for x in (-0.5 * length, 0.5 * length):
        verts.append([x, 0.0, 0.0])
        for k in range(n):
            ang = 2.0 * math.pi * k / n
            verts.append([x, 0.5 * width * math.cos(ang), 0.5 * height * math.sin(ang)])
    idx: list = []
    m = n + 1
    for k in range(n):
        a, b = 1 + k, 1 + (k + 1) % n
        idx += [0, b, a, m, m + a, m + b]  # the two end caps
        idx += [a, b, m + b, a, m + b, m + a]  # the side
    return verts, idx


def create_object_body(client: int, shape: str, size: Dict[str, float], center: Sequence[float]) -> int:
    """A static, visual-only body of the object at ``center`` (its cross-section's centre).

    The knife interacts with the object through the force law only, so the body has no
    collision shape; it exists for the GUI and the rendered GIFs.
    """
    import pybullet as pb

    w, h, l = float(size["width"]), float(size["height"]), float(size["length"])
    color = _COLORS.get(shape, (0.6, 0.6, 0.6, 1.0))
    if shape == "box":
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[0.5 * l, 0.5 * w, 0.5 * h], rgbaColor=color,
                                   physicsClientId=client)
    else:
        verts, idx = _prism_mesh(w, h, l)
        vis = pb.createVisualShape(pb.GEOM_MESH, vertices=verts, indices=idx, rgbaColor=color,
                                   physicsClientId=client)
    return pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, basePosition=list(center),
                              physicsClientId=client)
