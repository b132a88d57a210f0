"""The knife: a blade link on a fixed, force/torque-sensed joint under the Panda's hand.

Knife link frame: origin at the middle of the cutting edge, ``+y`` along the blade (the
sawing axis), ``+z`` from the back of the blade towards the edge (world -Z when cutting).
The blade spans ``y in [-L/2, L/2]``, ``z in [-h, 0]``; a short tang joins it to the
hand, held between the (locked) fingers.  The knife has no collision shape: its contact
with the object and the board is the force law's.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.config import SimConfig

BLADE_THICKNESS = 0.002  # m
TANG_LENGTH = 0.03  # m, from the grasp point to the blade's back
GRASP_OFFSET = 0.105  # m, panda_hand frame to the point between the fingertips
KNIFE_LINK = "knife"
KNIFE_JOINT = "knife_ft_joint"

# Orientation held while cutting: knife x = world -X, y = world +Y, z = world -Z
# (a half turn about world Y), as an (x, y, z, w) quaternion.
CUTTING_ORIENTATION = (0.0, 1.0, 0.0, 0.0)


@dataclass(frozen=True)
class KnifeGeometry:
    length: float
    height: float
    mass: float

    @classmethod
    def from_sim(cls, sim: SimConfig) -> "KnifeGeometry":
        return cls(float(sim.knife_length), float(sim.knife_height), float(sim.knife_mass))

    @property
    def com_from_edge(self) -> tuple[float, float, float]:
        """The blade's centre of mass in the knife link frame (m)."""
        return (0.0, 0.0, -0.5 * self.height)

    def urdf(self, parent: str = "panda_hand") -> str:
        """URDF of the knife link and its fixed joint to ``parent``."""
        L, h, m, t = self.length, self.height, self.mass, BLADE_THICKNESS
        # Box inertia of the blade about its centre.
        ixx = m * (L * L + h * h) / 12.0
        iyy = m * (t * t + h * h) / 12.0
        izz = m * (t * t + L * L) / 12.0
        edge = GRASP_OFFSET + TANG_LENGTH + h
        return f"""
  <link name="{KNIFE_LINK}">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 {-0.5 * h}"/>
      <mass value="{m}"/>
      <inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 {-0.5 * h}"/>
      <geometry><box size="{t} {L} {h}"/></geometry>
      <material name="steel"><color rgba="0.75 0.75 0.8 1"/></material>
    </visual>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 {-h - 0.5 * TANG_LENGTH}"/>
      <geometry><box size="0.012 0.02 {TANG_LENGTH}"/></geometry>
      <material name="handle"><color rgba="0.2 0.15 0.1 1"/></material>
    </visual>
  </link>
  <joint name="{KNIFE_JOINT}" type="fixed">
    <parent link="{parent}"/>
    <child link="{KNIFE_LINK}"/>
    <origin rpy="0 0 0" xyz="0 0 {edge}"/>
  </joint>
"""
