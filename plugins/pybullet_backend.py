"""The PyBullet physics backend as a stackcause plugin.

Registering it does not import pybullet: the engine module
(:mod:`stackcause.plugins.pybullet_engine`) is imported when a backend is created, so the
registry can list this backend, and say what to install, on a machine without
PyBullet.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from stackcause.backends import BackendType
from stackcause.hookspecs import hookimpl

if TYPE_CHECKING:
    from stackcause.backends import BackendRegistry
    from stackcause.physics import PhysicsBackend


def create(**options: Any) -> "PhysicsBackend":
    """A :class:`stackcause.plugins.pybullet_engine.PybulletBackend` with these options.

    Options: ``timestep_s``, ``solver_iterations``, ``contact_erp``,
    ``solver_residual_threshold``, ``contact_breaking_threshold_m``,
    ``gravity_m_s2``; unknown or out-of-range
    options raise :class:`stackcause.errors.InvalidInput` naming the option.
    """
    from stackcause.plugins.pybullet_engine import PybulletBackend

    return PybulletBackend(**options)


@hookimpl
def stackcause_register_backends(registry: "BackendRegistry") -> None:
    registry.register(
        BackendType(
            name="pybullet",
            summary="PyBullet (Bullet 3) rigid bodies, one fresh DIRECT-mode world per rollout",
            engine_modules=("pybullet",),
            install_hint="install it with: pip install 'stackcause[pybullet]'",
            factory=create,
            options={
                "timestep_s": "physics step in seconds (default 1/480)",
                "solver_iterations": "constraint solver iterations per step (default 100)",
                "contact_erp": "contact error reduction per step (default 0.3)",
                "solver_residual_threshold": "solver early-exit residual (default 1e-7, Bullet's own)",
                "contact_breaking_threshold_m": "contact processing distance (default 0.02, Bullet's own)",
                "gravity_m_s2": "gravity magnitude, pointing -z (default 9.81)",
            },
        )
    )
