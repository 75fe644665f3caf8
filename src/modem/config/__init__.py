"""Config schemas and composition of ``key=value`` overrides (Hydra's override syntax)."""

from __future__ import annotations

import dataclasses
import difflib
import re
from typing import Any

from modem.errors import ModemUserError


def compose(name: str, overrides: list[str]) -> Any:
    """Compose the structured config ``name`` with Hydra-style ``key=value`` overrides.

    Unknown keys and values of the wrong type raise :class:`ModemUserError` naming the key,
    the value given and what is allowed. The result is read-only.
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from modem.config.schema import register_configs, schemas

    fields = setting_fields(schemas()[name])
    for item in overrides:
        key, sep, _ = item.partition("=")
        if not sep:
            raise ModemUserError(f"{item!r} is not a key=value setting (e.g. image_size=64).")
        if key not in fields:
            raise ModemUserError(unknown_setting(name, key, item, list(fields)))
    register_configs()
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="modem.config", version_base="1.3"):
            cfg = hydra_compose(config_name=name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ModemUserError(_explain(overrides, fields, exc)) from None
    OmegaConf.set_readonly(cfg, True)
    return cfg


def setting_fields(schema: type) -> dict[str, dataclasses.Field]:
    """Every key a schema accepts: its fields, and ``<group>.<key>`` for the fields of a nested
    settings group (a field whose default is a dataclass, e.g. TrainConfig's ``dapg``)."""
    out: dict[str, dataclasses.Field] = {}
    for f in dataclasses.fields(schema):
        group = f.default_factory
        if dataclasses.is_dataclass(group) and isinstance(group, type):
            out.update({f"{f.name}.{g.name}": g for g in dataclasses.fields(group)})
        else:
            out[f.name] = f
    return out


def unknown_setting(name: str, key: str, item: str, keys: list[str]) -> str:
    """The error for a key that ``name``'s schema lacks: the closest keys (difflib, as for
    unknown tasks) and where every key is listed."""
    close = difflib.get_close_matches(key, keys, n=3, cutoff=0.6)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    grouped = key.replace("_", ".", 1)
    if grouped in keys:  # a flat baseline key from before the settings groups (dapg_step_size)
        hint = f" The baselines' settings are grouped now: use {grouped}."
    from modem.config.retired import RETIRED_SETTINGS

    if name == "train" and key in RETIRED_SETTINGS:
        return (
            f"{key} (given {item!r}) was retired {RETIRED_SETTINGS[key][1]}; runs made with it "
            "still report and evaluate. `modem train --help` lists the settings there are."
        )
    command = "modem " + name.replace("_", " ")
    return (
        f"unknown setting {key!r} (given {item!r}).{hint} `{command} --help` lists every "
        "setting with its default."
    )


def _explain(overrides: list[str], fields: dict[str, dataclasses.Field], exc: Exception) -> str:
    parts, cause = [], exc
    while cause is not None:
        parts.append(" ".join(str(cause).split()))
        cause = cause.__cause__
    message = " ".join(parts)
    match = re.search(r"full_key: ([\w.]+)", message) or re.search(r"override ([\w.]+)=", message)
    key = match.group(1) if match else None
    if key not in fields and key is not None:
        key = key.split(".")[0]
    given = next((o for o in overrides if o.partition("=")[0] == key), None)
    if key in fields and given is not None:
        reason = re.search(r"(Value '.*?' .*?)(?: full_key|$)", message)
        return (
            f"bad value for {key}: {given.partition('=')[2]!r} is not allowed; expected "
            f"{fields[key].type}." + (f" ({reason.group(1)})" if reason else "")
        )
    return f"could not apply settings {overrides}: {message}"


# -- `modem <command> --help`: every key of a schema, documented by its source comments --------
HELP_WIDTH = 100
DOC_COLUMN = 32


def settings_help(name: str, hide: tuple[str, ...] = ()) -> str:
    """Every key of the config ``name`` (but ``hide``) as ``key=default`` with the comments of
    the schema's source, in source order: a key's own comment beside it, a comment line above a
    key (or continuing a key's comment) as a ``#`` line where it stands, as in the source; a
    comment line ``# == <heading>`` starts a section (a blank line, then the heading)."""
    from modem.config.schema import schemas

    return "\n".join(_schema_lines(schemas()[name], hide))


def _schema_lines(schema: type, hide: tuple[str, ...] = (), prefix: str = "") -> list[str]:
    """The help lines of one schema; a settings group (a field whose default is a dataclass)
    as its docstring and its keys ``<group>.<key>``."""
    import inspect

    fields = {f.name: f for f in dataclasses.fields(schema)}
    lines: list[str] = []
    for kind, key, text in _source_entries(schema):
        if kind == "note" and text.startswith("== "):  # a section of its own: a heading
            lines += ["", text[3:]]
            continue
        if kind == "note":
            lines.append(f"  # {text}" if text else "  #")
            continue
        if key not in fields or key in hide:
            continue
        group = fields[key].default_factory
        if dataclasses.is_dataclass(group) and isinstance(group, type):
            doc = " ".join((inspect.getdoc(group) or "").split())
            lines += [f"  # {line}" for line in _wrap(doc, HELP_WIDTH - 4)]
            lines += _schema_lines(group, prefix=f"{prefix}{key}.")
        else:
            lines += _key_lines(f"{prefix}{key}={_show(_default(fields[key]))}", text)
    return lines


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width, break_on_hyphens=False)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _show(value: Any) -> str:
    """A value as it is written on the command line (``null``, ``true``, ``[a,b]``)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(_show(v) for v in value) + "]"
    if value == "":
        return "''"
    return str(value)


def _key_lines(entry: str, doc: str) -> list[str]:
    if not doc:
        return [f"  {entry}"]
    first = f"  {entry}".ljust(DOC_COLUMN - 1) + " "
    wrapped = _wrap(doc, HELP_WIDTH - DOC_COLUMN)
    return [first + wrapped[0], *(" " * DOC_COLUMN + w for w in wrapped[1:])]


def _source_entries(schema: type) -> list[tuple[str, str, str]]:
    """``("key", name, its comment)`` and ``("note", "", comment line)`` entries of the class
    bodies of ``schema`` and its dataclass bases (bases first, as dataclass field order)."""
    import ast
    import inspect
    import io
    import textwrap
    import tokenize

    entries: list[tuple[str, str, str]] = []
    for cls in reversed(schema.__mro__):
        if not dataclasses.is_dataclass(cls) or "__annotations__" not in cls.__dict__:
            continue
        source = textwrap.dedent(inspect.getsource(cls))
        body = ast.parse(source).body[0]
        assert isinstance(body, ast.ClassDef)
        starts, spans = {}, {}
        for node in body.body:
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                starts[node.lineno] = node.target.id
                for line in range(node.lineno, (node.end_lineno or node.lineno) + 1):
                    spans[line] = node.lineno
        comments: dict[int, str] = {}
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                text = tok.string.lstrip("#").strip()
                if not text.startswith(("fmt:", "noqa", "type:")):
                    comments[tok.start[0]] = text
        lines = source.splitlines()
        first = body.body[0].end_lineno + 1 if _is_docstring(body.body[0]) else body.lineno + 1
        for number in range(first, len(lines) + 1):
            if number in starts:
                doc = " ".join(comments[n] for n in sorted(comments) if spans.get(n) == number)
                entries.append(("key", starts[number], doc))
            elif number not in spans and lines[number - 1].strip().startswith("#"):
                entries.append(("note", "", comments.get(number, "")))
    return entries


def _is_docstring(node: Any) -> bool:
    import ast

    return (
        isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    )
