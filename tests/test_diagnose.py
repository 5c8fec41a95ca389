"""srsa_jax.tools.diagnose: the outcome names by hand, and the pair kinds of contacts by geom."""

import numpy as np

from envs.insertion import SuccessTolerances
from srsa_jax.tools import diagnose

DEPTH = 0.01  # m: a 10 mm-deep task with 0.5 mm clearance and its tolerances
TOLERANCES = SuccessTolerances(depth=0.001, lateral=0.0025, sink=0.0025)


def _classify(
    success=False, finite=True, slip=0.0, socket=0, table=0, height=0.0, lateral=0.0, tilt=0.0
):
    counts = {"plug-socket": socket, "plug-table": table, "plug-pad": 0}
    return diagnose.classify(
        success, finite, slip, counts, height, lateral, tilt, DEPTH, TOLERANCES
    )


def test_outcomes_by_hand():
    assert _classify(success=True, height=0.0005, lateral=0.001) == "inserted"
    assert _classify(success=True, finite=False) == "inserted, then nan"  # latched, then blew up
    assert _classify(success=True, height=0.05) == "inserted, then out"
    assert _classify(success=True, lateral=0.01) == "inserted, then out"
    assert _classify(success=True, height=-0.003) == "inserted, then out"  # then sank through
    assert _classify(finite=False) == "nan"
    assert _classify(socket=2, height=-0.003, lateral=0.001) == "through the socket"
    assert _classify(slip=0.004, table=3) == "slipped"
    assert _classify(slip=0.002, table=3) == "on table"
    assert _classify(table=1, tilt=40.0) == "on table"
    assert _classify(socket=3, tilt=7.0) == "tilted"
    assert _classify(socket=3, lateral=0.004) == "on the rim"
    assert _classify(lateral=0.004) == "off axis"
    assert _classify(socket=4, height=0.005, lateral=0.001, tilt=1.0) == "jammed"  # in the hole
    assert _classify(socket=4, height=0.0095, lateral=0.0002) == "on the rim"  # at the mouth
    assert _classify(height=0.01, lateral=0.001) == "hovering"


def test_pair_kinds_of_contacts():
    kinds = np.array([0, 1, 2, 3, 4, 1])  # geoms: other, plug, socket, table, pad, plug
    geom = np.array([[1, 2], [2, 5], [3, 1], [4, 5], [0, 1], [2, 3], [4, 4]])
    expected = [0, 0, 1, 2, -1, -1, -1]  # socket-table, other-plug and pad-pad are none of them
    np.testing.assert_array_equal(diagnose._pair_kind_index(kinds, geom), expected)
