"""Parsers for X3D XML and the classic VRML97 / X3D syntax into a small node tree.

Both produce a :class:`Scene` of :class:`Node` objects whose field values stay raw (lists of
number tokens, bools, strings, nodes); typed conversion happens in :mod:`.lattice`. Errors are
:class:`~lattice_core.io.MeshFileError` with the file and line. Accepts untrusted input: XML
entity declarations are refused (no expansion bombs); both parsers recurse once per nesting
level, and the caller turns a RecursionError from absurd nesting into a MeshFileError.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn
from xml.parsers import expat

from lattice_core.errors import MeshFileError


@dataclass(eq=False)
class Node:
    """A parsed X3D/VRML node: type name, raw field values, and where it started (line)."""

    type: str
    line: int
    fields: dict[str, Any] = field(default_factory=dict)
    children: list[Node] = field(default_factory=list)

    def walk(self) -> Iterator[Node]:
        yield self
        for child in self.children:
            yield from child.walk()


@dataclass
class Scene:
    roots: list[Node]
    defs: dict[str, Node]
    protos: dict[str, dict[str, Any]]  # PROTO name -> field defaults (raw values)

    def walk(self) -> Iterator[Node]:
        seen: set[int] = set()
        for root in self.roots:
            for node in root.walk():
                if id(node) not in seen:  # USE makes the tree a DAG
                    seen.add(id(node))
                    yield node


# -- X3D XML parsing ---------------------------------------------------------------------------


def parse_xml(text: str, path: Path) -> Scene:
    root, lines = _xml_tree(text, path)
    if _local(root.tag) != "X3D":
        raise MeshFileError(path, f"root element is <{_local(root.tag)}>, expected <X3D>", 1)
    scene_el = next((e for e in root if _local(e.tag) == "Scene"), None)
    if scene_el is None:
        raise MeshFileError(path, "<X3D> has no <Scene>")
    scene = Scene(roots=[], defs={}, protos={})
    for element in scene_el:
        node = _xml_node(element, scene, path, lines)
        if node is not None:
            scene.roots.append(node)
    return scene


def _xml_tree(text: str, path: Path) -> tuple[ET.Element, dict[int, int]]:
    """Parse with expat directly, to keep each element's line and to refuse entity
    declarations (no entity-expansion bombs from untrusted files)."""
    parser = expat.ParserCreate()
    stack: list[ET.Element] = []
    lines: dict[int, int] = {}
    roots: list[ET.Element] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        element = ET.Element(tag, attrs)
        lines[id(element)] = parser.CurrentLineNumber
        (stack[-1].append(element) if stack else roots.append(element))
        stack.append(element)

    def refuse_entity(name: str, *_args) -> None:
        raise MeshFileError(
            path, f"XML entity declaration {name!r} is not allowed", parser.CurrentLineNumber
        )

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    parser.EntityDeclHandler = refuse_entity
    try:
        parser.Parse(text, True)
    except expat.ExpatError as exc:
        raise MeshFileError(
            path, f"not well-formed XML: {expat.ErrorString(exc.code)}", exc.lineno
        ) from None
    return roots[0], lines


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _split_xml_value(text: str) -> list:
    words = [w for w in re.split(r"[\s,]+", text.strip()) if w]
    return [w == "true" if w in ("true", "false") else w for w in words]


def _xml_node(element: ET.Element, scene: Scene, path: Path, lines: dict[int, int]) -> Node | None:
    tag = _local(element.tag)
    line = lines[id(element)]
    if tag == "ProtoDeclare":
        defaults: dict[str, Any] = {}
        for interface in element:
            if _local(interface.tag) == "ProtoInterface":
                for f in interface:
                    name = f.get("name")
                    if _local(f.tag) == "field" and name:
                        defaults[name] = _xml_field_value(f.get("type", ""), f.get("value", ""))
        scene.protos[element.get("name", "")] = defaults
        return None
    if tag in ("ROUTE", "ExternProtoDeclare", "IS", "connect", "head", "meta"):
        return None
    use = element.get("USE")
    if use is not None:
        if use not in scene.defs:
            raise MeshFileError(path, f"USE {use!r} before its DEF", line)
        return scene.defs[use]
    if tag == "ProtoInstance":
        node = Node(element.get("name", ""), line)
        for child in element:
            if _local(child.tag) == "fieldValue":
                node.fields[child.get("name", "")] = _split_xml_value(child.get("value", ""))
    else:
        node = Node(tag, line, {k: _split_xml_value(v) for k, v in element.attrib.items()})
    defined = element.get("DEF")
    if defined:
        scene.defs[defined] = node
    for child in element:
        sub = _xml_node(child, scene, path, lines)
        if sub is not None:
            node.children.append(sub)
    return node


def _xml_field_value(kind: str, value: str) -> Any:
    if kind == "SFString":
        return value
    return _split_xml_value(value)


# -- classic VRML / X3D parsing ----------------------------------------------------------------

_TOKEN = re.compile(
    r'(?P<skip>[\s,]+|\#[^\n]*)|(?P<string>"(?:[^"\\]|\\.)*")|(?P<punct>[\[\]{}])'
    r'|(?P<word>[^\s,\[\]{}"\#]+)'
)
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?0[xX][0-9a-fA-F]+")
_ACCESS = {
    "field", "exposedField", "eventIn", "eventOut",
    "initializeOnly", "inputOutput", "inputOnly", "outputOnly",
}  # fmt: skip
_HAS_VALUE = {"field", "exposedField", "initializeOnly", "inputOutput"}


class ClassicParser:
    """Recursive-descent parser for the VRML97 / X3D classic syntax (nodes, DEF/USE, PROTO,
    EXTERNPROTO, ROUTE, IS, header statements). Field values are kept as raw tokens."""

    def __init__(self, text: str, path: Path) -> None:
        self.text = text
        self.path = path
        self.tokens: list[tuple[str, str, int]] = []
        pos = 0
        while pos < len(text):
            match = _TOKEN.match(text, pos)
            if match is None:  # only an unterminated string gets here
                self._fail("unterminated string", pos)
            kind = match.lastgroup or ""
            if kind != "skip":
                self.tokens.append((kind, match.group(), pos))
            pos = match.end()
        self.i = 0
        self.scene = Scene(roots=[], defs={}, protos={})
        header = text.lstrip()[:15]
        if not (header.startswith("#VRML V2.0") or header.startswith("#X3D V")):
            self._fail("missing '#VRML V2.0 utf8' or '#X3D V3.x utf8' header", 0)

    def _fail(self, message: str, pos: int | None = None) -> NoReturn:
        if pos is None:
            pos = self.tokens[self.i][2] if self.i < len(self.tokens) else len(self.text)
        raise MeshFileError(self.path, message, self.text.count("\n", 0, pos) + 1)

    def _peek(self, ahead: int = 0) -> tuple[str, str, int] | None:
        j = self.i + ahead
        return self.tokens[j] if j < len(self.tokens) else None

    def _next(self, what: str) -> tuple[str, str, int]:
        token = self._peek()
        if token is None:
            self._fail(f"unexpected end of file, expected {what}")
        self.i += 1
        return token

    def _expect(self, text: str) -> None:
        token = self._next(repr(text))
        if token[1] != text:
            self.i -= 1
            self._fail(f"expected {text!r}, got {token[1]!r}")

    def _line(self) -> int:
        token = self._peek()
        return self.text.count("\n", 0, token[2] if token else len(self.text)) + 1

    def parse(self) -> Scene:
        self.scene.roots = self._statements(until=None)
        return self.scene

    def _statements(self, until: str | None) -> list[Node]:
        nodes: list[Node] = []
        while True:
            token = self._peek()
            if token is None:
                if until is not None:
                    self._fail(f"unexpected end of file, expected {until!r}")
                return nodes
            if token[1] == until and token[0] == "punct":
                return nodes
            node = self._statement()
            if node is not None:
                nodes.append(node)

    def _statement(self) -> Node | None:
        word = self._next("a statement")[1]
        self.i -= 1
        skip = {"PROFILE": 2, "COMPONENT": 2, "META": 3, "UNIT": 4, "ROUTE": 4}
        if word in skip:
            self.i += skip[word]
            return None
        if word in ("IMPORT", "EXPORT"):  # IMPORT a.b AS c / EXPORT a AS b
            self.i += 2
            if (self._peek() or ("", "", 0))[1] == "AS":
                self.i += 2
            return None
        if word in ("PROTO", "EXTERNPROTO"):
            self._proto(external=word == "EXTERNPROTO")
            return None
        return self._node()

    def _proto(self, external: bool) -> None:
        self.i += 1
        name = self._next("a PROTO name")[1]
        self._expect("[")
        defaults = {}
        while (self._peek() or ("", "", 0))[1] != "]":
            access = self._next("an interface declaration")[1]
            if access not in _ACCESS:
                self.i -= 1
                self._fail(f"expected a field declaration in PROTO {name}, got {access!r}")
            self._next("a field type")
            field_name = self._next("a field name")[1]
            if access in _HAS_VALUE and not external:
                defaults[field_name] = self._value()
        self._expect("]")
        if external:
            self._value()  # URL list
        else:
            self._expect("{")
            self._statements(until="}")
            self._expect("}")
        self.scene.protos[name] = defaults

    def _node(self) -> Node:
        kind, word, pos = self._next("a node")
        if kind != "word":
            self.i -= 1
            self._fail(f"expected a node, got {word!r}")
        if word == "USE":
            name = self._next("a DEF name")[1]
            if name not in self.scene.defs:
                self._fail(f"USE {name!r} before its DEF")
            return self.scene.defs[name]
        def_name = None
        if word == "DEF":
            def_name = self._next("a DEF name")[1]
            kind, word, pos = self._next("a node type")
        node = Node(word, self.text.count("\n", 0, pos) + 1)
        if def_name is not None:
            self.scene.defs[def_name] = node
        self._expect("{")
        while True:
            token = self._peek()
            if token is None:
                self._fail(f"unexpected end of file inside {word} (line {node.line})")
            if token[1] == "}":
                self.i += 1
                return node
            if token[0] != "word":
                self._fail(f"expected a field name in {word}, got {token[1]!r}")
            if token[1] in ("ROUTE", "PROTO", "EXTERNPROTO"):
                self._statement()
                continue
            self.i += 1
            name = token[1]
            if name in _ACCESS:  # Script / interface declaration inside a node
                self._next("a field type")
                name = self._next("a field name")[1]
                if token[1] not in _HAS_VALUE:
                    continue
            if (self._peek() or ("", "", 0))[1] == "IS":
                self.i += 2
                continue
            value = self._value()
            node.fields[name] = value
            for sub in value if isinstance(value, list) else [value]:
                if isinstance(sub, Node):
                    node.children.append(sub)

    def _value(self) -> Any:
        token = self._peek()
        if token is None:
            self._fail("unexpected end of file, expected a value")
        kind, word, _ = token
        if kind == "string":
            self.i += 1
            return _unquote(word)
        if kind == "punct" and word == "[":
            self.i += 1
            items: list = []
            while True:
                token = self._peek()
                if token is None:
                    self._fail("unexpected end of file, expected ']'")
                if token[1] == "]":
                    self.i += 1
                    return items
                item = self._value()
                items.extend(item if isinstance(item, list) else [item])
        if kind == "word" and _NUMBER.fullmatch(word):
            numbers = []
            while (
                (token := self._peek()) is not None
                and token[0] == "word"
                and _NUMBER.fullmatch(token[1])
            ):
                numbers.append(token[1])
                self.i += 1
            return numbers
        if kind == "word" and word in ("TRUE", "FALSE"):
            self.i += 1
            return word == "TRUE"
        if kind == "word" and word == "NULL":
            self.i += 1
            return None
        if kind == "word":
            return self._node()
        self._fail(f"unexpected {word!r}")
        raise AssertionError  # _fail always raises


def _unquote(text: str) -> str:
    return re.sub(r"\\(.)", r"\1", text[1:-1])
