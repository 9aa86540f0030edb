"""CANOR for Blender: rig an unrigged mesh into blob empties, keyframe them, bake a
mesh-cache animation; in the UI, headless (``blender -b``) and from ``blender -c canor_repose``.

The logic lives in ``canor_core`` (imported lazily: the add-on registers before torch is
ever imported). Scripts use ``canor_blender.api``; see README.md.
"""

import bpy

from . import cli, operators, preview, props, ui

CLASSES = (*props.CLASSES, *operators.CLASSES, *ui.CLASSES)
CLI_COMMAND = "canor_repose"
_cli_handle = None


def register() -> None:
    global _cli_handle
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    props.attach()
    preview.attach()
    _cli_handle = bpy.utils.register_cli_command(CLI_COMMAND, cli.main)


def unregister() -> None:
    global _cli_handle
    if _cli_handle is not None:
        bpy.utils.unregister_cli_command(_cli_handle)
        _cli_handle = None
    preview.detach()
    props.detach()
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
