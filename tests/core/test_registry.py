"""The plugin manager and the stage registry (core/registry.py)."""

from __future__ import annotations

from typing import Literal

import pluggy
import pytest

from loopwatch import hookspecs
from loopwatch.errors import ParamError, PluginError
from loopwatch.hookspecs import hookimpl
from loopwatch.registry import BUILTIN_PLUGINS, DISABLE_AUTOLOAD_ENV, StageRegistry, get_plugin_manager, get_registry
from loopwatch.stages import StageBase


class GainEstimator(StageBase):
    """Test estimator with a number, a choice and a checked parameter.

    q (>= 0, process noise), mode ("a" or "b").
    """

    stage_kind = "estimator"
    stage_name = "test-gain"

    def __init__(self, q: float = 1.0, mode: Literal["a", "b"] = "a"):
        self.q = q
        self.mode = mode

    def check_params(self) -> None:
        if self.q < 0:
            raise ParamError("q", f"expected a positive number, got {self.q!r}")


class _Plugin:
    """A plugin object whose loopwatch_register_stages returns ``classes``."""

    def __init__(self, *classes: type):
        self.classes = list(classes)

    @hookimpl
    def loopwatch_register_stages(self):
        return self.classes


def _registry(*plugins: object) -> StageRegistry:
    return get_registry(autoload=False, extra_plugins=plugins)


def test_builtin_plugins_are_registered_through_the_register_stages_hook():
    pm = get_plugin_manager(autoload=False)
    impl_plugins = {pm.get_name(impl.plugin) for impl in pm.hook.loopwatch_register_stages.get_hookimpls()}
    assert set(BUILTIN_PLUGINS) <= impl_plugins
    registry = StageRegistry(pm)
    assert all(info.source in BUILTIN_PLUGINS for info in registry.infos())


def test_disable_autoload_env_skips_entry_point_loading(monkeypatch):
    calls = []
    monkeypatch.setattr(pluggy.PluginManager, "load_setuptools_entrypoints",
                        lambda self, group, name=None: calls.append(group) or 0)
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    get_plugin_manager()
    assert calls == []
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "0")
    get_plugin_manager()
    monkeypatch.delenv(DISABLE_AUTOLOAD_ENV)
    get_plugin_manager()
    assert calls == [hookspecs.PROJECT_NAME, hookspecs.PROJECT_NAME]


def test_duplicate_stage_names_are_refused_naming_both_sources():
    pm = get_plugin_manager(autoload=False)
    clone_class = type("OtherGainEstimator", (GainEstimator,), {"__doc__": "Same name, other plugin."})
    pm.register(_Plugin(GainEstimator), name="plugin-a")
    pm.register(_Plugin(clone_class), name="plugin-b")
    with pytest.raises(PluginError) as info:
        StageRegistry(pm)
    message = str(info.value)
    assert "duplicate estimator 'test-gain'" in message
    assert "plugin-a" in message and "plugin-b" in message
    assert "GainEstimator" in message and "OtherGainEstimator" in message


def test_duplicate_of_a_builtin_through_extra_plugins_names_the_builtin_module():
    registry = _registry()
    kind, name = next((i.kind, i.name) for i in registry.infos()) if registry.infos() else (None, None)
    if kind is None:
        pytest.skip("no built-in stage registered yet")
    builtin = registry.get(kind, name)
    impostor = type("Impostor", (), {"__doc__": "Impostor.", "stage_kind": kind, "stage_name": name,
                                      "__init__": lambda self: None})
    with pytest.raises(PluginError, match=rf"duplicate {kind} '{name}'.*{builtin.source}.*Impostor"):
        _registry(_Plugin(impostor))


def test_unknown_stage_is_refused_with_nearest_match_and_the_registered_list():
    registry = _registry(_Plugin(GainEstimator))
    with pytest.raises(PluginError) as info:
        registry.create("estimator", {"use": "test-gian"}, "pipeline.estimator")
    message = str(info.value)
    assert message.startswith("pipeline.estimator.use: unknown estimator 'test-gian'")
    assert "(did you mean 'test-gain'?)" in message
    assert "registered:" in message and "test-gain" in message.split("registered:")[1]


def test_unknown_parameter_is_refused_with_nearest_match_and_valid_names():
    registry = _registry(_Plugin(GainEstimator))
    with pytest.raises(PluginError) as info:
        registry.create("estimator", {"use": "test-gain", "qq": 1.0}, "pipeline.estimator")
    message = str(info.value)
    assert message.startswith("pipeline.estimator.qq: unknown parameter of estimator 'test-gain'")
    assert "(did you mean 'q'?)" in message
    assert message.endswith("valid: q, mode")


def test_type_coercion_error_names_the_key_path():
    registry = _registry(_Plugin(GainEstimator))
    with pytest.raises(PluginError, match=r"^pipeline\.estimator\.q: expected a number, got 'x'$"):
        registry.create("estimator", {"use": "test-gain", "q": "x"}, "pipeline.estimator")
    with pytest.raises(PluginError, match=r"^pipeline\.estimator\.mode: expected one of 'a', 'b', got 'c'$"):
        registry.create("estimator", {"use": "test-gain", "mode": "c"}, "pipeline.estimator")


def test_integer_config_value_widens_to_float():
    stage = _registry(_Plugin(GainEstimator)).create("estimator", {"use": "test-gain", "q": 2}, "pipeline.estimator")
    assert stage.q == 2.0 and isinstance(stage.q, float)


def test_check_params_param_error_becomes_plugin_error_with_the_key_path():
    registry = _registry(_Plugin(GainEstimator))
    with pytest.raises(PluginError, match=r"^pipeline\.estimator\.q: expected a positive number, got -1\.0$"):
        registry.create("estimator", {"use": "test-gain", "q": -1}, "pipeline.estimator")


def test_spec_of_round_trips_a_configured_stage():
    registry = _registry(_Plugin(GainEstimator))
    stage = registry.create("estimator", {"use": "test-gain", "q": 0.5, "mode": "b"})
    assert registry.spec_of(stage) == {"use": "test-gain", "q": 0.5, "mode": "b"}
    assert registry.create("estimator", registry.spec_of(stage)).get_params() == stage.get_params()


def test_a_stage_with_an_unknown_kind_is_refused_naming_the_plugin():
    bad = type("Bad", (), {"stage_kind": "predictor", "stage_name": "bad", "__init__": lambda self: None})
    with pytest.raises(PluginError, match=r"'Bad' has stage_kind 'predictor'; expected one of regime_detector"):
        _registry(_Plugin(bad))


def test_a_hookimpl_naming_fewer_arguments_than_the_spec_is_called_through_pluggy():
    """specs/hooks.md: a hook may grow an argument. The spec of loopwatch_register_stages
    has one (stage_kinds); an implementation naming none, or only it, works."""
    import inspect

    from loopwatch.stages import STAGE_KINDS

    assert list(inspect.signature(hookspecs.loopwatch_register_stages).parameters) == ["stage_kinds"]
    seen = []

    class Aware:
        @hookimpl
        def loopwatch_register_stages(self, stage_kinds):
            seen.append(stage_kinds)
            return [GainEstimator] if "estimator" in stage_kinds else []

    old_style = _Plugin(type("Other", (GainEstimator,), {"stage_name": "test-other", "__doc__": "x."}))
    assert list(inspect.signature(old_style.loopwatch_register_stages).parameters) == []  # fewer than the spec
    registry = _registry(Aware(), old_style)
    assert seen == [STAGE_KINDS]
    assert registry.get("estimator", "test-gain").cls is GainEstimator
    assert registry.get("estimator", "test-other").cls.__name__ == "Other"


def test_the_registry_calls_the_hook_through_its_hook_caller():
    """A wrapper around the hook sees every plugin's call (impl.function() would bypass it)."""
    calls = []

    class Wrapper:
        @hookimpl(wrapper=True)
        def loopwatch_register_stages(self, stage_kinds):
            result = yield
            calls.append(len(result))
            return result

    pm = get_plugin_manager(autoload=False, extra_plugins=[Wrapper(), _Plugin(GainEstimator)])
    registry = StageRegistry(pm)
    assert len(calls) == len(BUILTIN_PLUGINS) + 1  # one call per plugin, each one result
    assert set(calls) == {1}
    assert registry.get("estimator", "test-gain").source != registry.get("indicator", "loss-ratio").source
