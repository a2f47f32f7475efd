"""Object geometry (spec §3.3): 2-D footprints, visual meshes, UVs and box collision pieces.

Everything is built from hand-written outlines (no mesh files, no downloads) and is deterministic.
Frame convention (vimajax/layout.py): origin at the centre of the bounding box, +z up; a mesh's
extents equal `ObjectType.extent` exactly. The code lives in three modules re-exported here:

* `vimajax.assets.outlines`   footprints of the kitting shapes and letters, bar outlines;
* `vimajax.assets.meshes`     visual meshes, UVs, silhouettes and the contact sheet;
* `vimajax.assets.collision`  box collision pieces ("hull" / "parts" modes) and their tables.
"""
from vimajax.assets.collision import (  # noqa: F401
    HULL_STRIPS, MAX_BOXES, MODES, box_table, collision_boxes, num_boxes)
from vimajax.assets.meshes import (  # noqa: F401
    _base_mesh, mesh_arrays, shapes_sheet, silhouette, visual_mesh, visual_uv)
from vimajax.assets.outlines import bars_outline, container_parts, footprint  # noqa: F401
