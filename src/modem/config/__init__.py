"""Config schemas and composition of ``key=value`` overrides (Hydra's override syntax)."""

from __future__ import annotations

import dataclasses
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

    fields = {f.name: f for f in dataclasses.fields(schemas()[name])}
    for item in overrides:
        key, sep, _ = item.partition("=")
        if not sep:
            raise ModemUserError(f"{item!r} is not a key=value setting (e.g. image_size=64).")
        if key not in fields:
            raise ModemUserError(
                f"unknown setting {key!r} (given {item!r}). Allowed: {', '.join(fields)}."
            )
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


def _explain(overrides: list[str], fields: dict[str, dataclasses.Field], exc: Exception) -> str:
    parts, cause = [], exc
    while cause is not None:
        parts.append(" ".join(str(cause).split()))
        cause = cause.__cause__
    message = " ".join(parts)
    match = re.search(r"full_key: ([\w.]+)", message) or re.search(r"override (\w+)=", message)
    key = match.group(1).split(".")[0] if match else None
    given = next((o for o in overrides if o.partition("=")[0] == key), None)
    if key in fields and given is not None:
        reason = re.search(r"(Value '.*?' .*?)(?: full_key|$)", message)
        return (
            f"bad value for {key}: {given.partition('=')[2]!r} is not allowed; expected "
            f"{fields[key].type}." + (f" ({reason.group(1)})" if reason else "")
        )
    return f"could not apply settings {overrides}: {message}"
