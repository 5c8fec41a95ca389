"""The task: one plug and socket pair with everything the simulator and the features need.

Frames: every mesh and convex piece is in the task frame, z up, socket base at z = 0, with the plug
at its assembled pose (fully inserted), as in the AutoMate assets. The plug body's frame is the task
frame at assembly, so the plug's assembled pose relative to the socket is the identity.
"""

import dataclasses

import numpy as np
import trimesh


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    id: str
    source: str  # "procedural" or "automate"
    shape: str  # procedural family name ("hexagon", "star", ...) or "automate"
    geometry_id: str  # tasks that differ only in friction or clearance share this
    plug_mesh: trimesh.Trimesh
    socket_mesh: trimesh.Trimesh
    plug_pieces: tuple[np.ndarray, ...]  # convex pieces, each (V, 3) hull vertices, V <= 32
    socket_pieces: tuple[np.ndarray, ...]
    insertion_depth: float  # m the plug travels along +z from fully inserted until free
    clearance: float  # m, per side
    friction: float
    plug_mass: float  # kg
    grasp_pose: np.ndarray  # (7,) fingertip frame in the plug frame: x y z qw qx qy qz
    hole_opening: float = 0.0  # m the socket pieces were moved apart to keep the hole open

    def summary(self) -> dict:
        """The numbers `srsa tasks show` prints."""
        return {
            "id": self.id,
            "source": self.source,
            "shape": self.shape,
            "geometry_id": self.geometry_id,
            "insertion_depth_mm": round(self.insertion_depth * 1e3, 3),
            "clearance_mm": round(self.clearance * 1e3, 3),
            "friction": self.friction,
            "plug_mass_g": round(self.plug_mass * 1e3, 3),
            "plug_extent_mm": [round(v * 1e3, 2) for v in self.plug_mesh.extents],
            "socket_extent_mm": [round(v * 1e3, 2) for v in self.socket_mesh.extents],
            "plug_pieces": len(self.plug_pieces),
            "socket_pieces": len(self.socket_pieces),
            "max_piece_vertices": int(max(len(p) for p in self.plug_pieces + self.socket_pieces)),
            "grasp_pose": [round(float(v), 5) for v in self.grasp_pose],
            "hole_opening_mm": round(self.hole_opening * 1e3, 3),
        }
