"""Checks of a whole pipeline config, made while the DAG is built: the schema, strictly, and the cross-references.

The schema (``workflow/schemas/config.schema.yaml``) is closed and lists every key as required. It is checked
with a type checker stricter than JSON Schema's: an ``integer`` is a Python ``int`` (``2.0`` is refused, where
JSON Schema would take it), a ``number`` is finite (NaN and inf are refused; a range check alone lets NaN
through, since every comparison with NaN is false), and a ``pattern`` matches the whole string (``re.fullmatch``:
JSON Schema's ``pattern`` is a search, so ``^[a-z]+$`` would take ``"name\\n"``, ``$`` matching before a final
newline, and JSON Schema's regex dialect has no ``\\Z``). Every error names the key, the value and the fix.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jsonschema
import yaml

__all__ = ["ConfigError", "readme_anchor", "require_section_keys", "validate_config", "check_references"]


class ConfigError(ValueError):
    """A config that the pipeline refuses; the message names the key(s) and the fix."""


def _is_integer(_checker: Any, value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(_checker: Any, value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _pattern_whole(_validator: Any, pattern: str, instance: Any, _schema: Any) -> Iterable[jsonschema.ValidationError]:
    """The ``pattern`` keyword, matched against the whole string (``re.fullmatch``, not JSON Schema's search)."""
    if isinstance(instance, str) and re.fullmatch(pattern, instance) is None:
        yield jsonschema.ValidationError(f"{instance!r} does not match {pattern!r} as a whole")


_TYPES = jsonschema.Draft202012Validator.TYPE_CHECKER.redefine_many({"integer": _is_integer, "number": _is_number})
#: Mappings whose keys the user names: config/README.md has one entry for all of a mapping's entries (``<name>``).
_USER_NAMED = {("campaigns",), ("models",), ("verification", "certificates")}
#: Groups whose fields are rows of the group's entry in config/README.md, not entries of their own.
_GROUP_ENTRIES = {("verification", "curve"), ("verification", "runs_needed"), ("firmware", "agreement"),
                  ("report", "noise"), ("report", "figure_campaigns"), ("report", "feature_comparison"),
                  ("verification", "family"), ("verification", "figure_eight"), ("nmpc_solver", "tree_ip"),
                  ("nmpc_solver", "fatrop"), ("nmpc_solver", "ipopt"), ("firmware", "equality")}


def readme_anchor(path: Iterable[Any]) -> str:
    """The entry of a config key in the configuration reference: ``config/README.md#<anchor>``.

    Its heading is the key's path with ``: `` between the levels (``nmpc: horizon`` → ``#nmpc-horizon``); a
    user-chosen name is written ``<name>`` (``campaigns: <name>`` → ``#campaigns-name``, whose table has every
    field of a campaign), a field of a small group is its group's entry, list indices are left out, and the empty
    path is the ``Keys`` section. ``tests/test_docs.py`` checks that every key of the configs has its entry here.
    """
    parts: list[str] = []
    for p in path:
        if isinstance(p, int):
            continue
        if tuple(parts) in _USER_NAMED:
            parts.append("name")
            break
        if tuple(parts) in _GROUP_ENTRIES:
            break
        parts.append(str(p))
    anchor = "-".join(parts).lower() if parts else "keys"
    return f"config/README.md#{anchor}"


_StrictValidator = jsonschema.validators.extend(jsonschema.Draft202012Validator, validators={"pattern": _pattern_whole},
                                                type_checker=_TYPES)


def require_section_keys(section: str, given: Mapping[str, Any], keys: Iterable[str], optional: Iterable[str] = (),
                         hint: str = "") -> None:
    """Raise ``ValueError`` if config section ``section`` (dotted) lacks one of ``keys`` not in ``optional``, or has
    a key outside ``keys``; the message names the keys, the section's entry in config/README.md, and ``hint``."""
    keys, optional = list(keys), set(optional)
    where = readme_anchor(section.split("."))
    missing = [key for key in keys if key not in given and key not in optional]
    if missing:
        raise ValueError(f"config section {section} lacks {', '.join(missing)}; set them there (config/config.yaml "
                         f"has every key, {where} explains them)")
    unknown = sorted(set(given) - set(keys))
    if unknown:
        raise ValueError(f"config section {section} has unknown keys {', '.join(unknown)}; the keys are "
                         f"{', '.join(keys)}{hint}")


def _key(path: Iterable[Any]) -> str:
    parts = [f"[{p}]" if isinstance(p, int) else str(p) for p in path]
    return ".".join(parts).replace(".[", "[") or "<top level>"


#: The range keywords of the schema and the relation they ask for.
_BOUNDS = {"minimum": ">=", "maximum": "<=", "exclusiveMinimum": ">", "exclusiveMaximum": "<"}


def _explain(err: jsonschema.ValidationError) -> str:
    key = _key(err.absolute_path)
    value = err.instance
    if err.validator == "required":
        missing = err.message.split("'")[1] if "'" in err.message else err.message
        where = f"{key}." if err.absolute_path else ""
        return (f"{where}{missing} is missing: every key is required (no hidden defaults); copy it from "
                "config/config.yaml and adjust it")
    if err.validator in ("additionalProperties", "unevaluatedProperties"):
        return (f"{key}: {err.message}; remove or rename the key (the section's keys are listed in "
                f"{readme_anchor(err.absolute_path)})")
    if err.validator in ("type", "oneOf", "anyOf") and isinstance(value, float) and not math.isfinite(value):
        return f"{key} = {value!r}: numbers must be finite (NaN and inf are refused); set a finite value"
    if err.validator == "type" and err.validator_value == "integer" and isinstance(value, float):
        if value.is_integer():
            return f"{key} = {value!r} must be an integer; write it without a decimal point ({int(value)})"
        return f"{key} = {value!r} must be a whole number (an integer)"
    if err.validator in _BOUNDS and not isinstance(value, bool):
        reason = err.schema.get("$comment", "config/README.md gives each range's reason")
        relation = f"{_BOUNDS[err.validator]} {err.validator_value!r}"
        return f"{key} = {value!r}: {err.message}; set {key} {relation} ({reason})"
    if err.validator in ("oneOf", "anyOf") and err.context:
        # a value of the right type in one branch (a number where the alternative is null or a word): that branch's
        # complaint, e.g. its range, rather than "not valid under any of the given schemas"
        specific = [sub for sub in err.context if sub.validator not in ("type", "const", "enum")]
        if len(specific) == 1:
            return _explain(specific[0])
    if err.validator == "pattern":
        what = f"{key}: the key {value!r}" if "propertyNames" in err.schema_path else f"{key} = {value!r}"
        return (f"{what} must match {err.validator_value!r} as a whole (no space or newline before or after it); "
                "write the name alone")
    if err.validator == "not" and err.validator_value == {"required": ["model"]}:
        return f"{key}.model: only a network campaign (controller nn or nnq) names a model; remove the key"
    return f"{key} = {value!r}: {err.message}; see {readme_anchor(err.absolute_path)} for the allowed values"


def validate_config(config: Mapping[str, Any], schema_path: str | Path) -> None:
    """Check ``config`` against the closed schema with the strict type checker.

    Parameters
    ----------
    config : mapping
        The whole pipeline config.
    schema_path : path
        The schema file (YAML).

    Raises
    ------
    ConfigError
        Listing every violation, each naming the key, its value and the fix.
    """
    schema = yaml.safe_load(Path(schema_path).read_text(encoding="utf-8"))
    errors = sorted(_StrictValidator(schema).iter_errors(config), key=lambda e: [str(p) for p in e.absolute_path])
    if errors:
        lines = "\n".join(f"  - {_explain(e)}" for e in errors)
        raise ConfigError(f"the config does not match {schema_path}:\n{lines}")


def check_references(config: Mapping[str, Any]) -> None:
    """Every campaign or model name the config refers to exists, with the referring key named.

    Parameters
    ----------
    config : mapping
        A config that passed :func:`validate_config`.

    Raises
    ------
    ConfigError
        Listing every dangling reference and the names that exist.
    """
    campaigns, models = config["campaigns"], config["models"]
    problems: list[str] = []

    def need(kind: str, names: Mapping[str, Any], key: str, name: str) -> None:
        if name not in names:
            problems.append(f"{key} = {name!r} is not a key of `{kind}` (defined: {', '.join(sorted(names))})")

    for name, spec in campaigns.items():
        if "model" in spec:
            need("models", models, f"campaigns.{name}.model", spec["model"])
    for name, spec in models.items():
        if "init" in spec:
            need("models", models, f"models.{name}.init", spec["init"])
            if spec["init"] == name:
                problems.append(f"models.{name}.init = {name!r}: a network cannot start from itself")
        named = spec["campaign"]
        if isinstance(named, str):
            need("campaigns", campaigns, f"models.{name}.campaign", named)
        else:
            for i, campaign in enumerate(named):
                need("campaigns", campaigns, f"models.{name}.campaign[{i}]", campaign)
    ver = config["verification"]
    need("campaigns", campaigns, "verification.sweep_campaign", ver["sweep_campaign"])
    for i, name in enumerate(ver["guarantee_campaigns"]):
        need("campaigns", campaigns, f"verification.guarantee_campaigns[{i}]", name)
    for i, name in enumerate(ver["certified"]["dip_campaigns"]):
        need("campaigns", campaigns, f"verification.certified.dip_campaigns[{i}]", name)
    for cert, entry in ver["certificates"].items():
        need("campaigns", campaigns, f"verification.certificates.{cert}.campaign", entry["campaign"])
    fw = config["firmware"]
    for i, name in enumerate(fw["models"]):
        need("models", models, f"firmware.models[{i}]", name)
    if fw["primary_model"] not in fw["models"]:
        problems.append(f"firmware.primary_model = {fw['primary_model']!r} is not listed in firmware.models "
                        f"({fw['models']})")
    need("campaigns", campaigns, "firmware.agreement.campaign", fw["agreement"]["campaign"])
    rep = config["report"]
    for group in ("figure_campaigns", "feature_comparison", "noise"):
        for k, name in (rep[group] or {}).items():  # feature_comparison may be null
            need("campaigns", campaigns, f"report.{group}.{k}", name)
    need("campaigns", campaigns, "report.speed_campaign", rep["speed_campaign"])
    if problems:
        lines = "\n".join(f"  - {p}" for p in problems)
        raise ConfigError(f"the config refers to names it does not define:\n{lines}\nfix the name or define it")
