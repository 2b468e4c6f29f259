"""The built-in MuJoCo physics backend, as a stackcause plugin.

Registers the backend type ``mujoco``. Importing this module does not import
MuJoCo: the engine (``stackcause.plugins.mujoco_engine``) loads when a backend is created,
so listing backends works without MuJoCo installed.
"""

from __future__ import annotations

from typing import Any

from stackcause.backends import BackendType
from stackcause.hookspecs import hookimpl
from stackcause.physics import PhysicsBackend

OPTIONS = {
    "timestep_s": "integration step in seconds (default 0.01)",
    "solref": "contact (time constant s, damping ratio); time constant >= 2 * timestep_s (default [0.02, 1])",
    "solimp": "contact impedance (dmin, dmax, width m) (default [0.999, 0.9999, 0.001])",
    "contact_margin_m": "contact inflation that keeps resting faces in contact (default 2e-4)",
    "contact_preload_m": "how far outside the true top/bottom faces contact starts (default 1e-6)",
    "table_friction": "friction of the table; default: each block's own friction",
    "iterations": "Newton solver iterations (default 100)",
    "tolerance": "Newton solver tolerance (default 1e-8)",
    "threads": "threads for batched stepping, 0 = all CPUs (default 1)",
    "driver": "'batch' (mujoco.batch) or 'loop' (plain mj_step loop, the reference)",
    "max_batch": "most rollouts stepped together (default 1024)",
    "model_cache_size": "compiled scenes kept (default 32)",
}


def create(**options: Any) -> PhysicsBackend:
    """A MuJoCo backend; raises InvalidInput (also a ValueError) naming a bad option."""
    from stackcause.plugins.mujoco_engine import MujocoBackend

    return MujocoBackend(**options)


@hookimpl
def stackcause_register_backends(registry: Any) -> None:
    registry.register(
        BackendType(
            name="mujoco",
            summary="MuJoCo 4 rigid boxes, stiff contacts, native batched stepping (mujoco.batch)",
            engine_modules=("mujoco",),
            install_hint="install it with: pip install 'stackcause[mujoco]'",
            factory=create,
            options=dict(OPTIONS),
        )
    )
