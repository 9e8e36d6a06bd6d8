"""Validation of the finger's tet-FEM stiffness reference (``cgraph_envs.rod_manipulator.calibration``).

The reference must be right before a rod is calibrated against it: the mesh must be conforming and carry the right
volume, a uniform cylinder must bend as Timoshenko beam theory says, the finger's answer must not depend on the mesh
(measured against a finer one), on the load direction (symmetry) or on the load size (linearity).
"""

from __future__ import annotations

import numpy as np
import pytest
from cgraph_envs.rod_manipulator import calibration as fem

CYLINDER_RADIUS = 10.0
CYLINDER_LENGTH = 120.0
# Small enough for a few seconds a solve, fine enough (10-node tets) that symmetry and units checks mean something.
COARSE = fem.MeshResolution(n_rings=2, n_sectors=8, layer_height=8.0, refined_layer_height=1.0)


def _cylinder_mesh(resolution: fem.MeshResolution) -> fem.TetMesh:
    return fem.revolved_tet_mesh(
        lambda z: np.full_like(z, CYLINDER_RADIUS),
        np.array([-CYLINDER_LENGTH, 0.0]),
        resolution=resolution,
        refine_z=(0.0,),
    )


def test_finger_mesh_is_conforming():
    """Every triangle of the finger mesh is shared by two tets, or lies on the outer surface of the solid."""
    mesh = fem.finger_mesh(fem.MeshResolution(n_rings=2, n_sectors=8, layer_height=6.0, order=1))
    faces = np.sort(mesh.elements[:, fem.TET_FACES[1]].reshape(-1, 3), axis=1)
    unique_faces, counts = np.unique(faces, axis=0, return_counts=True)
    assert counts.max() == 2
    x, y, z = mesh.nodes.T
    radius = np.hypot(x, y)
    on_surface = (
        (np.abs(radius - fem.finger_radius(z)) < 1e-9)
        | (np.abs(z) < 1e-9)
        | (np.abs(z - fem.TIP_Z) < 1e-9)
        | (np.abs(z - fem.FLANGE_BOTTOM) < 1e-9) & (radius >= 10.0 - 1e-9)
        | (np.abs(radius - fem.FLANGE_RADIUS) < 1e-9)
    )
    assert on_surface[unique_faces[counts == 1]].all()


def test_finger_volume_matches_profile():
    """The curved 10-node mesh holds the profile's volume (flange, cylinders, three 4 mm frusta) to 3e-4."""
    frustum = np.pi * 4.0 / 3.0 * (10.0**2 + 10.0 * 6.0 + 6.0**2)
    exact = np.pi * 13.0**2 * 3.0 + np.pi * 10.0**2 * (53.0 + 52.0) + 3.0 * frustum
    assert fem.mesh_volume(fem.finger_mesh(fem.PRODUCTION)) == pytest.approx(exact, rel=3e-4)


def test_rigid_group_moves_rigidly():
    """The reduction matrix turns a group's (U, theta) into u = U + theta x (X - X_ref) at every group node."""
    nodes = np.random.default_rng(0).normal(size=(5, 3))
    reference = np.array([0.1, -0.2, 0.3])
    group = fem.RigidGroup(np.array([1, 3, 4]), reference, rotation_free=True)
    reduction, (group_dofs,) = fem.reduction_matrix(nodes, np.array([2]), [group])
    translation, rotation = np.array([1.0, 2.0, 3.0]), np.array([0.01, -0.02, 0.03])
    reduced = np.zeros(reduction.shape[1])
    reduced[group_dofs] = np.concatenate([translation, rotation])
    displacement = (reduction @ reduced).reshape(-1, 3)
    expected = translation + np.cross(rotation, nodes[group.nodes] - reference)
    np.testing.assert_allclose(displacement[group.nodes], expected, rtol=1e-12)
    np.testing.assert_array_equal(displacement[[0, 2]], 0.0)


def test_cylinder_cantilever_matches_timoshenko():
    """A clamped r 10, L 120 cylinder under a tip shear load deflects as Timoshenko theory predicts, within 2 %."""
    mesh = _cylinder_mesh(fem.PRODUCTION)
    compliance = fem.tip_traction_compliance(mesh, clamp_z=0.0, tip_z=-CYLINDER_LENGTH, direction=[0.0, 1.0, 0.0])
    second_moment = np.pi * CYLINDER_RADIUS**4 / 4.0
    area = np.pi * CYLINDER_RADIUS**2
    shear_modulus = fem.YOUNGS_MODULUS / (2.0 * (1.0 + fem.POISSON_RATIO))
    kappa = 6.0 * (1.0 + fem.POISSON_RATIO) / (7.0 + 6.0 * fem.POISSON_RATIO)
    timoshenko = CYLINDER_LENGTH**3 / (3.0 * fem.YOUNGS_MODULUS * second_moment) + CYLINDER_LENGTH / (
        kappa * shear_modulus * area
    )
    assert compliance == pytest.approx(timoshenko * fem.MILLINEWTONS_PER_NEWTON, rel=0.02)


def test_beam_theory_guided_segment_closed_form():
    """The beam-theory helper gives L^3 / (12 EI) for the uniform proximal segment (z -51 to -3) held at both ends."""
    bending_stiffness = fem.YOUNGS_MODULUS * np.pi * 10.0**4 / 4.0
    expected = 48.0**3 / (12.0 * bending_stiffness) * fem.MILLINEWTONS_PER_NEWTON
    assert fem.beam_theory_compliance("guided_mid_proximal") == pytest.approx(expected, rel=1e-10)


def test_finger_symmetry():
    """A tip force along +x and along +y give the same compliance within 0.5 % (the solid is axisymmetric)."""
    along_y = fem.case_compliance("clamped_tip_force", COARSE)
    along_x = fem.case_compliance("clamped_tip_force_x", COARSE)
    assert along_x == pytest.approx(along_y, rel=0.005)


def test_finger_linearity():
    """Doubling the tip force doubles the tip deflection (the static solve has no load-dependent term)."""
    deflection = fem.case_compliance("clamped_tip_force", COARSE, force=fem.TIP_FORCE) * fem.TIP_FORCE
    doubled = fem.case_compliance("clamped_tip_force", COARSE, force=2.0 * fem.TIP_FORCE) * 2.0 * fem.TIP_FORCE
    assert doubled == pytest.approx(2.0 * deflection, rel=1e-9)


def test_finger_gravity_stretch_units():
    """The 0.1 kg finger hanging from its flange stretches by about 0.06 mm, within 10 % of bar theory."""
    weight = fem.FINGER_MASS * fem.GRAVITY / fem.MILLINEWTONS_PER_NEWTON  # [N]
    stretch = fem.case_compliance("clamped_gravity", COARSE) * weight
    assert 0.05 < stretch < 0.08
    assert stretch == pytest.approx(fem.beam_theory_compliance("clamped_gravity") * weight, rel=0.1)


@pytest.mark.heavy
def test_finger_mesh_convergence():
    """The finger's clamped tip compliance changes by under 1 % from the production mesh to the fine one."""
    production = fem.reference_tip_compliance("clamped_tip_force")
    fine = fem.case_compliance("clamped_tip_force", fem.FINE)
    assert production == pytest.approx(fine, rel=0.01)


@pytest.mark.heavy
def test_stored_production_compliances_are_the_solvers():
    """The production values the calibration test reads are what the FEM computes (to their four digits)."""
    for case, stored in fem.PRODUCTION_COMPLIANCE.items():
        assert fem.reference_tip_compliance(case) == pytest.approx(stored, rel=2e-4), case
