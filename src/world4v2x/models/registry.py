"""The name -> class registries of the model stages (communication, fusion): one helper."""

from __future__ import annotations


def registrar(table: dict, kind: str):
    """A decorator factory that adds a class to ``table`` under a name, refusing duplicates."""

    def register(name: str):
        def deco(cls):
            if name in table:
                raise ValueError(f"{kind} '{name}' registered twice")
            table[name] = cls
            return cls

        return deco

    return register
