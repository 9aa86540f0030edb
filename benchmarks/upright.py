"""Each bundled sample written as a Y-up OBJ (as OBJ files are) and imported with Blender's
importer, which keeps the vertices as written and stands the object up by its transform: the
rig's fit (Auto's score for the model Auto picks) when the mesh is read in its object space
(lying on its back) and as *Rig* reads it now, upright (``canor_blender.api.upright_turn``).

    python benchmarks/upright.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import bpy  # noqa: E402

import canor_blender  # noqa: E402
from canor_blender import api, models  # noqa: E402
from canor_core import bundled_models  # noqa: E402


def main() -> int:
    canor_blender.register()
    print("| sample | read in object space (lying) | as rigged (upright) | rig turn |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in bundled_models().items():
            mesh = trimesh.load(path.with_suffix(".sample.ply"), process=False)
            v = np.asarray(mesh.vertices)
            obj_file = Path(tmp) / f"{name}.obj"
            y_up = np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1)  # Blender's Z-up -> Y-up
            trimesh.Trimesh(y_up, mesh.faces, process=False).export(obj_file)
            bpy.ops.wm.read_homefile(use_empty=True)
            bpy.ops.wm.obj_import(filepath=str(obj_file))
            obj = bpy.context.selected_objects[0]
            verts, tris = api.mesh_arrays(obj)
            lying = models.rank_models(verts, tris)[0]
            root = api.rig_object(obj, models.AUTO)
            turn = api.rig_turn(root).astype(int).tolist()
            print(f"| {name} | {lying[0]} {lying[1]:.3f} | {root.canor.model} {root['canor_fit']:.3f} | {turn} |",
                  flush=True)
    canor_blender.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main())
