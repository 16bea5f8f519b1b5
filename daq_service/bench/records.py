"""The bench's files, read back against their schemas: each a dataclass, validated by pydantic.

A file that is not JSON, or whose content does not fit its schema (a key missing, a number that is
a string, a NaN), is reported with the file, the key and the fault, and the previous good version
(``NAME.prev``, kept by ``store.write_json``) is tried in its place. Nothing is ever half-loaded.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from pydantic import TypeAdapter, ValidationError

log = logging.getLogger(__name__)

T = TypeVar("T")


def _fault(exc: ValidationError) -> str:
    e = exc.errors()[0]
    key = ".".join(str(p) for p in e["loc"]) or "(the whole file)"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"key '{key}': {e['msg'].lower()}{more}"


def load(
    path: Path, schema: type[T], check: Callable[[T], str] | None = None, build: Callable[[dict], T] | None = None
) -> tuple[T | None, list[str]]:
    """(the record, warnings): the current version if it is good, else the previous one with a
    warning naming what was wrong with the current, else (None, warnings). Good is: it fits the
    schema, and ``check`` (what the schema cannot say: shapes, this mechanism's cables) finds no
    fault in it. ``build`` makes the record from the validated file's JSON when it needs more than
    the schema's defaults (a file of an earlier version, migrated)."""
    adapter = TypeAdapter(schema)
    warnings: list[str] = []
    path = Path(path)
    previous = path.with_name(path.name + ".prev")
    for candidate in (path, previous):
        if not candidate.exists():
            continue
        try:
            raw = candidate.read_bytes()
            # JSON in strict mode: numbers are numbers, lists are lists; the dataclass from its keys.
            record = adapter.validate_json(raw, strict=True)
            if build is not None:
                record = build(json.loads(raw))
            if not (fault := check(record) if check is not None else ""):
                return record, warnings
        except ValidationError as exc:
            fault = (
                ("not valid JSON: " + exc.errors()[0]["msg"])
                if exc.errors()[0]["type"] == "json_invalid"
                else _fault(exc)
            )
        except OSError as exc:
            fault = f"unreadable: {exc}"
        warnings.append(
            f"{candidate}: {fault}; "
            + (
                "trying the last good version"
                if candidate == path and previous.exists()
                else "ignored: no good version left"
            )
        )
        log.error(warnings[-1])
    return None, warnings


def dump(record: object) -> dict[str, Any]:
    """A record as the JSON object it is written as."""
    return json.loads(TypeAdapter(type(record)).dump_json(record))
