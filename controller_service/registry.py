"""Find controllers and estimators by name: the built-ins and any declared under the entry-point
groups ``nanowire_twin.controllers`` and ``nanowire_twin.estimators`` (value ``module:Class``, a
Controller or an Estimator subclass)."""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from controller_service.base import Controller

ENTRY_POINT_GROUP = "nanowire_twin.controllers"
ESTIMATOR_GROUP = "nanowire_twin.estimators"

BUILTIN = {
    "zero": "controller_service.base:ZeroController",
    "two-stage": "controller_service.two_stage:TwoStageController",
    "mpc": "controller_service.mpc:MPCController",
    "independent": "controller_service.independent:IndependentController",
    "excitation": "controller_service.excitation:ExcitationController",
}


ESTIMATORS = {
    "none": "controller_service.estimation:NoEstimator",
    "rls": "controller_service.estimation:RLSEstimator",
}


class UnknownControllerError(LookupError):
    pass


def _load(target: str, base: type = Controller) -> type:
    module, _, attr = target.partition(":")
    cls = getattr(importlib.import_module(module), attr)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise TypeError(f"{target} is not a {base.__name__} subclass")
    return cls


def _plugins(group: str = ENTRY_POINT_GROUP) -> dict[str, str]:
    return {ep.name: ep.value for ep in entry_points(group=group)}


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


def available_estimators() -> list[str]:
    """Names of every estimator, built-ins first."""
    return list(ESTIMATORS) + sorted(set(_plugins(ESTIMATOR_GROUP)) - set(ESTIMATORS))


def check_estimator(name, where: str = "controller.estimator") -> None:
    """ValueError naming ``where`` unless name is a registered estimator."""
    if not isinstance(name, str) or name not in available_estimators():
        raise ValueError(f"{where}: unknown estimator {name!r}; available: {', '.join(available_estimators())}")


def create_estimator(name: str):
    """A new instance of the estimator registered as name."""
    from controller_service.estimation import Estimator

    check_estimator(name)
    target = ESTIMATORS.get(name) or _plugins(ESTIMATOR_GROUP)[name]
    return _load(target, Estimator)()
