"""Carving hulls around the insertion path (srsa_jax.tasks.carve), on meshes made here."""

import numpy as np
import pytest
import trimesh

from srsa_jax.tasks import carve
from srsa_jax.tasks.automate import surface_points
from srsa_jax.tasks.decompose import simplify_hull
from srsa_jax.tasks.overlap import insertion_overlap

TOL = 2e-4


def box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(
        extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2)
    )


def round_peg_in_tube(clearance=3e-4):
    """A 10 mm round peg (bottom at z = 2 mm) in a 20 mm tube on a floor; the tube's quarters'
    hulls bridge the hole (like coacd hulls would), 1.5 mm deep into the peg's path."""
    r, outer = 5e-3, 10e-3
    peg = trimesh.creation.cylinder(radius=r, height=0.043, sections=64)
    peg.apply_translation([0, 0, 0.002 + 0.0215])
    tube = trimesh.creation.annulus(r_min=r + clearance, r_max=outer, height=0.018, sections=64)
    tube.apply_translation([0, 0, 0.011])
    floor = box([-outer, -outer, 0.0], [outer, outer, 0.002])
    socket = trimesh.util.concatenate([tube, floor])
    quarters = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            v = tube.vertices
            quarters.append(v[(sx * v[:, 0] >= -1e-9) & (sy * v[:, 1] >= -1e-9)])
    quarters.append(floor.vertices)
    plug_piece = simplify_hull(peg.vertices, 32).vertices  # inside the peg
    return peg, socket, [plug_piece], quarters


def test_round_hole_is_carved_open_without_losing_wall():
    peg, socket, plug_pieces, socket_pieces = round_peg_in_tube()
    depth = 0.016
    assert insertion_overlap(plug_pieces, socket_pieces, depth) > 1e-3  # the bridges
    socket_points, _ = surface_points(socket, 3e-4, seed=0, max_points=200_000)
    plug_points, _ = surface_points(peg, 3e-4, seed=1, max_points=200_000)
    result = carve.keep_hole_open(
        plug_pieces, socket_pieces, depth, socket_points, plug_points, TOL, 8, 24
    )
    assert insertion_overlap(result.plug_pieces, result.socket_pieces, depth) <= TOL
    assert result.overlap_after <= TOL
    assert result.opening <= TOL  # the tube wall stays within 0.2 mm of the pieces
    assert len(result.socket_pieces) <= 24
    assert all(4 <= len(p) <= 32 for p in result.plug_pieces + result.socket_pieces)


def test_split_pieces_clear_the_sweep_by_their_face():
    _, socket, plug_pieces, socket_pieces = round_peg_in_tube()
    sweeps = carve.make_sweeps(plug_pieces, 0.016)
    points, _ = surface_points(socket, 3e-4, seed=0, max_points=200_000)
    parts, dropped = carve.carve_piece(socket_pieces[0], points, sweeps, TOL)
    assert len(dropped) == 0  # no real wall inside the peg's path
    assert len(parts) >= 2  # a quarter of a round wall needs more than one flat face
    assert all(carve.fits(p, sweeps, TOL) for p in parts)


def test_plug_hull_bulging_into_a_wall_is_carved():
    """A peg with a hook that hangs outside the socket's +x wall: the hull of the whole plug
    holds the wall; carving leaves pieces whose sweeps hold no wall."""
    stem = box([-0.005, -0.005, 0.002], [0.005, 0.005, 0.045])
    arm = box([0.005, -0.005, 0.040], [0.012, 0.005, 0.045])
    hook = box([0.0105, -0.005, 0.012], [0.012, 0.005, 0.040])
    plug = trimesh.util.concatenate([stem, arm, hook])
    wall = box([0.0055, -0.0095, 0.0], [0.0095, 0.0095, 0.020])
    depth = 0.018
    socket_points, _ = surface_points(wall, 3e-4, seed=0, max_points=100_000)
    plug_points, _ = surface_points(plug, 3e-4, seed=1, max_points=100_000)
    hull = plug.convex_hull.vertices
    assert not carve.sweep_holds_no_points(hull, depth, socket_points, TOL)
    result = carve.carve_plug([hull], socket_points, plug_points, depth, TOL, budget=8)
    assert result.carved == 1 and result.dropped_points == 0
    assert 2 <= len(result.pieces) <= 8
    for piece in result.pieces:
        assert carve.sweep_holds_no_points(piece, depth, socket_points, TOL)


def test_near_path_keeps_the_walls_and_leaves_the_outside():
    peg, socket, _, _ = round_peg_in_tube()
    socket_points, _ = surface_points(socket, 5e-4, seed=0, max_points=50_000)
    plug_points, _ = surface_points(peg, 5e-4, seed=1, max_points=50_000)
    near = carve.near_path(socket_points, plug_points, 0.016, radius=2e-3)
    radius = np.linalg.norm(socket_points[:, :2], axis=1)
    assert near[(radius < 5.5e-3) & (socket_points[:, 2] > 0.003)].all()  # hole wall
    assert not near[radius > 9.9e-3].any()  # outside of the tube


@pytest.mark.parametrize("lift", [0.0, 0.01])
def test_fits_agrees_with_the_exact_overlap(lift):
    cube = box([0, 0, 0], [0.01, 0.01, 0.01]).vertices
    sweeps = carve.make_sweeps([cube], lift)
    assert carve.fits(cube + [0.0101, 0, 0], sweeps, TOL)
    assert carve.fits(cube + [0.0099, 0, 0], sweeps, TOL)  # 0.1 mm overlap
    assert not carve.fits(cube + [0.0095, 0, 0], sweeps, TOL)


def test_simplify_for_fit_keeps_a_curved_wall():
    """A thick tube quarter with 64 sections per turn: 32 vertices cannot hold its inner wall
    to 0.1 mm in one hull, so the piece is halved (each half <= 32 vertices, wall kept)."""
    r = 0.02
    tube = trimesh.creation.annulus(r_min=r, r_max=r + 0.004, height=0.01, sections=256)
    v = tube.vertices
    quarter = v[(v[:, 0] >= -1e-9) & (v[:, 1] >= -1e-9)]
    wall = quarter[np.linalg.norm(quarter[:, :2], axis=1) < r + 1e-6]
    peg = trimesh.creation.cylinder(radius=r - 3e-4, height=0.01, sections=64).vertices
    parts = carve.simplify_for_fit(quarter, wall, peg, 0.0, TOL, max_vertices=32)
    assert all(len(p) <= 32 for p in parts)
    from srsa_jax.tasks.decompose import _lost_depth

    assert _lost_depth([quarter], parts, wall) <= TOL
