"""The static scene: a pybullet client, the table and the cutting board.

World frame: Z up, the Panda's base at the origin on the table top (z = 0).  The board
lies on the table under the knife's start (``sim.knife_x``, ``sim.knife_y``); its top is
``board_z``.  Gravity is off in the solver because the real arm compensates its own
links' weight; the knife's weight is applied explicitly (see :mod:`pipeline.sim.env`), so
the motors and the wrist sensor still carry it.  Table and board are visual only: the
board stops the blade through the force law's stiff board law.
"""

from __future__ import annotations

from dataclasses import dataclass

import pybullet as pb

from pipeline.config import SimConfig

TABLE_SIZE = (1.2, 1.0, 0.04)  # m (x, y, thickness)
BOARD_SIZE = (0.25, 0.32)  # m (x, y)


@dataclass
class World:
    client: int
    board_z: float
    gui: bool

    @classmethod
    def create(cls, sim: SimConfig, gui: bool = False) -> "World":
        client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if client < 0:
            raise RuntimeError("sim: could not connect to pybullet (is a display available for --gui?)")
        dt = 1.0 / (float(sim.control_hz) * int(sim.substeps))
        pb.setTimeStep(dt, physicsClientId=client)
        pb.setGravity(0.0, 0.0, 0.0, physicsClientId=client)
        pb.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=client)
        if gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=client)
            pb.resetDebugVisualizerCamera(0.5, 60, -25, [sim.knife_x, sim.knife_y, 0.05], physicsClientId=client)
        tx, ty, tt = TABLE_SIZE
        table = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[tx / 2, ty / 2, tt / 2],
                                     rgbaColor=[0.55, 0.45, 0.35, 1], physicsClientId=client)
        pb.createMultiBody(0.0, baseVisualShapeIndex=table, basePosition=[0.35, 0.0, -tt / 2], physicsClientId=client)
        bt = float(sim.board_thickness)
        board = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[BOARD_SIZE[0] / 2, BOARD_SIZE[1] / 2, bt / 2],
                                     rgbaColor=[0.8, 0.65, 0.4, 1], physicsClientId=client)
        pb.createMultiBody(0.0, baseVisualShapeIndex=board, basePosition=[sim.knife_x, sim.knife_y, bt / 2],
                           physicsClientId=client)
        return cls(client, bt, gui)

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)
