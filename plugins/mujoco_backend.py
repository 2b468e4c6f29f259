"""MuJoCo physics backend plugin (registers without importing mujoco)."""

from __future__ import annotations

from typing import Any

from stackcause.backends import BackendType
from stackcause.hookspecs import hookimpl


def create(**options: Any):
    from plugins.mujoco_engine import MujocoBackend

    return MujocoBackend(**options)


@hookimpl
def stackcause_register_backends(registry) -> None:
    registry.register(
        BackendType(
            name="mujoco",
            summary="MuJoCo rigid-body engine",
            engine_modules=("mujoco",),
            install_hint="install it with: pip install 'mujoco>=3.2'",
            factory=create,
        )
    )
