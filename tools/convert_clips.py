"""Convert BVH clips to FBX and GLB with Blender, for actnet's import tests.

Blender (``pip install bpy==4.2.*`` on Python 3.11, or the Blender application) imports each BVH
as an armature with its animation, cuts it to ``--seconds``, and exports it with the stock FBX
and glTF exporters (every frame baked, no key reduction). The result is what a user gets from
a game tool, written by software that is not actnet.

    python tools/convert_clips.py CLIP.bvh... --out tests/data/formats --seconds 1.0

Run under Blender's Python (``blender -b -P tools/convert_clips.py -- CLIP.bvh ...`` also works).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import bpy  # Blender's Python module


def _arguments() -> argparse.Namespace:
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clips", nargs="+", type=Path, help="BVH files")
    parser.add_argument("--out", type=Path, required=True, help="folder for the .fbx and .glb files")
    parser.add_argument("--seconds", type=float, default=1.0, help="length kept from the start of each clip")
    return parser.parse_args(argv)


def _import_bvh(path: Path, seconds: float) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(
        filepath=str(path), global_scale=1.0, frame_start=1, use_fps_scale=False,
        update_scene_fps=True, update_scene_duration=True, rotate_mode="NATIVE",
    )  # fmt: skip
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    scene.frame_start = 1
    scene.frame_end = min(scene.frame_end, 1 + round(seconds * fps))


def _export(stem: str, out: Path) -> None:
    bpy.ops.export_scene.fbx(
        filepath=str(out / f"{stem}.fbx"), object_types={"ARMATURE"}, add_leaf_bones=False,
        bake_anim=True, bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False,
        bake_anim_force_startend_keying=True, bake_anim_step=1.0, bake_anim_simplify_factor=0.0,
    )  # fmt: skip
    bpy.ops.export_scene.gltf(
        filepath=str(out / f"{stem}.glb"), export_format="GLB", export_animations=True,
        export_force_sampling=True, export_frame_step=1, export_optimize_animation_size=False,
        export_def_bones=False, export_leaf_bone=False, export_frame_range=True,
    )  # fmt: skip


def main() -> None:
    args = _arguments()
    args.out.mkdir(parents=True, exist_ok=True)
    for clip in args.clips:
        _import_bvh(clip, args.seconds)
        _export(clip.stem, args.out)
        print(f"{clip} -> {args.out / clip.stem}.fbx, .glb")


if __name__ == "__main__":
    main()
