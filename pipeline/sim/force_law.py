"""The knife-object force law (DESIGN §4): what pybullet does not simulate natively.

Applied to the knife link each physics step.  Given the knife edge's position and velocity
in the cutting plane (world Y along the blade, Z up) it returns the force the object and
the board exert on the knife.  The effects, each a small pure function below:

* **elastic indentation** before fracture: the edge sinks ``delta`` below the fracture
  front and the material pushes back with ``k delta``: the wedge's contact stiffness
  ``k_c = E * kappa * L_mat`` (``E`` = ``material.stiffness``, ``kappa`` = ``sim.indent_factor``
  of order one for a wedge pressed into a half-space; for a hollow ``shell`` scaled by
  ``(wall / half height)^2``, a thin wall bends before it breaks) in series with the
  compliance of the blade, wrist sensor and arm ``sim.blade_stiffness`` ``k_b``:
  ``k = k_c k_b / (k_c + k_b)``.  A crack therefore starts after ~``G / (E kappa)`` +
  ``F / k_b`` of travel: a few mm at most on every class;
* a **fracture front** that advances once that push exceeds the fracture resistance
  ``R = G_flesh (L_mat - L_skin) + G_skin L_skin`` (toughness x engaged edge length; the
  engaged length is the cross-section's chord at the edge's depth), **rate dependent**:
  ``R(v) = R0 (1 + v / v0)^n`` with ``v`` the crack (downward edge) speed, ``v0`` =
  ``sim.rate_speed`` and ``n`` = ``sim.rate_exponent`` (food cutting forces grow with the
  cutting speed), so a fast push is not cheaper than a slow one;
* a **skin** of higher toughness: until the front has passed ``skin_thickness`` the whole
  engaged edge presses on intact skin (the puncture peak); a shell's wall is cut twice;
* the **slice/push** reduction: with ``xi = |v_slice| / |v_push|`` the push needed to
  fracture is ``R / (1 + xi^2)`` (Atkins et al. 2004); ``xi`` is taken from the edge's
  velocity low-passed over ``sim.slice_filter_s`` and capped at ``sim.xi_max`` because a
  real edge is neither frictionless nor perfectly sharp;
* **Coulomb flank friction** with normal force ``N = 2 p_f A_cut`` (the flank pressure on
  both faces of the slot, growing with the embedded depth), an elasto-plastic stick-slip
  model (a stick spring capped at ``mu_s N``, then ``mu_k N`` opposing the path), so
  sawing has to break static friction and its friction mostly acts along Y;
* **viscous** flesh resistance ``-c v`` while embedded;
* the **board**: a stiff spring-damper below ``board_z``.

Everything runs on plain Python floats (no numpy in the per-step path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

from pipeline.config import MaterialConfig, SimConfig
from pipeline.sim.objects import CrossSection


# ----------------------------------------------------------------------------- pieces
def fracture_resistance(l_mat: float, l_skin: float, g_flesh: float, g_skin: float) -> float:
    """Push force (N) to advance the fracture front: toughness x engaged edge length."""
    return g_flesh * (l_mat - l_skin) + g_skin * l_skin


def rate_factor(v_crack: float, v0: float, n: float) -> float:
    """Rate dependence of the fracture resistance: ``(1 + v / v0)^n`` for the crack speed
    ``v`` >= 0 (m/s); 1 for a standing or retreating edge."""
    return (1.0 + v_crack / v0) ** n if v_crack > 0.0 else 1.0


def indentation_stiffness(k_contact: float, k_blade: float) -> float:
    """The wedge's contact stiffness in series with the blade/arm compliance (N/m)."""
    return k_contact * k_blade / (k_contact + k_blade) if k_contact > 0.0 else 0.0


def push_reduction(xi: float) -> float:
    """Factor on the push force needed to fracture when slicing: ``1 / (1 + xi^2)``."""
    return 1.0 / (1.0 + xi * xi)


def slice_push_ratio(v_slice: float, v_push: float, v_floor: float, xi_max: float) -> float:
    """``xi = |v_slice| / |v_push|``; ``v_push`` is the downward speed (floored at
    ``v_floor`` so a blade held still while sawing gives the capped value), capped at ``xi_max``."""
    xi = abs(v_slice) / max(v_push, v_floor)
    return xi if xi < xi_max else xi_max


def flank_normal_force(a_cut: float, flank_pressure: float) -> float:
    """Normal force (N) on both flanks of the slot of material area ``a_cut`` (m^2)."""
    return 2.0 * flank_pressure * a_cut


def stick_slip(
    y: float, z: float, normal: float, mu_s: float, mu_k: float, k_stick: float,
    sticking: bool, anchor_y: float, anchor_z: float,
) -> Tuple[float, float, bool, float, float]:
    """One step of the elasto-plastic Coulomb friction on the flanks (in the Y-Z plane).

    The flanks hold the blade with a spring ``-k_stick (p - anchor)``.  Sticking, the spring
    may reach ``mu_s N``; beyond it the blade slips and the force drops to ``mu_k N``, the
    anchor dragged behind the blade (so the friction opposes the path's direction).  When
    the spring force falls below ``mu_k N`` (the blade stopped or turned) it sticks again.
    The force depends on displacement, not on velocity, so the velocity-controlled loop
    sees a spring, never an infinitely stiff regularized Coulomb law.
    Returns ``(f_y, f_z, sticking, anchor_y, anchor_z)``.
    """
    if normal <= 0.0:
        return 0.0, 0.0, False, y, z
    dy, dz = y - anchor_y, z - anchor_z
    f = k_stick * math.sqrt(dy * dy + dz * dz)
    kinetic = mu_k * normal
    limit = mu_s * normal if sticking else kinetic
    if f > limit:
        # Slipping: the anchor follows at the distance where the spring gives mu_k N.
        scale = kinetic / f
        dy, dz = dy * scale, dz * scale
        return -k_stick * dy, -k_stick * dz, False, y - dy, z - dz
    if not sticking and f < kinetic * (1.0 - 1e-6):
        sticking = True
    return -k_stick * dy, -k_stick * dz, sticking, anchor_y, anchor_z


# ----------------------------------------------------------------------------- the law
@dataclass
class ForceLawState:
    front: float = 0.0  # depth of the fracture front below the object's top (m)
    sticking: bool = False
    anchor_y: float = 0.0
    anchor_z: float = 0.0
    vy: float = 0.0  # low-passed edge velocity, for the slice/push ratio
    vz: float = 0.0


class ForceLaw:
    """The force law for one object: geometry, material and the mutable cutting state."""

    def __init__(self, sim: SimConfig, material: MaterialConfig, section: CrossSection,
                 top_z: float, board_z: float, wall: float = 0.0) -> None:
        m = material
        self.section = section
        self.top_z = float(top_z)
        self.board_z = float(board_z)
        self.g_flesh, self.g_skin = float(m.flesh_toughness), float(m.skin_toughness)
        self.skin_t = float(m.skin_thickness)
        kappa = float(sim.indent_factor)
        if section.shape == "shell":
            kappa *= (wall / (0.5 * section.height)) ** 2
        self.k_per_len = float(m.stiffness) * kappa  # N/m per m of engaged edge
        self.k_blade = float(sim.blade_stiffness)
        self.rate_v0, self.rate_n = float(sim.rate_speed), float(sim.rate_exponent)
        self.mu_s, self.mu_k = float(m.mu_static), float(m.mu_kinetic)
        self.p_flank = float(m.flank_pressure)
        self.c_visc = float(m.damping)
        self.k_stick = float(sim.stick_stiffness)
        # xi follows the blade's path over ~slice_filter_s, not its instantaneous velocity
        # (which would make the fracture threshold an infinitely stiff function of v).
        self.alpha = min(1.0, 1.0 / (float(sim.slice_filter_s) * float(sim.control_hz) * int(sim.substeps)))
        self.v_floor = float(sim.push_speed_floor)
        self.xi_max = float(sim.xi_max)
        self.k_board = float(sim.board_stiffness)
        self.c_board = float(sim.board_damping)
        self.state = ForceLawState()

    def get_state(self) -> tuple:
        s = self.state
        return (s.front, s.sticking, s.anchor_y, s.anchor_z, s.vy, s.vz)

    def set_state(self, token: tuple) -> None:
        self.state = ForceLawState(*token)

    def __call__(self, y: float, z: float, vy: float, vz: float) -> Tuple[float, float]:
        """Force ``(f_y, f_z)`` (N, world) on the knife edge at ``(y, z)`` moving at ``(vy, vz)``.

        The one-line pieces above (:func:`indentation_stiffness`, :func:`slice_push_ratio`,
        :func:`fracture_resistance`, :func:`push_reduction`, :func:`rate_factor`,
        :func:`flank_normal_force`) are written out here, the same expressions in the same
        order (it runs twice per control step; ``tests/test_sim_force_law.py`` checks it
        against their composition bit for bit)."""
        st = self.state
        a = self.alpha
        st.vy += a * (vy - st.vy)
        st.vz += a * (vz - st.vz)
        fy = fz = 0.0
        depth = self.top_z - z
        if depth > 0.0:
            section = self.section
            l_mat, l_skin, _ = section.lookup(depth)
            front = st.front
            delta = depth - front
            if delta > 0.0:
                if l_mat <= 0.0:
                    st.front = front = depth  # nothing under the edge (a shell's hollow, below the object)
                else:
                    if front < self.skin_t:
                        l_skin = l_mat  # the intact skin is draped over the whole engaged edge
                    k_c, k_b = self.k_per_len * l_mat, self.k_blade
                    k = k_c * k_b / (k_c + k_b) if k_c > 0.0 else 0.0  # indentation_stiffness
                    svz = st.vz
                    xi = abs(st.vy) / max(-svz, self.v_floor)  # slice_push_ratio
                    xi_max = self.xi_max
                    if not xi < xi_max:
                        xi = xi_max
                    v_crack = -svz
                    limit = ((self.g_flesh * (l_mat - l_skin) + self.g_skin * l_skin) * (1.0 / (1.0 + xi * xi))
                             * ((1.0 + v_crack / self.rate_v0) ** self.rate_n if v_crack > 0.0 else 1.0))
                    f_el = k * delta
                    if f_el > limit:  # the front advances so the edge force stays at the threshold
                        st.front = front = depth - limit / k
                        f_el = limit
                    fz += f_el
            a_cut = section.lookup(front if front < depth else depth)[2]  # min(depth, front)
            normal = 2.0 * self.p_flank * a_cut  # flank_normal_force
            ffy, ffz, st.sticking, st.anchor_y, st.anchor_z = stick_slip(
                y, z, normal, self.mu_s, self.mu_k, self.k_stick, st.sticking, st.anchor_y, st.anchor_z)
            c = self.c_visc
            fy += ffy - c * vy
            fz += ffz - c * vz
        else:
            st.sticking = False
        pen = self.board_z - z
        if pen > 0.0:
            fb = self.k_board * pen - self.c_board * vz
            if fb > 0.0:
                fz += fb
        return fy, fz
