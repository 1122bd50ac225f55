"""Feature front ends by name (hloc-style registry): name -> (class, default settings, presets).

    from frontend.features import create_frontend, available
    fe = create_frontend(cfg.features)          # FeaturesConfig; cfg.name picks the entry
    f0, f1 = fe.extract_pair(left, right)
    m = fe.match(f0, f1)

Settings are resolved in this order, later wins: the class's `default_conf`, the registry
entry's settings, the preset (`cfg.preset`), then every FeaturesConfig field whose value differs
from its default (so a preset replaces what the user left at the defaults, and anything the user
changed overrides the preset). The resolved settings are `fe.conf`.

Classes are registered by import path so that importing this package stays cheap (no torch
until a learned front end is created).
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass, field
from typing import Any

from frontend.config import FeaturesConfig
from frontend.features.base import FeatureFrontend, FeatureFrontendError, resolve_device

log = logging.getLogger(__name__)

__all__ = ["FeatureFrontend", "FeatureFrontendError", "available", "create_frontend", "presets", "register"]


@dataclass
class _Entry:
    cls: type | str                 # a class or "module:Class"
    default_conf: dict[str, Any] = field(default_factory=dict)
    presets: dict[str, dict[str, Any]] = field(default_factory=dict)

    def load(self) -> type:
        if isinstance(self.cls, str):
            mod, _, attr = self.cls.partition(":")
            self.cls = getattr(importlib.import_module(mod), attr)
        return self.cls


_REGISTRY: dict[str, _Entry] = {}

# FeaturesConfig fields that are not model settings
_NOT_SETTINGS = {"name", "preset", "device"}


def register(name: str, cls: type | str, default_conf: dict[str, Any] | None = None,
             presets: dict[str, dict[str, Any]] | None = None, *, replace: bool = False) -> None:
    """Add a front end under `name` (a FeatureFrontend subclass or its "module:Class" path)."""
    if name in _REGISTRY and not replace:
        raise FeatureFrontendError(f"feature front end {name!r} is already registered")
    _REGISTRY[name] = _Entry(cls, dict(default_conf or {}), {k: dict(v) for k, v in (presets or {}).items()})


def available() -> list[str]:
    """Registered front-end names, in registration order."""
    return list(_REGISTRY)


def presets(name: str) -> list[str]:
    return list(_entry(name).presets)


def descriptor_kind(name: str) -> str:
    """"float" or "binary": the descriptors of front end `name` (its class is imported, no network loaded)."""
    return _entry(name).load().descriptor_kind


def uses_torch(name: str) -> bool:
    """Does front end `name` run a network (its class is imported, no network loaded)?"""
    return getattr(_entry(name).load(), "uses_torch", True)


def _entry(name: str) -> _Entry:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise FeatureFrontendError(f"unknown feature front end features.name={name!r}; "
                                   f"available: {', '.join(available())}") from None


def resolve_conf(cfg: FeaturesConfig) -> dict[str, Any]:
    """The settings a front end gets for `cfg` (see the module docstring for the order)."""
    entry = _entry(cfg.name)
    cls = entry.load()
    values = cfg.model_dump()
    defaults = {k: f.get_default(call_default_factory=True) for k, f in type(cfg).model_fields.items()}
    explicit = {k: v for k, v in values.items() if k not in _NOT_SETTINGS and v != defaults[k]}
    conf: dict[str, Any] = {k: v for k, v in values.items() if k not in _NOT_SETTINGS and v is not None}
    conf.update(getattr(cls, "default_conf", {}))
    conf.update(entry.default_conf)
    if cfg.preset is not None:
        if cfg.preset not in entry.presets:
            known = ", ".join(entry.presets) or "none"
            raise FeatureFrontendError(f"unknown features.preset={cfg.preset!r} for {cfg.name!r}; "
                                       f"presets of {cfg.name}: {known}")
        conf.update(entry.presets[cfg.preset])
    conf.update(explicit)
    return conf


def create_frontend(cfg: FeaturesConfig | None = None, **overrides: Any) -> FeatureFrontend:
    """Build the front end named by `cfg.name` (keyword overrides replace FeaturesConfig fields)."""
    cfg = cfg if cfg is not None else FeaturesConfig()
    if overrides:
        cfg = cfg.model_copy(update=overrides)
        cfg = FeaturesConfig.model_validate(cfg.model_dump())
    entry = _entry(cfg.name)
    cls = entry.load()
    conf = resolve_conf(cfg)
    device = resolve_device(cfg.device) if getattr(cls, "uses_torch", True) else "cpu"
    fe = cls(cfg.name, conf, device)
    log.debug("created %r", fe)
    return fe


register("aliked+lightglue", "frontend.features.lightglue:AlikedLightGlue",
         presets={"aliked-n32": {"model_name": "aliked-n32"}, "aliked-t16": {"model_name": "aliked-t16"},
                  "max": {"max_keypoints": 2048}})
register("disk+lightglue", "frontend.features.lightglue:DiskLightGlue")
register("superpoint+superglue", "frontend.features.superglue:SuperPointSuperGlue",
         presets={"outdoor_recommended": {"max_keypoints": 2048, "nms_radius": 3},
                  "original": {}})
register("orb+bf", "frontend.features.orb:OrbBruteForce")
