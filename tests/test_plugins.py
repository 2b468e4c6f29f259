"""Backends are pluggy plugins found through the `stackcause` entry-point group."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from stackcause import hookspecs
from stackcause.backends import BackendRegistry, BackendType, build_plugin_manager, default_registry, make_registry
from stackcause.errors import BackendUnavailable, UnknownBackend
from stackcause.hookspecs import hookimpl
from stackcause.physics import PhysicsBackend


def test_builtin_backends_are_registered_and_available():
    registry = default_registry()
    assert {"mujoco", "pybullet"} <= set(registry.names())
    assert registry.get("mujoco").available() and registry.get("pybullet").available()


def test_an_unknown_backend_names_the_known_ones():
    with pytest.raises(UnknownBackend) as info:
        default_registry().create("havok")
    assert info.value.field == "backend"
    assert "mujoco" in info.value.message and "pybullet" in info.value.message


def test_a_backend_whose_engine_is_missing_registers_and_says_what_to_install():
    class Plugin:
        @hookimpl
        def stackcause_register_backends(self, registry):
            registry.register(BackendType("ode", "Open Dynamics Engine", ("no_such_engine_module",),
                                          "install it with: pip install ode-engine", factory=lambda **kw: None))

    registry = make_registry(build_plugin_manager(extra_plugins=(Plugin(),)))
    assert "ode" in registry.names() and not registry.get("ode").available()
    with pytest.raises(BackendUnavailable) as info:
        registry.create("ode")
    assert "pip install ode-engine" in info.value.message


def test_a_third_party_backend_installs_through_the_entry_point_group(tmp_path, monkeypatch):
    pkg = tmp_path / "toy_backend.py"
    pkg.write_text(textwrap.dedent('''
        import numpy as np
        from stackcause.backends import BackendType
        from stackcause.hookspecs import hookimpl
        from stackcause.physics import PhysicsBackend, RolloutOutcomes

        class AlwaysStands(PhysicsBackend):
            name = "always-stands"
            def simulate(self, scene, poses, settings):
                return RolloutOutcomes.empty(len(poses), scene.n_blocks)

        @hookimpl
        def stackcause_register_backends(registry):
            registry.register(BackendType("always-stands", "a third-party toy", ("numpy",), "", AlwaysStands))
    '''))
    dist = tmp_path / "toy_backend-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-backend\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[stackcause]\ntoy = toy_backend\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry = make_registry(build_plugin_manager())
    assert "always-stands" in registry.names()
    from tests.towers import aligned

    be = registry.create("always-stands")
    out = be.simulate(aligned(2).scene, aligned(2).poses[None], None)
    assert isinstance(be, PhysicsBackend) and not out.fell.any()


def test_registering_a_name_twice_is_an_error():
    registry = BackendRegistry()
    bt = BackendType("x", "", (), "", factory=lambda **kw: None)
    registry.register(bt)
    with pytest.raises(ValueError):
        registry.register(bt)


def test_every_hook_is_documented_with_its_calling_contract():
    pm = build_plugin_manager()
    for name in dir(pm.hook):
        if name.startswith("stackcause_"):
            doc = getattr(hookspecs, name).__doc__
            assert doc and "Called" in doc and "Returns" in doc


def test_builtin_plugins_do_not_import_their_engines_at_registration():
    code = "import sys; from stackcause.backends import default_registry; default_registry(); " \
           "print('mujoco' in sys.modules, 'pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_a_worker_for_an_unknown_backend_exits_with_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "stackcause.cli", "worker", "--backend", "havok"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "no backend named 'havok'" in out.stderr
