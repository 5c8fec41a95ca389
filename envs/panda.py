"""The Panda model shipped in assets/panda.xml and its names, limits and nominal posture."""

from pathlib import Path

import mujoco
import numpy as np

PANDA_XML = Path(__file__).resolve().parent.parent / "assets" / "panda.xml"

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_left", "finger_right")
ARM_ACTUATORS = tuple(f"torque{i}" for i in range(1, 8))
FINGER_ACTUATORS = ("grip_left", "grip_right")
FINGERTIP_SITE = "fingertip"
HAND_BODY = "hand"
PAD_GEOMS = ("left_pad", "right_pad")

# Craig (modified) DH parameters per joint: (a_{i-1}, d_i, alpha_{i-1}); then the flange offset.
DH_PARAMS = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
)
FLANGE_OFFSET = 0.107
HAND_YAW = -np.pi / 4  # hand mounted on the flange rotated -45 deg about z
FINGERTIP_OFFSET = 0.1034  # fingertip centre from the hand frame along its z

JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
FINGER_RANGE = (0.0, 0.04)

# Fingertip at about (0.56, 0, 0.40) pointing down, x along world x (the null-space target).
NOMINAL_QPOS = np.array([0.0, 0.0, 0.0, -1.87, 0.0, 1.8675, 0.785])


def load_panda_spec() -> mujoco.MjSpec:
    """The Panda as an MjSpec, ready to have a scene added around it."""
    return mujoco.MjSpec.from_file(str(PANDA_XML))


def load_panda_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(PANDA_XML))
