"""Backend registry and the plugin manager that fills it.

Plugins register backend *types* (name, what they need, how to load them);
configuration picks one by name. Engines are imported only when a backend is
created, so listing backends never needs MuJoCo or PyBullet installed.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable

import pluggy

from . import hookspecs
from .errors import BackendUnavailable, UnknownBackend
from .physics import PhysicsBackend

BUILTIN_PLUGINS = ("stackcause.plugins.mujoco_backend", "stackcause.plugins.pybullet_backend")


@dataclass(frozen=True)
class BackendType:
    """A physics backend a plugin provides.

    ``engine_modules`` are the modules that must import for the backend to work;
    ``install_hint`` tells a user what to install when they do not.
    ``factory`` builds a backend from its options (a dict from configuration).
    """

    name: str
    summary: str
    engine_modules: tuple[str, ...]
    install_hint: str
    factory: Callable[..., PhysicsBackend]
    options: dict[str, Any] = field(default_factory=dict)

    def available(self) -> bool:
        return not self.missing_modules()

    def missing_modules(self) -> list[str]:
        return [m for m in self.engine_modules if importlib.util.find_spec(m) is None]

    def require(self) -> "BackendType":
        """This type, if its engine is installed; else :class:`BackendUnavailable` saying what to install."""
        missing = self.missing_modules()
        if missing:
            raise BackendUnavailable(
                f"backend {self.name!r} needs the Python module {missing[0]!r}, which is not installed; "
                f"{self.install_hint}",
                field="backend",
            )
        return self

    def create(self, **options: Any) -> PhysicsBackend:
        return self.require().factory(**options)


class BackendRegistry:
    def __init__(self) -> None:
        self._types: dict[str, BackendType] = {}

    def register(self, backend_type: BackendType) -> None:
        if backend_type.name in self._types:
            raise ValueError(f"backend {backend_type.name!r} registered twice")
        self._types[backend_type.name] = backend_type

    def names(self) -> list[str]:
        return sorted(self._types)

    def get(self, name: str) -> BackendType:
        try:
            return self._types[name]
        except KeyError:
            known = ", ".join(self.names()) or "none"
            raise UnknownBackend(f"no backend named {name!r}; known backends: {known}", field="backend") from None

    def create(self, name: str, **options: Any) -> PhysicsBackend:
        return self.get(name).create(**options)


def build_plugin_manager(extra_plugins: tuple[object, ...] = ()) -> pluggy.PluginManager:
    """The one place plugins are found: built-ins by module, then entry points."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    for module_name in BUILTIN_PLUGINS:
        short = module_name.rsplit(".", 1)[-1].removesuffix("_backend")
        if pm.get_plugin(short) is None:
            pm.register(importlib.import_module(module_name), name=short)
    pm.load_setuptools_entrypoints(hookspecs.PROJECT)
    for plugin in extra_plugins:
        pm.register(plugin)
    return pm


def make_registry(pm: pluggy.PluginManager | None = None) -> BackendRegistry:
    registry = BackendRegistry()
    (pm or build_plugin_manager()).hook.stackcause_register_backends(registry=registry)
    return registry


@lru_cache(maxsize=1)
def default_registry() -> BackendRegistry:
    return make_registry()


def create_backend(name: str, **options: Any) -> PhysicsBackend:
    return default_registry().create(name, **options)


def require_backend(name: str) -> BackendType:
    """The installed backend type ``name``, checked without loading its engine:
    :class:`UnknownBackend` or :class:`BackendUnavailable` at once otherwise."""
    return default_registry().get(name).require()
