"""handprior for Blender: complete the hands of the selected armature's action.

3D Viewport > Sidebar (N) > handprior: choose where the hands come from (a running
`handprior serve`, or the handprior package installed on this machine), the rig
(detected, a preset, or a rig map file), the sampler options, then Complete Hands.
Wrist and finger rotations are keyed onto the action; finger bones are added where
the armature has none; the body's keys are left as they are. docs/integrations.md
has the details."""

bl_info = {
    "name": "handprior",
    "author": "handprior",
    "version": (0, 1, 0),
    "blender": (3, 4, 0),
    "location": "3D Viewport > Sidebar > handprior",
    "description": "Generate hand and finger motion for an armature's action with handprior",
    "category": "Animation",
}


def register() -> None:
    from . import ui

    ui.register()


def unregister() -> None:
    from . import ui

    ui.unregister()
