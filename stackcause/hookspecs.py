"""Hook specifications for stackcause plugins.

A plugin is any module or object with functions named like the hooks below,
registered under the entry-point group ``stackcause``::

    [project.entry-points.stackcause]
    mybackend = "mypackage.stackcause_plugin"

The built-in MuJoCo and PyBullet backends in ``plugins/`` are plugins of exactly
this kind.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

PROJECT = "stackcause"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)

if TYPE_CHECKING:
    from .backends import BackendRegistry


@hookspec
def stackcause_register_backends(registry: "BackendRegistry") -> None:
    """Register the physics backend types this plugin provides.

    Called once when the plugin manager is built, for every plugin; call
    ``registry.register(BackendType(...))`` for each backend. Register even when
    the engine is not importable: the registry reports it as unavailable and a
    user who selects it is told what to install. Must not import the engine.
    Returns nothing; all implementations are called.
    """
