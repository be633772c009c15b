"""Typed configuration: TOML in, validated by pydantic, errors that name the file and the key path.

Every config model derives from :class:`StrictModel`, so unknown keys are errors, not silently ignored.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from ddbench.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True)


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: malformed TOML: {err}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line: ``source: key.path: message (got VALUE)`` for the first error (+N more)."""
    errs = err.errors()
    first = errs[0]
    loc = ".".join(str(p) for p in first["loc"]) or "<root>"
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
        parent_model = _allowed_keys_hint(err)
        if parent_model:
            msg += f"; allowed keys: {parent_model}"
    got = first.get("input")
    got_s = "" if first["type"] in ("missing",) else f" (got {_short(got)})"
    more = f" (+{len(errs) - 1} more)" if len(errs) > 1 else ""
    return f"{source}: {loc}: {msg}{got_s}{more}"


def _allowed_keys_hint(err: ValidationError) -> str:
    title = getattr(err, "_ddbench_model", None)
    return ", ".join(title) if title else ""


def _short(x: Any, n: int = 60) -> str:
    s = repr(x)
    return s if len(s) <= n else s[: n - 3] + "..."


def validate(model: type[M], data: dict[str, Any], source: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as err:
        errs = err.errors()
        if errs and errs[0]["type"] == "extra_forbidden":
            allowed = _fields_at(model, errs[0]["loc"][:-1])
            if allowed:
                err._ddbench_model = allowed  # type: ignore[attr-defined]
        raise ConfigError(format_validation_error(err, source)) from None


def _fields_at(model: type[BaseModel], loc: tuple) -> list[str]:
    """Field names of the (nested) model at ``loc`` — for 'allowed keys' hints."""
    cur: Any = model
    for part in loc:
        if isinstance(part, int):
            continue
        fld = getattr(cur, "model_fields", {}).get(part)
        if fld is None:  # a dict key (e.g. a method name) or a list index: stay on the value model
            continue
        ann = fld.annotation
        args = getattr(ann, "__args__", ()) or ()
        cand = [ann, *args]
        nxt = None
        for c in cand:
            if isinstance(c, type) and issubclass(c, BaseModel):
                nxt = c
                break
            for a in getattr(c, "__args__", ()) or ():
                if isinstance(a, type) and issubclass(a, BaseModel):
                    nxt = a
        if nxt is None:
            return []
        cur = nxt
    return sorted(getattr(cur, "model_fields", {}).keys())


def load_config(model: type[M], path: str | Path) -> M:
    """Read and validate a TOML file into ``model``; errors name the file and key path."""
    return validate(model, read_toml(path), str(path))
