"""YAML reading that remembers where every key came from (file and line).

Only PyYAML's safe loader is used (a subclass that records key positions); nothing can
construct arbitrary Python objects.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Any

import yaml


@dataclass(frozen=True)
class Origin:
    """Where a value was written: a file and 1-based line, or a command-line override."""

    file: str
    line: int | None = None

    def __str__(self) -> str:
        return f"{self.file}:{self.line}" if self.line is not None else self.file


class SourceMap(dict):
    """A mapping from YAML that also holds each key's :class:`Origin` in ``origins``."""

    def __init__(self, *args: Any, origin: Origin | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.origins: dict[str, Origin] = {}
        self.origin = origin

    def origin_of(self, key: str) -> Origin | None:
        return self.origins.get(key, self.origin)


class _PositionLoader(yaml.SafeLoader):
    """SafeLoader that builds :class:`SourceMap` objects carrying key line numbers."""

    source_name = "<string>"


def _construct_map(loader: _PositionLoader, node: yaml.MappingNode) -> SourceMap:
    loader.flatten_mapping(node)
    result = SourceMap(origin=Origin(loader.source_name, node.start_mark.line + 1))
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, (str, int, float, bool)):
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable or non-scalar key {key!r}", key_node.start_mark)
        if key in result:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        result[key] = loader.construct_object(value_node, deep=True)
        result.origins[key] = Origin(loader.source_name, key_node.start_mark.line + 1)
    return result


# YAML 1.1 reads "1e6" and "1.0e6" as strings; accept them as floats, as YAML 1.2 does.
_PositionLoader.yaml_implicit_resolvers = {
    k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_PositionLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"""),
    list("-+0123456789"))
_PositionLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_map)


class YamlSyntaxError(ValueError):
    """A file that is not valid YAML; the message names file, line and column."""


def load_yaml_file(path: str | os.PathLike) -> Any:
    """Parse one YAML file safely into :class:`SourceMap`/list/scalars with key origins."""
    path = os.fspath(path)
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    return load_yaml_text(text, path)


def load_yaml_text(text: str, source_name: str = "<string>") -> Any:
    loader = _PositionLoader(text)
    loader.source_name = source_name
    try:
        return loader.get_single_data()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{source_name}:{mark.line + 1}:{mark.column + 1}" if mark else source_name
        raise YamlSyntaxError(f"{where}: invalid YAML: {exc.problem or exc}") from None
    except yaml.YAMLError as exc:
        raise YamlSyntaxError(f"{source_name}: invalid YAML: {exc}") from None
    finally:
        loader.dispose()
