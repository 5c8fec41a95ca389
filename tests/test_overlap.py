"""Separating-axis penetration depth against hand-computed cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before anything imports jax)
from srsa_jax.tasks.overlap import (
    insertion_overlap,
    insertion_overlap_details,
    pair_penetration,
)


def box(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    return lo + corners * (hi - lo)


def unit_cube(offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    return box(np.asarray(offset), np.asarray(offset) + 1.0)


def test_cubes_overlapping_along_x():
    assert pair_penetration(unit_cube(), unit_cube((0.7, 0.0, 0.0))) == pytest.approx(0.3)
    # Offsets on two axes: the shallower one is the separating move.
    assert pair_penetration(unit_cube(), unit_cube((0.7, 0.9, 0.0))) == pytest.approx(0.1)


def test_cubes_touching_and_separated():
    assert pair_penetration(unit_cube(), unit_cube((1.0, 0.0, 0.0))) == pytest.approx(
        0.0, abs=1e-12
    )
    assert pair_penetration(unit_cube(), unit_cube((1.5, 0.0, 0.0))) == pytest.approx(-0.5)
    # Diagonal separation: the gap lower bound is the largest per-axis gap, 0.5 along x here.
    gap = pair_penetration(unit_cube(), unit_cube((1.5, 1.2, 0.0)))
    assert gap <= -0.5 + 1e-12
    assert gap >= -np.hypot(0.5, 0.2) - 1e-12


def test_symmetric_in_arguments():
    a, b = unit_cube(), unit_cube((0.6, 0.2, -0.4))
    assert pair_penetration(a, b) == pytest.approx(pair_penetration(b, a))
    assert pair_penetration(a, b) == pytest.approx(0.4)


def test_rotated_cube_corner_into_face():
    # A unit cube turned 45 deg about z, centred at x = c: its edge reaches x = c - sqrt(2)/2.
    turned = Rotation.from_euler("z", 45, degrees=True).apply(unit_cube() - 0.5)
    reach = np.sqrt(2) / 2
    c = 0.5 + reach - 0.2  # pushes the corner edge 0.2 into the fixed cube centred at 0
    depth = pair_penetration(unit_cube() - 0.5, turned + [c, 0.0, 0.0])
    assert depth == pytest.approx(0.2)
    # Moved away by 0.1 beyond touching: separated along the fixed cube's face normal.
    assert pair_penetration(unit_cube() - 0.5, turned + [0.5 + reach + 0.1, 0, 0]) == (
        pytest.approx(-0.1)
    )


def test_edge_edge_axis_is_needed():
    # Two cubes turned so that the contact is edge against edge: face normals alone say they
    # overlap, the cross product of the two edges separates them.
    a = Rotation.from_euler("x", 45, degrees=True).apply(unit_cube() - 0.5)
    b = Rotation.from_euler("y", 45, degrees=True).apply(unit_cube() - 0.5)
    # Edge of a along x at z = +sqrt(2)/2; edge of b along y at z = -sqrt(2)/2 (once shifted).
    h = np.sqrt(2) / 2
    b_up = b + [0.0, 0.0, 2 * h + 0.05]
    assert pair_penetration(a, b_up) == pytest.approx(-0.05)
    b_in = b + [0.0, 0.0, 2 * h - 0.05]
    assert pair_penetration(a, b_in) == pytest.approx(0.05)


def test_rotation_of_both_leaves_depth_unchanged():
    rot = Rotation.from_euler("xyz", [20, 35, -50], degrees=True)
    a, b = unit_cube(), unit_cube((0.7, 0.0, 0.0))
    assert pair_penetration(rot.apply(a), rot.apply(b)) == pytest.approx(0.3)


def peg_and_box_socket(half_width: float, clearance: float, depth: float):
    """A square peg of half width w in a socket of 4 walls with a hole of half width w + c."""
    w, c, t = half_width, clearance, 0.005
    hole = w + c
    peg = [box([-w, -w, 0.002], [w, w, 0.002 + depth + 0.03])]
    walls = [
        box([hole, -hole - t, 0.0], [hole + t, hole + t, depth]),
        box([-hole - t, -hole - t, 0.0], [-hole, hole + t, depth]),
        box([-hole, hole, 0.0], [hole, hole + t, depth]),
        box([-hole, -hole - t, 0.0], [hole, -hole, depth]),
    ]
    floor = [box([-hole - t, -hole - t, -0.003], [hole + t, hole + t, 0.0])]
    return peg, walls + floor


def test_peg_in_box_socket_with_clearance_is_free():
    peg, socket = peg_and_box_socket(0.005, 0.0005, 0.02)
    worst = insertion_overlap(peg, socket, insertion_depth=0.02)
    assert worst <= 0.0
    assert worst == pytest.approx(-0.0005)  # the clearance (the floor gap is 2 mm)


def test_peg_in_box_socket_with_interference_measures_it():
    peg, socket = peg_and_box_socket(0.005, -0.0003, 0.02)
    details = insertion_overlap_details(peg, socket, insertion_depth=0.02, n_samples=11)
    assert details.worst == pytest.approx(0.0003)
    assert details.per_dz.shape == (11,)
    assert details.per_pair.shape == (1, 5)
    # Every wall interferes, the floor does not.
    np.testing.assert_allclose(details.per_pair[0, :4], 0.0003)
    assert details.per_pair[0, 4] < 0


def test_overlap_ends_when_plug_leaves():
    # A plug whose lower part reaches into a socket piece: lifting it frees it at dz = 0.01.
    plug = [box([-0.01, -0.01, 0.0], [0.01, 0.01, 0.03])]
    socket = [box([-0.02, -0.02, -0.01], [0.02, 0.02, 0.01])]
    details = insertion_overlap_details(plug, socket, insertion_depth=0.02, n_samples=5)
    # Penetration at dz: min(lateral 0.03, vertical 0.01 - dz) (the plug's floor sits at dz).
    np.testing.assert_allclose(details.per_dz, [0.01, 0.005, 0.0, -0.005, -0.01], atol=1e-12)
    assert details.worst_dz == 0.0
