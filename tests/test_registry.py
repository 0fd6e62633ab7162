"""The component registry and its agreement with the config groups."""

from __future__ import annotations

import pytest

from dmm_align.cli.components import config_group_dir, print_components
from dmm_align.registry import AXES, Registry, all_axes


def test_register_and_get() -> None:
    registry = Registry("demo")

    @registry.register("a")
    class A: ...

    assert registry.get("a") is A
    assert registry.names() == ["a"]
    assert A.registry_name == "a"


def test_duplicate_name_is_an_error() -> None:
    registry = Registry("demo")

    @registry.register("a")
    class A: ...

    with pytest.raises(KeyError, match="already registered"):

        @registry.register("a")
        class B: ...


def test_unknown_name_lists_known_options() -> None:
    registry = Registry("demo")
    registry.register("alpha")(type("Alpha", (), {}))
    registry.register("beta")(type("Beta", (), {}))
    with pytest.raises(KeyError, match="unknown demo option 'gamma'; known options: alpha, beta"):
        registry.get("gamma")


@pytest.mark.parametrize("axis", list(AXES))
def test_registry_keys_equal_yaml_options(axis: str) -> None:
    registered = set(all_axes()[axis].names())
    options = {path.stem for path in config_group_dir(axis).glob("*.yaml")}
    assert registered, f"axis {axis} has no options"
    assert registered == options, f"{axis}: registry {sorted(registered)} != YAML options {sorted(options)}"


@pytest.mark.parametrize("axis", list(AXES))
def test_yaml_targets_are_the_registered_classes(axis: str) -> None:
    from omegaconf import OmegaConf

    registry = all_axes()[axis]
    for path in config_group_dir(axis).glob("*.yaml"):
        conf = OmegaConf.load(path)
        target = conf.reader._target_ if axis == "dataset" else conf._target_
        cls = registry.get(path.stem)
        assert target == f"{cls.__module__}.{cls.__qualname__}", path


def test_components_lists_every_axis(capsys: pytest.CaptureFixture[str]) -> None:
    assert print_components() == 0
    out = capsys.readouterr().out
    for axis, registry in all_axes().items():
        assert axis in out
        for name in registry.names():
            assert name in out


def test_components_unknown_axis(capsys: pytest.CaptureFixture[str]) -> None:
    assert print_components("nonsense") == 2
    assert "unknown axis 'nonsense'" in capsys.readouterr().err
