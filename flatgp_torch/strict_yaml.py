r"""A strict YAML reader for config files and ``--set`` values: plain data, no surprises.

:func:`yaml.safe_load` reads YAML 1.1, which turns ``name: 2021-12-15`` into a ``date``, reads
``1e-3`` (no dot) as a string, builds Python sets and bytes from ``!!set`` and ``!!binary`` and
silently keeps the last of two equal keys. :func:`load_strict` differs in exactly these points:

* an unquoted date or timestamp stays a string;
* a YAML 1.2 float such as ``1e-3`` is a float;
* ``!!set``, ``!!binary``, ``!!omap``, ``!!pairs`` and ``!!timestamp`` are refused;
* a key given twice in one mapping is refused;
* an integer beyond Python's int-string conversion limit is refused (not a ``ValueError``).

Every refusal is a :class:`yaml.YAMLError` with the line and column of the offending node, so
the caller reports it like any other YAML error.

>>> load_strict("name: 2021-12-15\nrate: 1e-3")
{'name': '2021-12-15', 'rate': 0.001}
"""

from __future__ import annotations

import re
from typing import Any

import yaml

__all__ = ["load_strict"]

_TIMESTAMP = "tag:yaml.org,2002:timestamp"
_MERGE = "tag:yaml.org,2002:merge"
_REFUSED_TAGS = ("set", "binary", "omap", "pairs", "timestamp")
# PyYAML implements YAML 1.1, which reads "1e-3" (no dot) as a string; YAML 1.2 reads a float.
_YAML12_FLOAT = re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)[eE][-+]?[0-9]+$")


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader without timestamps and non-JSON tags, refusing duplicate keys."""

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, yaml.MappingNode):
            seen: set[Any] = set()
            for key_node, _ in node.value:
                if key_node.tag == _MERGE:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    duplicate = key in seen
                except TypeError:  # unhashable: the base class reports it
                    continue
                if duplicate:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping",
                        node.start_mark,
                        f"duplicate key {key!r}",
                        key_node.start_mark,
                    )
                seen.add(key)
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node: yaml.ScalarNode) -> int:
        try:
            return super().construct_yaml_int(node)
        except ValueError as error:  # beyond Python's int-string conversion limit
            raise yaml.constructor.ConstructorError(
                None, None, f"integer out of range ({str(error).split(':')[0]})", node.start_mark
            ) from None


def _refuse(loader: _StrictLoader, node: yaml.Node) -> None:
    raise yaml.constructor.ConstructorError(
        None,
        None,
        f"unsupported YAML tag {node.tag!r} (use plain lists, maps, scalars)",
        node.start_mark,
    )


_StrictLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != _TIMESTAMP]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_StrictLoader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+.0123456789"))
_StrictLoader.add_constructor("tag:yaml.org,2002:int", _StrictLoader.construct_yaml_int)
for _tag in _REFUSED_TAGS:
    _StrictLoader.add_constructor(f"tag:yaml.org,2002:{_tag}", _refuse)


def load_strict(text: str) -> Any:
    """Parse one YAML document with the rules of the module docstring.

    Raises:
        yaml.YAMLError: invalid YAML, a refused tag or a duplicate key (with its position).
    """
    return yaml.load(text, Loader=_StrictLoader)
