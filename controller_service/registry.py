"""Find controllers by name: the built-ins and any declared under the entry-point group
``nanowire_twin.controllers`` (value ``module:Class``, a Controller subclass)."""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from controller_service.base import Controller

ENTRY_POINT_GROUP = "nanowire_twin.controllers"

BUILTIN = {
    "zero": "controller_service.base:ZeroController",
    "two-stage": "controller_service.two_stage:TwoStageController",
    "mpc": "controller_service.mpc:MPCController",
    "independent": "controller_service.independent:IndependentController",
}


class UnknownControllerError(LookupError):
    pass


def _load(target: str) -> type[Controller]:
    module, _, attr = target.partition(":")
    cls = getattr(importlib.import_module(module), attr)
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise TypeError(f"{target} is not a Controller subclass")
    return cls


def _plugins() -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available() -> list[str]:
    """Names of every controller that can be created, built-ins first."""
    return list(BUILTIN) + sorted(set(_plugins()) - set(BUILTIN))


def controller_class(name: str) -> type[Controller]:
    if name in BUILTIN:
        return _load(BUILTIN[name])
    plugins = _plugins()
    if name in plugins:
        return _load(plugins[name])
    raise UnknownControllerError(f"unknown controller {name!r}; available: {', '.join(available())}")


def create(name: str) -> Controller:
    """A new instance of the controller registered as name."""
    return controller_class(name)()
