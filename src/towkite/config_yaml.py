"""Config files read again, strictly: a key given twice in one mapping is refused, with both lines.

Snakemake loads ``--configfile`` itself, as JSON or else YAML, with loaders on which the last of two equal
keys wins silently (a second ``cert_host:``, ``runs: 1000`` then ``runs: 6``). While the DAG is built the
workflow reads every config file it was given once more (:func:`check_config_files`: YAML with
:class:`UniqueKeyLoader`, JSON with a hook refusing a repeated key), and the YAML values of ``--config key=value``
overrides likewise (:func:`check_config_overrides`); the values Snakemake loaded are still the ones used, this
only refuses what it would have resolved silently. The command-line tools read their ``--config`` file with
:func:`load_config_file`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from towkite.configuration import ConfigError

__all__ = ["UniqueKeyLoader", "load_strict", "load_config_file", "check_config_files", "check_config_overrides"]


class UniqueKeyLoader(yaml.SafeLoader):
    """A :class:`yaml.SafeLoader` that refuses a key repeated in one mapping, naming the key path and both lines.

    The key path is the dotted path of the mapping's keys from the document's root (``campaigns.cert_host``,
    ``models.nn_eta0.seed``; list items as ``[i]``), below ``root`` when the document is the value of a key
    (a ``--config`` override); the lines are 1-based.
    """

    def __init__(self, stream: Any, source: str = "<string>", root: str = "") -> None:
        super().__init__(stream)
        self.source = source
        self.root = root
        self._paths: dict[int, str] = {}

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        """The mapping of ``node``, after checking that no key occurs twice in it (merge keys ``<<`` aside)."""
        prefix = self._paths.get(id(node), self.root)
        seen: dict[Any, tuple[int, int]] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            path = f"{prefix}.{key}" if prefix else str(key)
            self._mark(value_node, path)
            here = (key_node.start_mark.line + 1, key_node.start_mark.column + 1)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the base class refuses it with its own message
                continue
            if first is not None:
                where = (f"on line {first[0]} and on line {here[0]}" if first[0] != here[0]
                         else f"twice on line {here[0]} (columns {first[1]} and {here[1]})")
                raise ConfigError(f"{self.source}: key {path} is given twice, {where.removeprefix('twice ')}; YAML "
                                  "would silently keep the last one: delete one of them")
            seen[key] = here
        return super().construct_mapping(node, deep=deep)

    def _mark(self, node: yaml.Node, path: str) -> None:
        """Record the key path of ``node`` and of the items of a sequence node (``path[i]``)."""
        self._paths[id(node)] = path
        if isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self._mark(item, f"{path}[{i}]")


def load_strict(text: str, source: str = "<string>", root: str = "") -> Any:
    """Parse YAML ``text`` with :class:`UniqueKeyLoader`.

    Parameters
    ----------
    text : str
        A YAML (or JSON) document.
    source : str
        What the messages call it (a file name, a command-line option).
    root : str
        The key path of the document itself (``""``: the config's root).

    Raises
    ------
    ConfigError
        A key repeated in a mapping, with its key path and both lines.
    """
    loader = UniqueKeyLoader(text, source, root)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def load_config_file(path: str | Path) -> dict[str, Any]:
    """A config file read with :class:`UniqueKeyLoader`, for the command-line tools that take ``--config FILE``.

    Raises
    ------
    ConfigError
        A key given twice (the file, the key path, both lines), or a document that is not a mapping.
    """
    config = load_strict(Path(path).read_text(encoding="utf-8"), str(path))
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: a config is a mapping of sections (seed:, kite:, ...), got {type(config).__name__}")
    return config


def _json_strict(text: str, source: str) -> bool:
    """Whether ``text`` is JSON (Snakemake tries JSON first), refusing an object with a key given twice."""

    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        keys = [k for k, _ in pairs]
        repeated = sorted({k for k in keys if keys.count(k) > 1})
        if repeated:
            raise ConfigError(f"{source}: key {repeated[0]!r} is given twice in one JSON object (with the keys "
                              f"{', '.join(map(repr, keys))}); JSON would silently keep the last one: delete one")
        return dict(pairs)

    try:
        json.loads(text, object_pairs_hook=unique)
    except json.JSONDecodeError:
        return False
    return True


def check_config_files(paths: Iterable[str | Path]) -> None:
    """Read every config file in ``paths`` with :class:`UniqueKeyLoader` (each file once).

    Raises
    ------
    ConfigError
        The first key given twice, with the file, the key path and both lines; a file that does not exist.
    """
    done: set[Path] = set()
    for path in paths:
        resolved = Path(path).resolve()
        if not resolved.is_file():
            raise ConfigError(f"config file {path} does not exist; check the --configfile argument")
        if resolved not in done:
            done.add(resolved)
            text = Path(path).read_text(encoding="utf-8")
            if not _json_strict(text, str(path)):
                load_strict(text, str(path))


def check_config_overrides(entries: Iterable[str]) -> None:
    """Read the YAML value of every ``--config`` entry ``key=value`` with :class:`UniqueKeyLoader`.

    Snakemake parses a value that is not a plain number or boolean as YAML (``--config 'train={seed: 1}'``), where
    a repeated key would silently keep the last value.

    Parameters
    ----------
    entries : iterable of str
        The entries as given on the command line (``workflow.config_settings.config_args`` in a Snakefile).

    Raises
    ------
    ConfigError
        A key repeated inside a value, named as ``--config <key>`` and the path inside it.
    """
    for entry in entries:
        key, sep, value = entry.partition("=")
        if sep and (value.lstrip()[:1] in ("{", "[", "-") or "\n" in value):
            try:
                load_strict(value, f"--config {key}=...", root=key)
            except yaml.YAMLError:
                pass  # Snakemake takes a value that is not YAML as a string; the schema judges it
