"""Tet-FEM ground truth for the bending stiffness of the RodManipulator finger.

It solves the finger's solid of revolution as a small-strain linear-elastic continuum, under load cases a Newton rod
can reproduce exactly, so that the rod's stiffness is calibrated against a number rather than a formula (why, and the
mesh and accuracy findings: docs/envs/rod_manipulator.md#calibration).

Geometry (mm, z up, axis at x = y = 0). The finger hangs from z = 0 to z = -120 and its radius r(z) is:
a base flange of radius 13 for z in [-3, 0]; radius 10 down to z = -56; a linear taper to a neck of radius 6 at z = -60
and back to 10 at z = -64; radius 10 down to z = -116; a linear taper to a flat tip face of radius 6 at z = -120. The
inactive ring cavity of the original finger is not modelled (the solid is full).

Material and units: mm, kg, s. E = 3000 kg/(mm s^2) (3 MPa), nu = 0.3, so the force unit kg mm/s^2 is 1 mN.
Compliances are reported in mm/N. The finger's 0.1 kg is spread with uniform density over the solid.

Mesh (:func:`revolved_tet_mesh`): a polar cross-section (a centre node, ``n_rings`` rings, ``n_sectors`` sectors, ring
radii scaled by r(z)) extruded through layers whose levels include every profile knot and every face of the rigid
node boxes; each prism is split into three tetrahedra by the smallest-global-index rule; order 2 adds curved mid-edge
nodes; the layers shrink to ``refined_layer_height`` at the strain singularities and the rings are packed toward the
surface (``ring_grading``).

FEM (:func:`stiffness_matrix`): isotropic linear elasticity on 4-node or 10-node isoparametric tetrahedra, the
4-point Gauss rule, COO assembly into scipy.sparse (the ground truth uses 10-node tetrahedra). Dirichlet and rigid-group
conditions are eliminated through a sparse reduction matrix T (u = T q); T^T K T is factorised once per constraint
set by SuperLU.

Constraints, as in the environment:

- base: every node with z >= -3 (the flange, which the environment moves rigidly) is fixed;
- tip group: the nodes in the box |x|, |y| <= 6, z in [-121, -111] move as one rigid body, whose reference point is the
  centre of the tip face (0, 0, -120); loads act there and its displacement is the tip deflection. The whole tip face
  (radius 6) lies in that box, so its centroid moves with the group;
- mid group: the nodes in the box |x|, |y| <= 6, z in [-61, -51] (the core around the neck) move as one rigid body
  whose rotation is held at zero ("guided": the environment imposes this section's orientation, its position floats);
  its reference point is (0, 0, -55).

Load cases (:data:`LOAD_CASES`, values from :func:`reference_tip_compliance`, in mm/N):

- ``clamped_tip_force`` (a): base fixed, tip group rigid and free, 0.1 N along +y at the tip centre; tip deflection
  along +y per newton.
- ``clamped_tip_force_x`` (b): the same along +x; equals (a) by symmetry (a check of the mesh).
- ``clamped_tip_face_traction``: base fixed, no tip group, 0.1 N along +y spread uniformly over the tip face; the
  face-mean deflection per newton. The beam-theory-like variant: no rigid tip zone.
- ``guided_mid_distal`` (c): base fixed, mid group guided, tip group rigid and free, 0.1 N along +y at the tip centre;
  (tip - mid) deflection per newton, i.e. the distal segment as a cantilever built in at the mid group.
- ``guided_mid_proximal`` (c, same solve): mid-group deflection per newton, i.e. the proximal segment as a
  clamped-guided beam under the lateral force.
- ``guided_mid_tip_distal``: as (c) with the tip group's rotation also held (both section orientations imposed, as
  the environment drives the finger); (tip - mid) deflection per newton.
- ``clamped_tip_axial``: base fixed, tip group rigid, 0.1 N along -z at the tip centre; the tip's descent per newton.
- ``clamped_gravity`` (d): base fixed, tip group rigid, the 0.1 kg weight as a uniform body force along -z; the tip's
  descent per newton of weight (times 0.981 N gives the gravity stretch in mm, 0.063 mm).

:func:`beam_theory_compliance` gives the Euler-Bernoulli (and, with shear, Timoshenko) value of each case from the
same radius profile, with the rigid group zones (z in [-120, -111] and [-61, -51]) taken as rigid, so the ratio
FEM / beam theory is the correction a rod built from per-section EI needs.

Run ``python -m cgraph_envs.rod_manipulator.calibration`` (add ``--convergence`` for the mesh study) to print the
table; the tests are ``tests/envs/test_rod_manipulator_fem_reference.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "FINE",
    "LOAD_CASES",
    "PRODUCTION",
    "ConstrainedSystem",
    "FingerModel",
    "LoadCase",
    "MeshResolution",
    "RigidGroup",
    "TetMesh",
    "beam_theory_compliance",
    "body_load_weights",
    "case_compliance",
    "face_load_weights",
    "factorise",
    "finger_mesh",
    "finger_model",
    "finger_radius",
    "mesh_volume",
    "nodes_in_box",
    "reduction_matrix",
    "PRODUCTION_COMPLIANCE",
    "reference_tip_compliance",
    "revolved_tet_mesh",
    "stiffness_matrix",
    "tip_traction_compliance",
]

YOUNGS_MODULUS = 3000.0  # [kg/(mm s^2)] = 3 MPa
POISSON_RATIO = 0.3
FINGER_MASS = 0.1  # [kg]
GRAVITY = 9810.0  # [mm/s^2]
MILLINEWTONS_PER_NEWTON = 1000.0  # the force unit kg mm/s^2 is 1 mN
TIP_FORCE = 100.0  # [kg mm/s^2] = 0.1 N, the load of every force case

# The radius profile without the flange, as (z, r) knots with z ascending; r is linear between knots.
PROFILE_Z = np.array([-120.0, -116.0, -64.0, -60.0, -56.0, 0.0])
PROFILE_RADIUS = np.array([6.0, 10.0, 10.0, 6.0, 10.0, 10.0])
FLANGE_RADIUS = 13.0
FLANGE_BOTTOM = -3.0  # the clamp plane: nodes at or above it are fixed
TIP_Z = -120.0

GROUP_HALF_WIDTH = 6.0  # both groups are boxes |x|, |y| <= 6 about the axis
TIP_GROUP_Z = (-121.0, -111.0)
MID_GROUP_Z = (-61.0, -51.0)
TIP_REFERENCE = np.array([0.0, 0.0, TIP_Z])
MID_REFERENCE = np.array([0.0, 0.0, -55.0])

# Mesh levels must include the profile knots (so r is linear inside a layer and the order-2 surface is exact) and
# the box faces inside the solid (so the rigid zones span the same z range at every resolution).
FINGER_Z_BREAKS = np.array([-120.0, -116.0, -111.0, -64.0, -61.0, -60.0, -56.0, -51.0, FLANGE_BOTTOM, 0.0])
# Where the elastic field is singular and the layers are refined: the clamp edge, the neck's notch root (a 90-degree
# V groove) and the faces of the rigid zones.
FINGER_REFINE_Z = (FLANGE_BOTTOM, -51.0, -60.0, -61.0, -111.0)

_GEOMETRY_TOLERANCE = 1e-9  # [mm] for node selection on planes and boxes


# --------------------------------------------------------------------------------------------------------------------
# Geometry and mesh
# --------------------------------------------------------------------------------------------------------------------


def finger_radius(z: np.ndarray | float) -> np.ndarray:
    """Radius of the finger's solid part below the flange [mm] at height ``z`` [mm] (linear between knots)."""
    return np.interp(z, PROFILE_Z, PROFILE_RADIUS)


@dataclasses.dataclass(frozen=True)
class MeshResolution:
    """Resolution of the revolved tet mesh.

    Attributes:
        n_rings: Node rings between the axis and the surface of the solid part.
        n_sectors: Nodes per ring (angular divisions).
        layer_height: Largest layer height [mm].
        refined_layer_height: Layer height [mm] at the mesh's refinement heights (the stress singularities: notch
            root, clamp edge, rigid-zone faces); None for uniform layers.
        layer_growth: Growth of the layer height per mm of distance from the nearest refinement height.
        ring_grading: Exponent p of the ring radii 1 - (1 - j / n_rings)^p (fractions of the local radius); p > 1
            packs the rings toward the surface, where the bending stress and the notch root are.
        order: 1 for 4-node, 2 for 10-node tetrahedra.
        n_flange_rings: Extra rings across the flange annulus (radius 10 to 13).
    """

    n_rings: int
    n_sectors: int
    layer_height: float
    refined_layer_height: float | None = None
    layer_growth: float = 0.5
    ring_grading: float = 2.0
    order: int = 2
    n_flange_rings: int = 1


PRODUCTION = MeshResolution(n_rings=5, n_sectors=12, layer_height=6.0, refined_layer_height=0.5)
FINE = MeshResolution(n_rings=6, n_sectors=16, layer_height=4.0, refined_layer_height=0.35)


@dataclasses.dataclass(frozen=True)
class TetMesh:
    """A tetrahedral mesh.

    Attributes:
        nodes: Node positions [mm], shape [num_nodes, 3].
        elements: Node indices, shape [num_elements, 4] (order 1) or [num_elements, 10] (order 2: the four vertices,
            then the mid-edge nodes of edges 01, 12, 20, 03, 13, 23).
        order: Polynomial order of the shape functions.
    """

    nodes: np.ndarray
    elements: np.ndarray
    order: int


TET_EDGES = np.array([[0, 1], [1, 2], [2, 0], [0, 3], [1, 3], [2, 3]])
# Each face as its three vertices (outward-agnostic) followed by its three mid-edge nodes in the same cyclic order.
TET_FACES = {
    1: np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]),
    2: np.array([[1, 2, 3, 5, 9, 8], [0, 3, 2, 7, 9, 6], [0, 1, 3, 4, 8, 7], [0, 2, 1, 6, 5, 4]]),
}

# The six symmetries of a prism (bottom 0 1 2, top 3 4 5, vertex i + 3 above vertex i) that bring vertex k to slot 0.
_PRISM_ROTATIONS = np.array(
    [
        [0, 1, 2, 3, 4, 5],
        [1, 2, 0, 4, 5, 3],
        [2, 0, 1, 5, 3, 4],
        [3, 5, 4, 0, 2, 1],
        [4, 3, 5, 1, 0, 2],
        [5, 4, 3, 2, 1, 0],
    ]
)
# With the smallest index in slot 0, the diagonals from slot 0 on its two quads are fixed; the third quad's diagonal is
# 1-5 or 2-4 (whichever holds the smaller index), giving one of these two splits.
_PRISM_SPLIT_15 = np.array([[0, 1, 2, 5], [0, 1, 5, 4], [0, 4, 5, 3]])
_PRISM_SPLIT_24 = np.array([[0, 1, 2, 4], [0, 4, 2, 5], [0, 4, 5, 3]])


def _mesh_levels(z_breaks: np.ndarray, resolution: MeshResolution, refine_z: tuple[float, ...]) -> np.ndarray:
    """Ascending z levels: every break, and each interval cut into layers that follow a target height.

    The target is ``layer_height``, or, with refinement, refined_layer_height + layer_growth * (distance to the
    nearest of ``refine_z``) capped at ``layer_height``. Each interval gets ceil(int dz / target) layers, placed where
    the cumulative integral of 1 / target crosses whole numbers, so the layers grade smoothly.
    """
    z_breaks = np.sort(np.asarray(z_breaks, dtype=float))
    pieces = []
    for low, high in zip(z_breaks[:-1], z_breaks[1:], strict=True):
        z = np.linspace(low, high, 2001)
        target = np.full_like(z, resolution.layer_height)
        if resolution.refined_layer_height is not None and len(refine_z):
            distance = np.abs(z[:, None] - np.asarray(refine_z)[None, :]).min(axis=1)
            target = np.minimum(target, resolution.refined_layer_height + resolution.layer_growth * distance)
        layer_count = np.concatenate([[0.0], np.cumsum(0.5 * (1.0 / target[1:] + 1.0 / target[:-1]) * np.diff(z))])
        num_layers = int(np.ceil(layer_count[-1] - 1e-9))
        pieces.append(np.interp(np.linspace(0.0, layer_count[-1], num_layers + 1)[:-1], layer_count, z))
    return np.concatenate([*pieces, z_breaks[-1:]])


def _split_prisms(prisms: np.ndarray) -> np.ndarray:
    """Split prisms [n, 6] into tetrahedra [3n, 4] so that shared quad faces get the same diagonal.

    Every quad face is cut along the diagonal through its smallest global node index; both prisms that share the face
    see the same indices, so the mesh is conforming, and a total order never produces the one impossible (cyclic)
    diagonal pattern.
    """
    rotated = np.take_along_axis(prisms, _PRISM_ROTATIONS[np.argmin(prisms, axis=1)], axis=1)
    diagonal_15 = np.minimum(rotated[:, 1], rotated[:, 5]) < np.minimum(rotated[:, 2], rotated[:, 4])
    tets = np.where(diagonal_15[:, None, None], rotated[:, _PRISM_SPLIT_15], rotated[:, _PRISM_SPLIT_24])
    return tets.reshape(-1, 4)


def _signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Six times the signed volume of each 4-node tetrahedron."""
    corner = nodes[tets]
    return np.linalg.det(corner[:, 1:] - corner[:, :1])


def revolved_tet_mesh(
    profile_radius: Callable[[np.ndarray], np.ndarray],
    z_breaks: np.ndarray,
    *,
    resolution: MeshResolution,
    flange: tuple[float, float] | None = None,
    refine_z: tuple[float, ...] = (),
) -> TetMesh:
    """Structured tet mesh of a solid of revolution about the z axis.

    Args:
        profile_radius: Radius [mm] of the solid as a function of z [mm] (vectorised).
        z_breaks: Heights [mm] that must be mesh levels (profile knots, group faces); the first and last bound the
            solid.
        resolution: Rings, sectors, layer height and element order.
        flange: Optional (radius [mm], z_bottom [mm]): an annulus from ``profile_radius`` out to ``radius`` for
            z >= z_bottom (the base flange), meshed with ``resolution.n_flange_rings`` extra rings.
        refine_z: Heights [mm] where the layers shrink to ``resolution.refined_layer_height``.

    Returns:
        The mesh, with positively oriented elements.
    """
    levels = _mesh_levels(z_breaks, resolution, refine_z)
    n_rings, n_sectors = resolution.n_rings, resolution.n_sectors
    n_flange_rings = resolution.n_flange_rings if flange is not None else 0
    ring_count = n_rings + n_flange_rings

    # Cross-section nodes: 0 is the centre, then ring j (1-based), sector s at 1 + (j - 1) * n_sectors + s.
    local_ring = np.concatenate([[0], np.repeat(np.arange(1, ring_count + 1), n_sectors)])
    local_theta = np.concatenate([[0.0], np.tile(2.0 * np.pi * np.arange(n_sectors) / n_sectors, ring_count)])

    def local_index(ring: np.ndarray, sector: np.ndarray) -> np.ndarray:
        return 1 + (ring - 1) * n_sectors + sector % n_sectors

    sector = np.arange(n_sectors)
    fan = np.stack([np.zeros(n_sectors, dtype=int), local_index(1, sector), local_index(1, sector + 1)], axis=1)
    inner, sec = np.meshgrid(np.arange(1, ring_count), sector, indexing="ij")
    inner, sec = inner.ravel(), sec.ravel()
    quads_a = np.stack([local_index(inner, sec), local_index(inner + 1, sec), local_index(inner + 1, sec + 1)], 1)
    quads_b = np.stack([local_index(inner, sec), local_index(inner + 1, sec + 1), local_index(inner, sec + 1)], 1)
    triangles = np.concatenate([fan, quads_a, quads_b])
    flange_triangle = local_ring[triangles].max(axis=1) > n_rings

    # Node existence per level: flange rings only at levels inside the flange.
    in_flange_level = levels >= flange[1] - _GEOMETRY_TOLERANCE if flange is not None else np.zeros(len(levels), bool)
    exists = (local_ring[None, :] <= n_rings) | in_flange_level[:, None]
    global_index = np.where(exists, np.cumsum(exists.ravel()).reshape(exists.shape) - 1, -1)

    level_of_node = np.broadcast_to(levels[:, None], exists.shape)[exists]
    ring_of_node = np.broadcast_to(local_ring[None, :], exists.shape)[exists]
    theta = np.broadcast_to(local_theta[None, :], exists.shape)[exists]
    core_radius = profile_radius(level_of_node)
    radius = np.where(
        ring_of_node <= n_rings,
        (1.0 - (1.0 - np.minimum(ring_of_node, n_rings) / n_rings) ** resolution.ring_grading) * core_radius,
        core_radius
        + ((flange[0] if flange else 0.0) - core_radius) * (ring_of_node - n_rings) / max(n_flange_rings, 1),
    )
    vertices = np.stack([radius * np.cos(theta), radius * np.sin(theta), level_of_node], axis=1)

    def extrude(layers: np.ndarray, layer_triangles: np.ndarray) -> np.ndarray:
        bottom, top = global_index[layers][:, layer_triangles], global_index[layers + 1][:, layer_triangles]
        return np.concatenate([bottom, top], axis=2).reshape(-1, 6)

    layers = np.arange(len(levels) - 1)
    prisms = np.concatenate(
        [
            extrude(layers, triangles[~flange_triangle]),
            extrude(layers[in_flange_level[layers]], triangles[flange_triangle]),
        ]
    )
    tets = _split_prisms(prisms)
    volumes = _signed_volumes(vertices, tets)
    tets[volumes < 0] = tets[volumes < 0][:, [0, 2, 1, 3]]
    if np.abs(volumes).min() <= 1e-12 * np.abs(volumes).max():
        raise ValueError("the prism split produced a degenerate tetrahedron")
    if resolution.order == 1:
        return TetMesh(nodes=vertices, elements=tets, order=1)

    edge_pairs = np.sort(tets[:, TET_EDGES], axis=2).reshape(-1, 2)
    edges, edge_of_element = np.unique(edge_pairs, axis=0, return_inverse=True)
    start, end = edges[:, 0], edges[:, 1]
    # Mid-edge nodes at mean radius and mean angle (mean z), which puts them on the revolved surface; edges that touch
    # the axis have no angle and keep the straight midpoint.
    mean_theta = theta[start] + 0.5 * np.angle(np.exp(1j * (theta[end] - theta[start])))
    mean_radius = 0.5 * (radius[start] + radius[end])
    off_axis = (radius[start] > 0.0) & (radius[end] > 0.0)
    midpoints = 0.5 * (vertices[start] + vertices[end])
    midpoints[off_axis, 0] = (mean_radius * np.cos(mean_theta))[off_axis]
    midpoints[off_axis, 1] = (mean_radius * np.sin(mean_theta))[off_axis]
    elements = np.concatenate([tets, len(vertices) + edge_of_element.reshape(-1, 6)], axis=1)
    return TetMesh(nodes=np.concatenate([vertices, midpoints]), elements=elements, order=2)


def finger_mesh(resolution: MeshResolution) -> TetMesh:
    """The finger's revolved solid (flange, neck, tip taper) meshed at ``resolution``."""
    return revolved_tet_mesh(
        finger_radius,
        FINGER_Z_BREAKS,
        resolution=resolution,
        flange=(FLANGE_RADIUS, FLANGE_BOTTOM),
        refine_z=FINGER_REFINE_Z,
    )


# --------------------------------------------------------------------------------------------------------------------
# Finite elements
# --------------------------------------------------------------------------------------------------------------------

# 4-point Gauss rule on the reference tetrahedron (barycentric points, weights summing to its volume 1/6).
_GAUSS_A, _GAUSS_B = 0.5854101966249685, 0.1381966011250105
TET_QUADRATURE_POINTS = np.full((4, 4), _GAUSS_B) + np.eye(4) * (_GAUSS_A - _GAUSS_B)
TET_QUADRATURE_WEIGHT = 1.0 / 24.0
# 3-point rule on the reference triangle (barycentric points, weights summing to its area 1/2).
TRIANGLE_QUADRATURE_POINTS = np.full((3, 3), 1.0 / 6.0) + np.eye(3) * 0.5
TRIANGLE_QUADRATURE_WEIGHT = 1.0 / 6.0


def _simplex_shape_functions(barycentric: np.ndarray, order: int, edges: np.ndarray):
    """Lagrange shape functions of a simplex and their derivatives along the barycentric coordinates 1..d.

    Args:
        barycentric: Points [q, d + 1].
        order: 1 (vertices) or 2 (vertices, then ``edges`` mid-nodes).
        edges: Vertex pairs of the mid-nodes, shape [num_edges, 2] (order 2 only).

    Returns:
        Values [q, n] and derivatives [q, n, d] with respect to the reference coordinates xi_k = L_k, k = 1..d.
    """
    q, vertices = barycentric.shape
    # dL/dxi: L_0 = 1 - sum(xi), L_k = xi_k.
    d_barycentric = np.concatenate([-np.ones((1, vertices - 1)), np.eye(vertices - 1)])
    if order == 1:
        return barycentric, np.broadcast_to(d_barycentric, (q, vertices, vertices - 1))
    values_vertex = barycentric * (2.0 * barycentric - 1.0)
    derivative_vertex = (4.0 * barycentric - 1.0)[:, :, None] * d_barycentric[None]
    first, second = barycentric[:, edges[:, 0]], barycentric[:, edges[:, 1]]
    values_edge = 4.0 * first * second
    derivative_edge = 4.0 * (
        first[:, :, None] * d_barycentric[edges[:, 1]][None] + second[:, :, None] * d_barycentric[edges[:, 0]][None]
    )
    return np.concatenate([values_vertex, values_edge], 1), np.concatenate([derivative_vertex, derivative_edge], 1)


def _element_quadrature(mesh: TetMesh):
    """Yield (shape values [n], volume weights [num_elements], shape gradients [num_elements, n, 3]) per Gauss point.

    Raises:
        ValueError: If an element's Jacobian is not positive at a Gauss point (inverted or degenerate element).
    """
    values, derivatives = _simplex_shape_functions(TET_QUADRATURE_POINTS, mesh.order, TET_EDGES)
    element_nodes = mesh.nodes[mesh.elements]
    for point_values, point_derivatives in zip(values, derivatives, strict=True):
        jacobian = np.einsum("ead,ak->edk", element_nodes, point_derivatives)
        determinant = np.linalg.det(jacobian)
        if determinant.min() <= 0.0:
            raise ValueError("non-positive element Jacobian: the mesh has an inverted element")
        gradients = np.einsum("ak,ekd->ead", point_derivatives, np.linalg.inv(jacobian))
        yield point_values, TET_QUADRATURE_WEIGHT * determinant, gradients


def mesh_volume(mesh: TetMesh) -> float:
    """Volume of the mesh [mm^3], integrated with the elements' own (curved) geometry."""
    return float(sum(weights.sum() for _, weights, _ in _element_quadrature(mesh)))


def stiffness_matrix(
    mesh: TetMesh, *, youngs_modulus: float = YOUNGS_MODULUS, poisson_ratio: float = POISSON_RATIO
) -> sp.csr_array:
    """Small-strain isotropic linear-elastic stiffness matrix [kg/s^2 = mN/mm], dofs ordered (node, axis).

    Uses K_ab,ij = int lambda g_a,i g_b,j + mu g_a,j g_b,i + mu delta_ij g_a . g_b dV, with g the shape gradients,
    which is B^T D B without forming B.
    """
    lame_lambda = youngs_modulus * poisson_ratio / ((1.0 + poisson_ratio) * (1.0 - 2.0 * poisson_ratio))
    lame_mu = youngs_modulus / (2.0 * (1.0 + poisson_ratio))
    num_elements, nodes_per_element = mesh.elements.shape
    size = 3 * nodes_per_element
    # gradient_products[e, (a, i), (b, j)] = sum_q w_q g_ai g_bj: one batched matrix product over the Gauss points.
    weights, gradients = zip(*((w, g) for _, w, g in _element_quadrature(mesh)), strict=True)
    weighted_gradients = np.stack([w[:, None, None] * g for w, g in zip(weights, gradients, strict=True)], axis=-1)
    gradient_products = np.matmul(
        weighted_gradients.reshape(num_elements, size, -1),
        np.stack(gradients, axis=-1).reshape(num_elements, size, -1).transpose(0, 2, 1),
    ).reshape(num_elements, nodes_per_element, 3, nodes_per_element, 3)
    gradient_dot = np.einsum("eaibi->eab", gradient_products)
    element_stiffness = lame_lambda * gradient_products + lame_mu * gradient_products.transpose(0, 1, 4, 3, 2)
    element_stiffness += lame_mu * gradient_dot[:, :, None, :, None] * np.eye(3)[None, None, :, None, :]
    dofs = (3 * mesh.elements[:, :, None] + np.arange(3)).reshape(num_elements, -1)
    rows = np.broadcast_to(dofs[:, :, None], (num_elements, size, size))
    cols = np.broadcast_to(dofs[:, None, :], (num_elements, size, size))
    num_dofs = 3 * len(mesh.nodes)
    return sp.coo_array(
        (element_stiffness.reshape(num_elements, size, size).ravel(), (rows.ravel(), cols.ravel())),
        shape=(num_dofs, num_dofs),
    ).tocsr()


def body_load_weights(mesh: TetMesh) -> np.ndarray:
    """Consistent nodal weights int N_a dV [mm^3], shape [num_nodes]; a uniform body force b gives f_a = w_a b."""
    weights_per_node = np.zeros(len(mesh.nodes))
    for values, weights, _ in _element_quadrature(mesh):
        np.add.at(weights_per_node, mesh.elements, weights[:, None] * values[None, :])
    return weights_per_node


def face_load_weights(mesh: TetMesh, face_z: float) -> np.ndarray:
    """Consistent nodal weights int N_a dA [mm^2] over the boundary faces lying in the plane z = ``face_z``.

    A uniform traction t on that face gives nodal forces f_a = w_a t, and sum_a w_a u_a / sum_a w_a is the face-mean
    displacement (the quantity work-conjugate to the total face force).
    """
    faces = mesh.elements[:, TET_FACES[mesh.order]].reshape(-1, TET_FACES[mesh.order].shape[1])
    faces = faces[np.all(np.abs(mesh.nodes[faces[:, :3], 2] - face_z) < _GEOMETRY_TOLERANCE, axis=1)]
    values, derivatives = _simplex_shape_functions(TRIANGLE_QUADRATURE_POINTS, mesh.order, TET_EDGES[:3])
    in_plane = mesh.nodes[faces][:, :, :2]
    weights_per_node = np.zeros(len(mesh.nodes))
    for point_values, point_derivatives in zip(values, derivatives, strict=True):
        area_scale = np.abs(np.linalg.det(np.einsum("fad,ak->fdk", in_plane, point_derivatives)))
        np.add.at(weights_per_node, faces, TRIANGLE_QUADRATURE_WEIGHT * area_scale[:, None] * point_values[None, :])
    return weights_per_node


# --------------------------------------------------------------------------------------------------------------------
# Constraints and solves
# --------------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RigidGroup:
    """Nodes that move as one rigid body (small rotations).

    Attributes:
        nodes: Node indices of the group.
        reference_point: Point [mm] whose displacement and rotation are the group's dofs.
        rotation_free: False holds the rotation at zero (a guided section), leaving the 3 translations.
    """

    nodes: np.ndarray
    reference_point: np.ndarray
    rotation_free: bool


def reduction_matrix(
    nodes: np.ndarray, fixed_nodes: np.ndarray, groups: list[RigidGroup]
) -> tuple[sp.csr_array, list[np.ndarray]]:
    """Sparse T with u = T q eliminating fixed nodes and tying rigid groups to their reference dofs.

    Free nodes keep their 3 dofs; a group node moves as u = U + theta x (X - X_ref). Eliminating the constraints
    (instead of penalties) keeps the reduced matrix T^T K T well conditioned.

    Args:
        nodes: Node positions [mm], shape [num_nodes, 3].
        fixed_nodes: Indices of nodes with zero displacement.
        groups: Disjoint rigid groups, none containing a fixed node.

    Returns:
        T, shape [3 num_nodes, num_reduced], and for each group the reduced indices of its dofs (U, then theta when
        the rotation is free).
    """
    num_nodes = len(nodes)
    role = np.zeros(num_nodes, dtype=int)  # 0 free, -1 fixed, k + 1 in group k
    role[fixed_nodes] = -1
    for k, group in enumerate(groups):
        if np.any(role[group.nodes] != 0):
            raise ValueError("rigid groups must be disjoint and contain no fixed node")
        role[group.nodes] = k + 1
    free = np.flatnonzero(role == 0)
    rows = [(3 * free[:, None] + np.arange(3)).ravel()]
    cols = [np.arange(3 * len(free))]
    values = [np.ones(3 * len(free))]
    group_dofs = []
    next_dof = 3 * len(free)
    for group in groups:
        num_group_dofs = 6 if group.rotation_free else 3
        dofs = next_dof + np.arange(num_group_dofs)
        group_dofs.append(dofs)
        next_dof += num_group_dofs
        node_rows = 3 * group.nodes[:, None] + np.arange(3)  # [n, 3]
        rows.append(node_rows.ravel())
        cols.append(np.broadcast_to(dofs[:3], node_rows.shape).ravel())
        values.append(np.ones(node_rows.size))
        if group.rotation_free:
            arm = nodes[group.nodes] - group.reference_point
            zero = np.zeros(len(arm))
            # (theta x arm)_d = sum_k lever[d, k] theta_k
            lever = np.stack(
                [
                    np.stack([zero, arm[:, 2], -arm[:, 1]], 1),
                    np.stack([-arm[:, 2], zero, arm[:, 0]], 1),
                    np.stack([arm[:, 1], -arm[:, 0], zero], 1),
                ],
                axis=1,
            )  # [n, d, k]
            rows.append(np.broadcast_to(node_rows[:, :, None], lever.shape).ravel())
            cols.append(np.broadcast_to(dofs[3:], lever.shape).ravel())
            values.append(lever.ravel())
    reduction = sp.coo_array(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * num_nodes, next_dof)
    ).tocsr()
    reduction.eliminate_zeros()
    return reduction, group_dofs


@dataclasses.dataclass(frozen=True)
class ConstrainedSystem:
    """A factorised reduced system: u = T q with (T^T K T) q = T^T f."""

    reduction: sp.csr_array
    group_dofs: dict[str, np.ndarray]
    factor: spla.SuperLU

    def solve(self, reduced_load: np.ndarray) -> np.ndarray:
        """Reduced displacements q for a reduced load T^T f (or a load on the group dofs)."""
        return self.factor.solve(reduced_load)


def factorise(
    stiffness: sp.csr_array, reduction: sp.csr_array, group_dofs: dict[str, np.ndarray] | None = None
) -> ConstrainedSystem:
    """Factorise T^T K T (SuperLU, symmetric mode with a minimum-degree ordering of A^T + A).

    Args:
        stiffness: Full stiffness matrix K.
        reduction: T from :func:`reduction_matrix`.
        group_dofs: Reduced dof indices of the rigid groups, by name.
    """
    reduced = (reduction.T @ stiffness @ reduction).tocsc()
    factor = spla.splu(reduced, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    return ConstrainedSystem(reduction=reduction, group_dofs=group_dofs or {}, factor=factor)


def nodes_in_box(nodes: np.ndarray, half_width: float, z_range: tuple[float, float]) -> np.ndarray:
    """Indices of the nodes with |x|, |y| <= half_width and z in z_range (both inclusive)."""
    tolerance = _GEOMETRY_TOLERANCE
    inside = np.all(np.abs(nodes[:, :2]) <= half_width + tolerance, axis=1)
    inside &= (nodes[:, 2] >= z_range[0] - tolerance) & (nodes[:, 2] <= z_range[1] + tolerance)
    return np.flatnonzero(inside)


def tip_traction_compliance(
    mesh: TetMesh,
    *,
    clamp_z: float,
    tip_z: float,
    direction: np.ndarray,
    youngs_modulus: float = YOUNGS_MODULUS,
    poisson_ratio: float = POISSON_RATIO,
) -> float:
    """Cantilever compliance [mm/N]: nodes with z >= clamp_z fixed, a uniform traction on the face z = tip_z.

    Returns the face-mean displacement along ``direction`` per newton of total face force.
    """
    direction = np.asarray(direction, dtype=float) / np.linalg.norm(direction)
    stiffness = stiffness_matrix(mesh, youngs_modulus=youngs_modulus, poisson_ratio=poisson_ratio)
    reduction, _ = reduction_matrix(mesh.nodes, np.flatnonzero(mesh.nodes[:, 2] >= clamp_z - _GEOMETRY_TOLERANCE), [])
    weights = face_load_weights(mesh, tip_z)
    unit_load = np.outer(weights / weights.sum(), direction).ravel()  # 1 mN in total
    system = factorise(stiffness, reduction)
    displacement = reduction @ system.solve(reduction.T @ unit_load)
    return float(unit_load @ displacement) * MILLINEWTONS_PER_NEWTON


# --------------------------------------------------------------------------------------------------------------------
# Finger load cases
# --------------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LoadCase:
    """One FEM ground-truth experiment on the finger.

    Attributes:
        description: What is held, what is loaded and what is measured.
        tip_group: "free" (rigid, translation and rotation free), "guided" (rigid, rotation held) or "none".
        mid_group: "guided" (rigid, rotation held) or "none".
        load: "tip_point" (force at the tip centre), "tip_face" (uniform traction on the tip face) or "gravity".
        direction: Unit direction of the load; the compliance is the measured displacement along it.
        measure: "tip", "mid" or "tip_minus_mid" (reference-point displacements), or "tip_face" (face mean).
    """

    description: str
    tip_group: str
    mid_group: str
    load: str
    direction: tuple[float, float, float]
    measure: str


LOAD_CASES: dict[str, LoadCase] = {
    "clamped_tip_force": LoadCase(
        description="(a) base fixed, rigid tip group free, 0.1 N along +y at the tip centre; tip deflection",
        tip_group="free",
        mid_group="none",
        load="tip_point",
        direction=(0.0, 1.0, 0.0),
        measure="tip",
    ),
    "clamped_tip_force_x": LoadCase(
        description="(b) as (a) along +x; equals (a) by symmetry",
        tip_group="free",
        mid_group="none",
        load="tip_point",
        direction=(1.0, 0.0, 0.0),
        measure="tip",
    ),
    "clamped_tip_axial": LoadCase(
        description="base fixed, rigid tip group free, 0.1 N along -z at the tip centre; tip descent",
        tip_group="free",
        mid_group="none",
        load="tip_point",
        direction=(0.0, 0.0, -1.0),
        measure="tip",
    ),
    "clamped_gravity": LoadCase(
        description="(d) base fixed, rigid tip group free, the 0.1 kg weight as a body force; tip descent per N weight",
        tip_group="free",
        mid_group="none",
        load="gravity",
        direction=(0.0, 0.0, -1.0),
        measure="tip",
    ),
    "clamped_tip_face_traction": LoadCase(
        description="base fixed, no tip group, 0.1 N along +y spread over the tip face; face-mean deflection",
        tip_group="none",
        mid_group="none",
        load="tip_face",
        direction=(0.0, 1.0, 0.0),
        measure="tip_face",
    ),
    "guided_mid_distal": LoadCase(
        description="(c) base fixed, mid group guided, tip group free, 0.1 N along +y at the tip; tip minus mid",
        tip_group="free",
        mid_group="guided",
        load="tip_point",
        direction=(0.0, 1.0, 0.0),
        measure="tip_minus_mid",
    ),
    "guided_mid_proximal": LoadCase(
        description="(c) same solve; mid-group deflection (proximal segment clamped-guided)",
        tip_group="free",
        mid_group="guided",
        load="tip_point",
        direction=(0.0, 1.0, 0.0),
        measure="mid",
    ),
    "guided_mid_tip_distal": LoadCase(
        description="mid and tip groups guided (both orientations imposed), 0.1 N along +y at the tip; tip minus mid",
        tip_group="guided",
        mid_group="guided",
        load="tip_point",
        direction=(0.0, 1.0, 0.0),
        measure="tip_minus_mid",
    ),
}


@dataclasses.dataclass(frozen=True)
class FingerModel:
    """The assembled finger: mesh, stiffness and the node sets of the constraints and loads."""

    mesh: TetMesh
    stiffness: sp.csr_array
    base_nodes: np.ndarray
    tip_nodes: np.ndarray
    mid_nodes: np.ndarray
    tip_face_weights: np.ndarray
    body_weights: np.ndarray


@functools.lru_cache(maxsize=4)
def finger_model(resolution: MeshResolution) -> FingerModel:
    """Mesh and assemble the finger at ``resolution`` (cached: the stiffness is reused by every load case)."""
    mesh = finger_mesh(resolution)
    return FingerModel(
        mesh=mesh,
        stiffness=stiffness_matrix(mesh),
        base_nodes=np.flatnonzero(mesh.nodes[:, 2] >= FLANGE_BOTTOM - _GEOMETRY_TOLERANCE),
        tip_nodes=nodes_in_box(mesh.nodes, GROUP_HALF_WIDTH, TIP_GROUP_Z),
        mid_nodes=nodes_in_box(mesh.nodes, GROUP_HALF_WIDTH, MID_GROUP_Z),
        tip_face_weights=face_load_weights(mesh, TIP_Z),
        body_weights=body_load_weights(mesh),
    )


@functools.lru_cache(maxsize=2)
def _finger_system(resolution: MeshResolution, tip_group: str, mid_group: str) -> ConstrainedSystem:
    """Factorised finger system for one constraint set.

    Cached, because several load cases share a constraint set (:data:`LOAD_CASES` lists them grouped), but only two
    at a time: the convergence test, holding one PRODUCTION and one FINE factorisation, peaked at 4.5 GB.
    """
    model = finger_model(resolution)
    groups = {}
    if tip_group != "none":
        groups["tip"] = RigidGroup(model.tip_nodes, TIP_REFERENCE, rotation_free=tip_group == "free")
    if mid_group != "none":
        groups["mid"] = RigidGroup(model.mid_nodes, MID_REFERENCE, rotation_free=False)
    reduction, group_dofs = reduction_matrix(model.mesh.nodes, model.base_nodes, list(groups.values()))
    return factorise(model.stiffness, reduction, dict(zip(groups, group_dofs, strict=True)))


def case_compliance(case: str, resolution: MeshResolution = PRODUCTION, *, force: float = TIP_FORCE) -> float:
    """Compliance [mm/N] of load case ``case`` (a key of :data:`LOAD_CASES`) on the finger meshed at ``resolution``.

    Args:
        case: Load case name.
        resolution: Mesh resolution.
        force: Load magnitude [mN] for the force cases (the result is the same for any value: the model is linear);
            the gravity case always uses the finger's weight.
    """
    spec = LOAD_CASES[case]
    model = finger_model(resolution)
    system = _finger_system(resolution, spec.tip_group, spec.mid_group)
    direction = np.array(spec.direction)
    if spec.load == "tip_point":
        magnitude = force
        reduced_load = np.zeros(system.reduction.shape[1])
        reduced_load[system.group_dofs["tip"][:3]] = magnitude * direction
    else:
        if spec.load == "tip_face":
            magnitude, weights = force, model.tip_face_weights
        else:
            magnitude, weights = FINGER_MASS * GRAVITY, model.body_weights
        full_load = np.outer(magnitude * weights / weights.sum(), direction).ravel()
        reduced_load = system.reduction.T @ full_load
    solution = system.solve(reduced_load)
    translation = {name: solution[dofs[:3]] for name, dofs in system.group_dofs.items()}
    if spec.measure == "tip_face":
        nodal = (system.reduction @ solution).reshape(-1, 3)
        displacement = model.tip_face_weights @ nodal / model.tip_face_weights.sum()
    elif spec.measure == "tip_minus_mid":
        displacement = translation["tip"] - translation["mid"]
    else:
        displacement = translation[spec.measure]
    return float(displacement @ direction) / magnitude * MILLINEWTONS_PER_NEWTON


PRODUCTION_COMPLIANCE: dict[str, float] = {
    "clamped_tip_force": 27.7378,
    "guided_mid_distal": 4.4442,
    "guided_mid_proximal": 0.5878,
    "guided_mid_tip_distal": 0.8980,
}
"""The production mesh's compliances [mm/N] of the cases the rod fingers are calibrated on, as
:func:`reference_tip_compliance` computes them (a heavy test checks that): the calibration test reads these instead of
solving the production FEM in every test run."""


@functools.cache
def reference_tip_compliance(case: str = "clamped_tip_force") -> float:
    """FEM ground-truth compliance [mm/N] of a :data:`LOAD_CASES` case at the production resolution (computed once)."""
    return case_compliance(case, PRODUCTION)


# --------------------------------------------------------------------------------------------------------------------
# Beam theory on the same profile
# --------------------------------------------------------------------------------------------------------------------

_GAUSS_LEGENDRE = np.polynomial.legendre.leggauss(12)


def _profile_integral(integrand: Callable[[np.ndarray], np.ndarray], low: float, high: float) -> float:
    """Integral over z in [low, high] of integrand(z), Gauss-Legendre on each piece between profile knots."""
    knots = np.unique(np.concatenate([[low, high], PROFILE_Z[(PROFILE_Z > low) & (PROFILE_Z < high)]]))
    nodes, weights = _GAUSS_LEGENDRE
    total = 0.0
    for a, b in zip(knots[:-1], knots[1:], strict=True):
        z = 0.5 * (a + b) + 0.5 * (b - a) * nodes
        total += 0.5 * (b - a) * float(weights @ integrand(z))
    return total


def _section_area(z: np.ndarray) -> np.ndarray:
    return np.pi * finger_radius(z) ** 2


def _bending_stiffness(z: np.ndarray) -> np.ndarray:
    """EI(z) = E pi r^4 / 4 [kg mm^3/s^2]."""
    return YOUNGS_MODULUS * np.pi * finger_radius(z) ** 4 / 4.0


def _shear_stiffness(z: np.ndarray) -> np.ndarray:
    """kappa G A(z) with Cowper's kappa = 6 (1 + nu) / (7 + 6 nu) for a solid circle."""
    kappa = 6.0 * (1.0 + POISSON_RATIO) / (7.0 + 6.0 * POISSON_RATIO)
    return kappa * YOUNGS_MODULUS / (2.0 * (1.0 + POISSON_RATIO)) * _section_area(z)


def _cantilever(low: float, high: float, load_z: float, shear: bool) -> float:
    """Tip compliance [mm/mN] of a beam built in at z = high, flexible on [low, high], loaded laterally at load_z."""
    bending = _profile_integral(lambda z: (z - load_z) ** 2 / _bending_stiffness(z), low, high)
    return bending + (_profile_integral(lambda z: 1.0 / _shear_stiffness(z), low, high) if shear else 0.0)


def _guided(low: float, high: float, shear: bool) -> float:
    """Relative lateral compliance [mm/mN] of a flexible piece [low, high] whose two end sections cannot rotate.

    With the end moment set by the zero-rotation condition, unit-load theory gives
    int s^2/EI - (int s/EI)^2 / int 1/EI (s the height above ``low``), 1/(12 EI/L^3) for a uniform piece.
    """
    moments = [_profile_integral(lambda z, k=k: (z - low) ** k / _bending_stiffness(z), low, high) for k in (0, 1, 2)]
    bending = moments[2] - moments[1] ** 2 / moments[0]
    return bending + (_profile_integral(lambda z: 1.0 / _shear_stiffness(z), low, high) if shear else 0.0)


def beam_theory_compliance(case: str, *, shear: bool = False, rigid_groups: bool = True) -> float:
    """Euler-Bernoulli (``shear=False``) or Timoshenko compliance [mm/N] of a :data:`LOAD_CASES` case.

    Uses EI(z) = E pi r(z)^4 / 4 and EA(z) = E pi r(z)^2 along the profile below the clamp plane z = -3.

    Args:
        case: Load case name.
        shear: Add the shear flexibility int 1/(kappa G A) dz of the lateral cases.
        rigid_groups: Treat the rigid group zones (tip z in [-120, -111], mid z in [-61, -51]) as rigid; False lets
            the beam bend all the way to the tip (for comparison with a rod that has no rigid end segment).
    """
    spec = LOAD_CASES[case]
    tip_flexible_end = TIP_GROUP_Z[1] if rigid_groups and spec.tip_group != "none" else TIP_Z
    mid_low, mid_high = MID_GROUP_Z if rigid_groups else (MID_REFERENCE[2], MID_REFERENCE[2])
    if spec.load == "gravity":
        total_volume = (
            _profile_integral(_section_area, TIP_Z, FLANGE_BOTTOM) + np.pi * FLANGE_RADIUS**2 * -FLANGE_BOTTOM
        )

        def weight_below(z: np.ndarray) -> np.ndarray:
            return np.array([_profile_integral(_section_area, TIP_Z, height) for height in z])

        per_newton = _profile_integral(
            lambda z: weight_below(z) / total_volume / (YOUNGS_MODULUS * _section_area(z)),
            tip_flexible_end,
            FLANGE_BOTTOM,
        )
    elif spec.direction[2] != 0.0:
        per_newton = _profile_integral(
            lambda z: 1.0 / (YOUNGS_MODULUS * _section_area(z)), tip_flexible_end, FLANGE_BOTTOM
        )
    elif spec.mid_group == "none":
        per_newton = _cantilever(tip_flexible_end, FLANGE_BOTTOM, TIP_Z, shear)
    elif spec.measure == "mid":
        per_newton = _guided(mid_high, FLANGE_BOTTOM, shear)
    elif spec.tip_group == "guided":
        per_newton = _guided(tip_flexible_end, mid_low, shear)
    else:
        per_newton = _cantilever(tip_flexible_end, mid_low, TIP_Z, shear)
    return per_newton * MILLINEWTONS_PER_NEWTON


# --------------------------------------------------------------------------------------------------------------------
# Command line: the calibration table
# --------------------------------------------------------------------------------------------------------------------


def _describe(resolution: MeshResolution) -> str:
    model = finger_model(resolution)
    kind = "10-node" if resolution.order == 2 else "4-node"
    return (
        f"{resolution.n_rings} rings x {resolution.n_sectors} sectors, layers <= {resolution.layer_height:g} mm, "
        f"{len(model.mesh.elements)} {kind} tets, {len(model.mesh.nodes)} nodes, {3 * len(model.mesh.nodes)} dofs"
    )


def main(argv: list[str] | None = None) -> None:
    """Print the calibration table (markdown) at the production resolution, optionally against the fine one."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--convergence", action="store_true", help="also solve every case on the FINE mesh and print the change"
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    production = {case: reference_tip_compliance(case) for case in LOAD_CASES}
    print(f"production mesh: {_describe(PRODUCTION)} ({time.perf_counter() - start:.1f} s for all cases)")
    fine = {}
    if args.convergence:
        start = time.perf_counter()
        fine = {case: case_compliance(case, FINE) for case in LOAD_CASES}
        print(f"fine mesh: {_describe(FINE)} ({time.perf_counter() - start:.1f} s for all cases)")
    header = "| case | FEM [mm/N] | Euler-Bernoulli | FEM / EB | Timoshenko | FEM / Timoshenko |"
    print("\n" + header + (" fine FEM | change |" if fine else ""))
    print("|---" * (header.count("|") - 1 + (2 if fine else 0)) + "|")
    for case, value in production.items():
        bending = beam_theory_compliance(case)
        with_shear = beam_theory_compliance(case, shear=True)
        row = f"| {case} | {value:.4f} | {bending:.4f} | {value / bending:.3f} | {with_shear:.4f} |"
        row += f" {value / with_shear:.3f} |"
        if fine:
            row += f" {fine[case]:.4f} | {100.0 * (value / fine[case] - 1.0):+.2f} % |"
        print(row)
    weight = FINGER_MASS * GRAVITY / MILLINEWTONS_PER_NEWTON
    print(f"\ngravity stretch of the tip (0.1 kg): {production['clamped_gravity'] * weight:.4f} mm")
    print(
        "Euler-Bernoulli with the finger flexible to the tip (no rigid tip zone), clamped_tip_force: "
        f"{beam_theory_compliance('clamped_tip_force', rigid_groups=False):.4f} mm/N"
    )


if __name__ == "__main__":
    main()
