"""The force law's pieces, on the pure functions and the ForceLaw with a tabulated section."""

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, MaterialConfig, load_params
from pipeline.sim.force_law import (
    ForceLaw, fracture_resistance, indentation_stiffness, push_reduction, rate_factor, slice_push_ratio, stick_slip,
)
from pipeline.sim.objects import CrossSection


@pytest.fixture(scope="module")
def sim():
    return load_params(PROJECT_ROOT, profiles=["test"]).sim


def test_fracture_resistance_is_toughness_times_edge_length():
    assert fracture_resistance(0.05, 0.0, 100.0, 400.0) == pytest.approx(5.0)
    # Skin on 4 mm of a 50 mm edge.
    assert fracture_resistance(0.05, 0.004, 100.0, 400.0) == pytest.approx(100 * 0.046 + 400 * 0.004)


def test_push_reduction_and_slice_push_ratio():
    for xi in (0.0, 0.5, 1.0, 3.0):
        assert push_reduction(xi) == pytest.approx(1.0 / (1.0 + xi * xi))
    assert slice_push_ratio(0.02, 0.01, 1e-4, 10.0) == pytest.approx(2.0)
    assert slice_push_ratio(-0.02, 0.01, 1e-4, 10.0) == pytest.approx(2.0)
    assert slice_push_ratio(0.02, 0.0, 1e-4, 1.5) == pytest.approx(1.5)  # capped
    assert slice_push_ratio(0.0, 0.0, 1e-4, 1.5) == 0.0


def test_stick_slip_static_above_kinetic():
    normal, mu_s, mu_k, k = 10.0, 0.6, 0.4, 1000.0
    # Sticking: the spring holds up to mu_s N = 6 N (5.5 mm) ...
    fy, fz, stick, ay, az = stick_slip(0.0055, 0.0, normal, mu_s, mu_k, k, True, 0.0, 0.0)
    assert stick and fy == pytest.approx(-5.5) and fz == 0.0
    # ... beyond it the blade slips and the force drops to mu_k N = 4 N.
    fy, fz, stick, ay, az = stick_slip(0.0065, 0.0, normal, mu_s, mu_k, k, True, 0.0, 0.0)
    assert not stick and fy == pytest.approx(-4.0) and ay == pytest.approx(0.0025)
    # Slipping on: kinetic friction, anchor dragged along.
    fy, fz, stick, ay, az = stick_slip(0.0100, 0.0, normal, mu_s, mu_k, k, False, ay, az)
    assert not stick and fy == pytest.approx(-4.0) and ay == pytest.approx(0.006)
    # Turning back: the spring unloads below mu_k N and the blade sticks again.
    fy, fz, stick, ay, az = stick_slip(0.0090, 0.0, normal, mu_s, mu_k, k, False, ay, az)
    assert stick and fy == pytest.approx(-3.0)
    # No embedded flank, no friction.
    assert stick_slip(0.01, 0.0, 0.0, mu_s, mu_k, k, True, 0.0, 0.0)[:3] == (0.0, 0.0, False)


def test_cross_sections():
    box = CrossSection.build("box", {"width": 0.05, "height": 0.04}, 0.001)
    l_mat, l_skin, a = box.lookup(0.02)
    assert l_mat == pytest.approx(0.05) and l_skin == pytest.approx(0.002)
    assert box.area == pytest.approx(0.05 * 0.04, rel=1e-3)
    cyl = CrossSection.build("cylinder", {"width": 0.04, "height": 0.04}, 0.001)
    assert cyl.lookup(0.02)[0] == pytest.approx(0.04, rel=1e-3)
    assert cyl.area == pytest.approx(np.pi * 0.02 ** 2, rel=1e-3)
    shell = CrossSection.build("shell", {"width": 0.07, "height": 0.07, "wall": 0.006}, 0.001)
    top, mid, bottom = shell.lookup(0.003)[0], shell.lookup(0.035)[0], shell.lookup(0.067)[0]
    assert mid == pytest.approx(0.012, rel=0.02)  # the two side walls only: the hollow
    assert top > 2 * mid and bottom > 2 * mid  # the top wall, then the bottom wall
    with pytest.raises(ValueError, match="shape"):
        CrossSection.build("sphere", {"width": 0.04, "height": 0.04}, 0.001)


def _law(sim, **material):
    m = MaterialConfig(**material)
    section = CrossSection.build("box", {"width": 0.05, "height": 0.04}, m.skin_thickness)
    return ForceLaw(sim, m, section, top_z=0.06, board_z=0.02)


def test_indentation_then_fracture_at_toughness_times_edge(sim):
    law = _law(sim, flesh_toughness=100.0, skin_toughness=100.0, skin_thickness=0.0, stiffness=1e6,
               mu_static=0.0, mu_kinetic=0.0, flank_pressure=0.0, damping=0.0)
    k = indentation_stiffness(1e6 * sim.indent_factor * 0.05, sim.blade_stiffness)
    assert k == pytest.approx(1.0 / (1.0 / (1e6 * sim.indent_factor * 0.05) + 1.0 / sim.blade_stiffness))
    # Elastic: 0.1 mm into the top, no fracture yet (the edge at rest: no rate term).
    _, fz = law(0.0, 0.06 - 0.0001, 0.0, 0.0)
    assert fz == pytest.approx(k * 0.0001) and law.state.front == 0.0
    # Push on: the force saturates at toughness x edge length x the rate factor, the front advances.
    for depth in np.linspace(0.0001, 0.02, 400):
        _, fz = law(0.0, 0.06 - depth, 0.0, -0.002)
    limit = 100.0 * 0.05 * rate_factor(0.002, sim.rate_speed, sim.rate_exponent)
    assert fz == pytest.approx(limit, rel=1e-3)
    assert law.state.front == pytest.approx(0.02 - limit / k, rel=1e-3)


def test_rate_factor():
    assert rate_factor(0.0, 0.002, 0.3) == 1.0 and rate_factor(-0.01, 0.002, 0.3) == 1.0
    assert rate_factor(0.002, 0.002, 0.3) == pytest.approx(2 ** 0.3)
    assert rate_factor(0.02, 0.002, 0.0) == 1.0


def _push_force_at(sim, material, speed, depth=0.02, steps=2000):
    """The edge force after pushing a mid-size box of ``material`` to ``depth`` at ``speed`` (m/s)."""
    law = _law(sim, **material)
    dt = depth / steps
    for i in range(1, steps + 1):
        _, fz = law(0.0, 0.06 - i * dt, 0.0, -speed)
    return fz


def test_cutting_resistance_grows_with_speed(sim):
    """Pushing 10x faster (1 -> 10 mm/s, the recordings' descent range) needs more force, never less."""
    kw = dict(flesh_toughness=100.0, skin_toughness=100.0, skin_thickness=0.0, stiffness=1e6,
              mu_static=0.5, mu_kinetic=0.3, flank_pressure=1000.0, damping=5.0)
    slow, fast = (_push_force_at(sim, kw, v) for v in (0.001, 0.01))
    assert fast > 1.3 * slow


def test_crack_starts_within_a_few_mm_on_every_class():
    """Pushing into each class's mid-size object, the fracture front moves before 3 mm of indentation
    (6 mm for a hollow shell: its thin wall bends first, docs/materials.md)."""
    params = load_params(PROJECT_ROOT)
    for name, cls in params.classes.items():
        size = {k: float(np.mean(getattr(cls.size, k))) for k in ("width", "height", "length", "wall")}
        section = CrossSection.build(cls.shape, size, cls.material.skin_thickness)
        top = 0.02 + section.height
        law = ForceLaw(params.sim, cls.material, section, top_z=top, board_z=0.02, wall=size["wall"])
        depth = 0.0
        while law.state.front <= 0.0 and depth < 0.01:
            depth += 1e-5
            law(0.0, top - depth, 0.0, -0.002)
        bound = 0.006 if cls.shape == "shell" else 0.003
        assert depth < bound, f"{name}: no crack after {depth * 1000:.1f} mm of indentation"


def test_slicing_lowers_the_push_force(sim):
    kw = dict(flesh_toughness=100.0, skin_toughness=100.0, skin_thickness=0.0, stiffness=1e6,
              mu_static=0.0, mu_kinetic=0.0, flank_pressure=0.0, damping=0.0)
    forces = []
    for vy in (0.0, 0.002):  # xi = 0 and xi = 1 (below the cap)
        law = _law(sim, **kw)
        for depth in np.linspace(0.0005, 0.02, 400):
            _, fz = law(0.0, 0.06 - depth, vy, -0.002)
        forces.append(fz)
    assert forces[1] / forces[0] == pytest.approx(0.5, rel=0.02)


def test_flank_friction_grows_with_depth_and_board_stops(sim):
    law = _law(sim, flesh_toughness=1.0, skin_toughness=1.0, skin_thickness=0.0, stiffness=1e6,
               mu_static=0.6, mu_kinetic=0.4, flank_pressure=1000.0, damping=0.0)
    pulls = []
    for depth in (0.01, 0.03):
        law.set_state((depth, False, 0.0, 0.06 - depth, 0.0, 0.0))
        _, fz = law(0.0, 0.06 - depth + 0.005, 0.0, 0.002)  # pulled back up 5 mm: slides
        pulls.append(fz)
    # Kinetic friction mu_k 2 p A (A: the slot the blade is still in) opposes the pull, larger deeper.
    assert pulls[0] == pytest.approx(-0.4 * 2 * 1000 * 0.05 * 0.005, rel=0.02)
    assert pulls[1] < pulls[0] < 0
    board = ForceLaw(sim, MaterialConfig(flank_pressure=0.0), CrossSection.build("box", {"width": 0.05, "height": 0.04}, 0.001),
                     top_z=0.06, board_z=0.02)
    board.set_state((0.04, False, 0.0, 0.0, 0.0, 0.0))
    _, fz = board(0.0, 0.019, 0.0, 0.0)
    assert fz == pytest.approx(sim.board_stiffness * 0.001, rel=0.05)


def _law_from_pieces(law, y, z, vy, vz):
    """The force law composed of its pieces (the form the law had before its pieces were
    written out in ``ForceLaw.__call__``)."""
    from pipeline.sim.force_law import flank_normal_force

    st = law.state
    a = law.alpha
    st.vy += a * (vy - st.vy)
    st.vz += a * (vz - st.vz)
    fy = fz = 0.0
    depth = law.top_z - z
    if depth > 0.0:
        l_mat, l_skin, _ = law.section.lookup(depth)
        delta = depth - st.front
        if delta > 0.0:
            if l_mat <= 0.0:
                st.front = depth
            else:
                if st.front < law.skin_t:
                    l_skin = l_mat
                k = indentation_stiffness(law.k_per_len * l_mat, law.k_blade)
                xi = slice_push_ratio(st.vy, -st.vz, law.v_floor, law.xi_max)
                limit = (fracture_resistance(l_mat, l_skin, law.g_flesh, law.g_skin) * push_reduction(xi)
                         * rate_factor(-st.vz, law.rate_v0, law.rate_n))
                f_el = k * delta
                if f_el > limit:
                    st.front = depth - limit / k
                    f_el = limit
                fz += f_el
        a_cut = law.section.lookup(min(depth, st.front))[2]
        normal = flank_normal_force(a_cut, law.p_flank)
        ffy, ffz, st.sticking, st.anchor_y, st.anchor_z = stick_slip(
            y, z, normal, law.mu_s, law.mu_k, law.k_stick, st.sticking, st.anchor_y, st.anchor_z)
        fy += ffy - law.c_visc * vy
        fz += ffz - law.c_visc * vz
    else:
        st.sticking = False
    pen = law.board_z - z
    if pen > 0.0:
        fb = law.k_board * pen - law.c_board * vz
        if fb > 0.0:
            fz += fb
    return fy, fz


@pytest.mark.parametrize("name", ["cucumber", "pepper", "cheese"])
def test_the_law_equals_its_pieces_bit_for_bit(sim, name):
    params = load_params(PROJECT_ROOT, profiles=["test"])
    cls = params.classes[name]
    size = {k: float(np.mean(getattr(cls.size, k))) for k in ("width", "height", "length", "wall")}
    section = CrossSection.build(cls.shape, size, cls.material.skin_thickness)
    top, board = 0.03 + section.height, 0.03
    fast, slow = (ForceLaw(sim, cls.material, section, top, board, wall=size["wall"]) for _ in range(2))
    rng = np.random.default_rng(0)
    z, y, vz = top + 0.002, 0.0, -0.01
    for i in range(3000):  # a sawing descent through the object onto the board, with stops and reversals
        if i % 50 == 0:
            vz = float(rng.choice([-0.02, -0.005, 0.0, 0.003]))
        vy = 0.05 * float(np.sin(i / 40.0))
        y, z = y + vy * 0.0025, z + vz * 0.0025
        assert fast(y, z, vy, vz) == _law_from_pieces(slow, y, z, vy, vz)
        assert fast.get_state() == slow.get_state()
