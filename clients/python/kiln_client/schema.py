"""Checks messages against the protocol's JSON Schemas (proto/schema): what a client sends
against client.json, what it receives against server.json."""

from __future__ import annotations

import json
from pathlib import Path


class SchemaError(ValueError):
    """A message that breaks the protocol's schema."""


class Schemas:
    def __init__(self, schema_dir: str | Path):
        import jsonschema
        from referencing import Registry, Resource

        d = Path(schema_dir)
        load = lambda name: json.loads((d / name).read_text())  # noqa: E731
        common = load("common.json")
        registry = Registry().with_resource(common["$id"], Resource.from_contents(common))
        self.client = jsonschema.Draft202012Validator(load("client.json"), registry=registry)
        self.server = jsonschema.Draft202012Validator(load("server.json"), registry=registry)

    @staticmethod
    def _check(validator, message: dict, side: str) -> None:
        errors = sorted(validator.iter_errors(message), key=lambda e: list(e.path))
        if errors:
            raise SchemaError(f"{side} message {message} breaks the schema: "
                              + "; ".join(f"{e.message} at {list(e.path)}" for e in errors))

    def sent(self, message: dict) -> None:
        self._check(self.client, message, "client")

    def received(self, message: dict) -> None:
        self._check(self.server, message, "server")
