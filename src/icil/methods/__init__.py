"""The registry of imitation methods: a name maps to one class in one file."""

from __future__ import annotations

import importlib

from icil.errors import IcilError
from icil.methods.method import DataSpec, Method, MethodConfig

METHODS: dict[str, str] = {
    "bc": "icil.methods.bc:BC",
    "bc-irm": "icil.methods.bc:BCIRM",
    "rcal": "icil.methods.rcal:RCAL",
    "rcal-irm": "icil.methods.rcal:RCALIRM",
    "edm": "icil.methods.edm:EDM",
    "edm-irm": "icil.methods.edm:EDMIRM",
    "valuedice": "icil.methods.valuedice:ValueDICE",
    "valuedice-irm": "icil.methods.valuedice:ValueDICEIRM",
    "bc-vrex": "icil.methods.vrex:BCVREx",
    "bc-groupdro": "icil.methods.groupdro:BCGroupDRO",
    "bc-coral": "icil.methods.coral:BCCORAL",
    "icil": "icil.methods.icil:ICIL",
}


def get_method(name: str) -> type[Method]:
    """The method class registered under ``name``."""
    if name not in METHODS:
        raise IcilError(f"unknown method '{name}'; choose one of: {', '.join(METHODS)}")
    module, cls = METHODS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def build_method(name: str, spec: DataSpec, overrides: dict | None = None) -> Method:
    """An instance of method ``name`` with its default config updated by ``overrides``."""
    cls = get_method(name)
    config = cls.Config.from_dict(overrides or {})
    return cls(config, spec)


__all__ = ["METHODS", "DataSpec", "Method", "MethodConfig", "build_method", "get_method"]
