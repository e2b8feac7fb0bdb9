"""The name -> class registries of the model stages (communication, fusion): one helper.

A registered module owns its config section: ``type`` names it, and its other keys are the
module's own keyword-only constructor arguments (every one annotated and with a default), minus
the wiring the model passes itself (``channels``, ``som``). The schema is derived from the
signature here, so the section and the constructor cannot drift apart; ``RANGES`` on the class
(key -> (lowest, highest or None, lowest included)) adds the value checks the config applies.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing

from ..config import register_section

WIRING = ("channels", "som")  # given by the model, never written in a config


def section_schema(key: str, name: str, cls: type) -> type:
    """The dataclass of ``cls``'s config section: ``type`` (= ``name``) and its constructor keys."""
    hints = typing.get_type_hints(cls.__init__)
    fields = [("type", str, dataclasses.field(default=name))]
    for p in inspect.signature(cls.__init__).parameters.values():
        if p.name == "self" or p.name in WIRING or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        if p.kind is not inspect.Parameter.KEYWORD_ONLY or p.default is inspect.Parameter.empty or p.name not in hints:
            raise TypeError(f"{key} '{name}' ({cls.__name__}): constructor argument '{p.name}' must be keyword-only, "
                            "annotated and have a default (it is a config key)")
        d = p.default
        if isinstance(d, (list, tuple)):
            default = dataclasses.field(default_factory=lambda d=d: list(d))
        else:
            default = dataclasses.field(default=d)
        fields.append((p.name, hints[p.name], default))
    ranges = dict(getattr(cls, "RANGES", {}))
    unknown = set(ranges) - {f[0] for f in fields}
    if unknown:
        raise TypeError(f"{key} '{name}' ({cls.__name__}): RANGES names keys it does not take: {sorted(unknown)}")
    schema = dataclasses.make_dataclass(f"{cls.__name__}Section", fields)
    schema.type_name, schema.RANGES = name, ranges
    return schema


def config_values(section) -> dict:
    """A section instance -> the keyword arguments of its module (every key but ``type``)."""
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(section) if f.name != "type"}


def registrar(table: dict, kind: str, section_key: str | None = None):
    """A decorator factory that adds a class to ``table`` under a name, refusing duplicates; with
    ``section_key`` the class's config section is registered with the config layer too."""

    def register(name: str):
        def deco(cls):
            if name in table:
                raise ValueError(f"{kind} '{name}' registered twice")
            if section_key is not None:
                register_section(section_key, name, section_schema(section_key, name, cls))
            table[name] = cls
            return cls

        return deco

    return register
