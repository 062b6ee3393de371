"""CLI flags and TOML keys for the engine commands, generated from :class:`RunOptions`.

Every field of :class:`pcstream.engine.options.RunOptions` becomes one flag (its
``metadata["flag"]``) and one TOML key (its name); list options take comma-separated
values; ``--stage-option STAGE.KEY=VALUE`` may repeat (VALUE is read as TOML, else text).
"""
from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import MISSING, Field
from types import UnionType
from typing import Any, Union, get_args, get_origin

from pcstream.errors import InputError

__all__ = ["add_engine_options", "run_options_from", "parse_stage_options"]

# options the common CLI flags already provide, or that a command fixes itself
_SKIP = {"quiet"}


def _comma(kind: type) -> Any:
    def parse(text: str) -> tuple[Any, ...]:
        try:
            return tuple(kind(part.strip()) for part in text.split(",") if part.strip())
        except ValueError:
            raise InputError(f"expected comma-separated {kind.__name__} values, got {text!r}") from None
    return parse


def _default(field: Field[Any]) -> Any:
    if field.default is not MISSING:
        return field.default
    return field.default_factory()  # type: ignore[misc,operator]


def _argparse_kwargs(field: Field[Any], hint: Any) -> dict[str, Any]:
    """How argparse reads the field of type ``hint`` (its annotation, resolved)."""
    help_text = field.metadata["help"]
    if field.metadata.get("choices"):
        return {"choices": field.metadata["choices"], "help": help_text}
    kinds = [a for a in get_args(hint) if a is not type(None)] if get_origin(hint) in (Union, UnionType) else [hint]
    kind, origin = kinds[0], get_origin(kinds[0])
    if kind is bool:
        return {"action": "store_true", "help": help_text}
    if field.name == "stages":
        from pcstream.stages import stage_names

        help_text += f"; comma-separated, of: {', '.join(stage_names())} (see 'pcstream stages')"
        return {"type": _comma(str), "help": help_text}
    if origin is tuple:
        return {"type": _comma(get_args(kind)[0]), "help": help_text + " (comma-separated)"}
    if origin is Mapping or kind is Mapping:
        return {"action": "append", "metavar": "STAGE.KEY=VALUE",
                "help": help_text + "; repeatable; 'pcstream stages' lists each stage's options, units and defaults"}
    if kinds in ([int], [float]):
        return {"type": kind, "help": help_text}
    return {"help": help_text}


def add_engine_options(parser: Any, *, fixed: frozenset[str] = frozenset()) -> None:
    """Add one flag per :class:`RunOptions` field (except ``fixed`` ones) to ``parser``."""
    from pcstream.engine.options import option_fields, option_types

    hints = option_types()
    for field in option_fields():
        if field.name in _SKIP or field.name in fixed:
            continue
        kwargs = _argparse_kwargs(field, hints.get(field.name, str))
        default = _default(field)
        parser.option(field.metadata["flag"], dest=field.name, default=default, **kwargs)


def _value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_stage_options(items: Any) -> dict[str, dict[str, Any]]:
    """``["punet.ratio=2", ...]`` (CLI) or ``{stage: {key: value}}`` (TOML) → nested dict."""
    if isinstance(items, dict):
        return {str(stage): dict(values) for stage, values in items.items()}
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        stage, dot, name = key.partition(".")
        if not (sep and dot and stage and name):
            raise InputError(f"--stage-option: expected STAGE.KEY=VALUE, got {item!r}")
        out.setdefault(stage, {})[name] = _value(text)
    return out


def run_options_from(config: dict[str, Any], **fixed: Any) -> Any:
    """The :class:`RunOptions` of a merged CLI/TOML ``config`` with ``fixed`` values applied."""
    from pcstream.engine.options import RunOptions, option_fields

    values = {f.name: config[f.name] for f in option_fields() if f.name in config}
    values["quiet"] = config["quiet"]
    values["stage_options"] = parse_stage_options(values.get("stage_options"))
    for stage, extra in fixed.pop("stage_options", {}).items():
        values["stage_options"].setdefault(stage, {}).update(extra)
    return RunOptions(**(values | fixed))
