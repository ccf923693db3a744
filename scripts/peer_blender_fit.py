# The paper's surface step in Blender; run by scripts/peer-blender-fit:
#   blender -b --factory-startup --python-exit-code 1 --python THIS -- POSED.glb SCAN.ply OUT.ply HAND LEVELS
# Shrinkwrap (the scan is a point cloud, so NEAREST_VERTEX on its 0.5 mm points stands in for
# nearest-surface) weighted by a vertex group (1 on the arm, HAND on the hand, blended by the
# skin weights of the hand's bones), then Subdivision Surface (Catmull-Clark, LEVELS), applied
# in that order as the paper does, exported as PLY (metres, the scan frame).
import sys

import numpy

# Debian's Blender 3.4 glTF importer still uses numpy.bool, which numpy 1.24 removed.
numpy.bool = bool

import bpy  # noqa: E402

posed, scan, out, hand, levels = sys.argv[sys.argv.index("--") + 1:][:5]
hand = float(hand)
levels = int(levels)

bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=posed)
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
assert len(meshes) == 1, f"expected one mesh in {posed}, got {len(meshes)}"
arm = meshes[0]
bpy.ops.import_mesh.ply(filepath=scan)
target = [o for o in bpy.data.objects if o.type == "MESH" and o != arm][0]
# The glTF importer turns glTF's +Y up into Blender's +Z up, (x, y, z) -> (x, -z, y); the PLY
# importer does not: turn the scan the same way (+90 deg about X), and export back with the
# inverse (forward -Z, up Y).
target.rotation_euler = (1.5707963267948966, 0.0, 0.0)
bpy.ops.object.select_all(action="DESELECT")
target.select_set(True)
bpy.context.view_layer.objects.active = target
bpy.ops.object.transform_apply(location=False, rotation=True, scale=False)
print(f"peer: {len(arm.data.vertices)} template vertices, {len(target.data.vertices)} scan points")

hand_groups = {g.index for g in arm.vertex_groups
               if g.name.startswith(("wrist", "metacarpal", "finger"))}
wmap = arm.vertex_groups.new(name="shrinkwrap")
for v in arm.data.vertices:
    h = sum(g.weight for g in v.groups if g.group in hand_groups)
    wmap.add([v.index], 1.0 - (1.0 - hand) * min(max(h, 0.0), 1.0), "REPLACE")

bpy.context.view_layer.objects.active = arm
# The imported armature modifier is the bind pose (identity here): drop it so the others apply
# to the mesh as posed.
for m in list(arm.modifiers):
    if m.type == "ARMATURE":
        arm.modifiers.remove(m)
sw = arm.modifiers.new("Shrinkwrap", "SHRINKWRAP")
sw.target = target
sw.wrap_method = "NEAREST_VERTEX"
sw.vertex_group = "shrinkwrap"
sub = arm.modifiers.new("Subdivision", "SUBSURF")
sub.levels = levels
sub.render_levels = levels
for name in ("Shrinkwrap", "Subdivision"):
    bpy.ops.object.modifier_apply(modifier=name)
bpy.ops.object.select_all(action="DESELECT")
arm.select_set(True)
bpy.ops.export_mesh.ply(filepath=out, use_selection=True, use_normals=True, use_uv_coords=False,
                        use_colors=False, use_mesh_modifiers=True, axis_forward="-Z", axis_up="Y")
print(f"peer: wrote {out} ({len(arm.data.vertices)} vertices after subdivision)")
