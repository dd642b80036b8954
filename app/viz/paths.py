"""The recording's names: its application id, its two timelines and how a label becomes an entity path part.

Shared by the recording (``app.viz.recording``), its layout (``app.viz.blueprint``), the epochs' entities and the
compare tool, so that a view and the data it shows name the same paths.
"""

from __future__ import annotations

import rerun as rr

APP_ID = "rlbmi"
TRIAL = "trial"
TIME = "time"

ROBOT = "lbr_iiwa"
"""The URDF's robot name: the loader logs its meshes under ``arm/<robot>/visual_geometries`` and
``arm/<robot>/collision_geometries``; only the visual ones are shown (both drawn z-fight)."""
COLLISION_MESHES = f"arm/{ROBOT}/collision_geometries"


def part(name: str) -> str:
    """``name`` (a target label, an action name) as one escaped entity path part (Rerun's own escaping)."""
    return rr.escape_entity_path_part(str(name))
