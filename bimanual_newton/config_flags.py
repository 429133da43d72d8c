"""The command line generated from the config dataclasses: one field, one flag, one default, one docstring.

:func:`add_config_flags` adds a flag ``--<section>.<field>`` for every field of a frozen config
dataclass (nested ones as ``--env.task.steps-after-success``), typed from its annotation (bool as
on|off, tuples with nargs, str with the choices its ``__post_init__`` checks), its help the first
sentence of the field's docstring and its default read from the dataclass, one argument group per
dataclass; the short flags users type (``--num-envs``) are aliases of their field flags.
:func:`config_values` reads the given ones back as nested plain data for
:func:`bimanual_newton.config.config_from_dict`, :func:`with_flag` names the flag in a config error.

A small generator of our own rather than ``tyro``: tyro (with docstring-parser and typeguard) is
not installable in CI, and the aliases must keep their exact syntax (store_true switches, ``--tf32
on|off``) and errors their one line (:mod:`bimanual_newton.cli`).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import re
import sys
import textwrap
import types
import typing

SECTION_SEP = "."
"""``--<section>.<field>``: a nested dataclass field adds its name (``--env.task.steps-after-success``)."""


@functools.lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """{field: its attribute docstring} of dataclass ``cls``: the string literal right after each
    field in the class body (read with ``ast``; a field without one is absent)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = next(node for node in tree.body if isinstance(node, ast.ClassDef)).body
    docs = {}
    for node, after in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


ABBREVIATIONS = ("e.g.", "i.e.", "vs.", "cf.", "Sec.", "Eq.", "Fig.", "Alg.", "etc.")


def plain(text: str) -> str:
    """A docstring's text less its reST markup (``:mod:`x```, double backquotes), for ``--help``."""
    return re.sub(r"``(.+?)``", r"\1", re.sub(r":\w+:`~?([^`]+)`", r"\1", text))


def first_sentence(text: str) -> str:
    """The first sentence of a docstring, on one line: up to the first ". " outside parentheses
    (not after an abbreviation such as "e.g." or "Sec.")."""
    text = " ".join(text.split())
    depth = 0
    for i, char in enumerate(text):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if char == "." and depth <= 0 and (i + 1 == len(text) or text[i + 1] == " "):
            if not any(text[: i + 1].endswith(" " + a) or text[: i + 1] == a for a in ABBREVIATIONS):
                return text[: i + 1]
    return text


@functools.lru_cache(maxsize=None)
def field_choices(cls) -> dict[str, tuple]:
    """{field: allowed values} from the checks in ``cls.__post_init__`` of the form
    ``if self.<field> not in <NAME or literal tuple>:`` (NAME: a tuple, or a dict's keys, of the module)."""
    post_init = cls.__dict__.get("__post_init__")
    if post_init is None:
        return {}
    tree = ast.parse(textwrap.dedent(inspect.getsource(post_init)))
    names = vars(sys.modules[cls.__module__])
    choices = {}
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Compare) and len(node.ops) == 1 and isinstance(node.ops[0], ast.NotIn)):
            continue
        left, right = node.left, node.comparators[0]
        if not (isinstance(left, ast.Attribute) and isinstance(left.value, ast.Name) and left.value.id == "self"):
            continue
        if isinstance(right, ast.Name) and isinstance(names.get(right.id), (tuple, dict)):
            choices[left.attr] = tuple(names[right.id])
        elif isinstance(right, (ast.Tuple, ast.List)):
            choices[left.attr] = tuple(ast.literal_eval(right))
    return choices


def on_off(text: str) -> bool:
    """argparse type of a bool: on|off (or true|false, yes|no, 1|0)."""
    value = {"on": True, "off": False, "true": True, "false": False, "yes": True, "no": False, "1": True,
             "0": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected on or off (or true / false), got {text!r}")
    return value


def format_default(value) -> str:
    """A default as it is typed on the command line: on/off, none, space-separated tuples."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return " ".join(format_default(v) for v in value)
    return str(value)


def or_none(kind):
    """argparse type of an optional field: ``none`` is None, anything else ``kind(text)``."""
    def parse(text: str):
        return None if text.lower() == "none" else kind(text)

    parse.__name__ = getattr(kind, "__name__", "value")  # argparse names it in "invalid int value"
    return parse


@dataclasses.dataclass(frozen=True)
class FlagKind:
    """How one field's values are typed: argparse ``type``, ``nargs``, ``choices`` and metavar."""

    type: object
    nargs: int | str | None = None
    choices: tuple | None = None
    metavar: str | tuple | None = None


def flag_kind(hint, choices: tuple | None = None) -> FlagKind:
    """The :class:`FlagKind` of a field annotation (``int``, ``float | None``, ``tuple[float, float]``, ...)."""
    optional = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional, hint = len(args) < len(typing.get_args(hint)), args[0]
    if typing.get_origin(hint) is tuple:
        items = typing.get_args(hint)
        item = flag_kind(items[0])
        nargs = "+" if len(items) == 2 and items[1] is Ellipsis else len(items)
        metavar = item.metavar if nargs == "+" else (item.metavar,) * nargs
        return FlagKind(item.type, nargs, None, metavar)
    if hint is bool:
        return FlagKind(or_none(on_off) if optional else on_off, metavar="on|off")
    if hint not in (int, float, str):
        raise TypeError(f"no command-line type for annotation {hint!r}")
    metavar = {int: "N", float: "X", str: "TEXT"}[hint]
    if choices:
        metavar = "|".join(choices)
    return FlagKind(or_none(hint) if optional else hint, None, choices, metavar)


class SetField(argparse.Action):
    """Stores a field flag's value (a tuple for nargs) under its dest ``<section>.<field>`` and
    which spelling was typed (``namespace.flags_typed``: dest -> flag), so errors name it."""

    def __call__(self, parser, namespace, values, option_string=None):
        value = self.const if self.nargs == 0 else (tuple(values) if isinstance(values, list) else values)
        setattr(namespace, self.dest, value)
        typed = dict(getattr(namespace, "flags_typed", None) or {})
        typed[self.dest] = option_string
        namespace.flags_typed = typed


def walk_fields(cls, default, prefix: str):
    """The dataclass ``cls`` (its value ``default``) under ``prefix``, then its nested ones: for each
    class ``("group", prefix, cls, default)``, then ``("field", dest, cls, (name, annotation, default))``
    per plain field (``dest``: ``<prefix>.<name>``); a nested field's default is the parent
    default's value (``ToyConfig().task``, not ``TaskConfig()``)."""
    yield "group", prefix, cls, default
    hints = typing.get_type_hints(cls)
    nested = []
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name)
        dest = f"{prefix}{SECTION_SEP}{f.name}"
        if dataclasses.is_dataclass(hints[f.name]):
            nested.append((hints[f.name], value, dest))
        else:
            yield "field", dest, cls, (f.name, hints[f.name], value)
    for sub, value, dest in nested:
        yield from walk_fields(sub, value, dest)


def field_flag(dest: str) -> str:
    """``train.num_envs`` -> ``--train.num-envs``."""
    return "--" + dest.replace("_", "-")


def add_config_flags(parser: argparse.ArgumentParser, sections: dict[str, type], aliases: dict[str, str] | None = None,
                     switches: tuple[str, ...] = ()):
    """A flag ``--<section>.<field>`` for every field of every section's dataclass (nested ones
    recursively), typed from its annotation, help = its docstring's first sentence and its default
    (read from the dataclass), one argument group per dataclass.

    ``aliases`` ({short flag: dest}) are the short spellings users type, sharing the field flag's
    dest, type and help; one in ``switches`` is a store_true flag of its bool field instead (no
    value). Values given land in ``args`` as ``<section>.<field>`` (absent: not given; read them with
    :func:`config_values`)."""
    aliases = dict(aliases or {})
    by_dest: dict[str, list[str]] = {}
    for flag, dest in aliases.items():
        by_dest.setdefault(dest, []).append(flag)
    for section, cls in sections.items():
        groups = {}
        for item in walk_fields(cls, cls(), section):
            if item[0] == "group":
                _, prefix, owner, _ = item
                doc = plain(first_sentence(inspect.getdoc(owner) or ""))
                groups[prefix] = parser.add_argument_group(f"{prefix} ({owner.__name__})", doc.replace("%", "%%"))
                continue
            _, dest, owner, (name, hint, value) = item
            group = groups[dest.rsplit(SECTION_SEP, 1)[0]]
            kind = flag_kind(hint, field_choices(owner).get(name))
            doc = plain(first_sentence(field_docs(owner).get(name, "")))
            help_text = f"{doc} (default {format_default(value)})".strip().replace("%", "%%")
            short = by_dest.pop(dest, [])
            valued = [f for f in short if f not in switches]
            group.add_argument(*valued, field_flag(dest), dest=dest, action=SetField, default=argparse.SUPPRESS,
                               type=kind.type, nargs=kind.nargs, choices=kind.choices, metavar=kind.metavar,
                               help=help_text)
            for flag in short:
                if flag in switches:
                    if hint is not bool:
                        raise TypeError(f"switch {flag} needs a bool field, {dest} is {hint!r}")
                    group.add_argument(flag, dest=dest, action=SetField, nargs=0, const=True,
                                       default=argparse.SUPPRESS, help=f"{field_flag(dest)} on")
    if by_dest:
        raise ValueError(f"aliases of no field: {sorted(by_dest)}")


def config_values(args: argparse.Namespace, section: str | None = None) -> dict:
    """The field flags given, as nested plain data ({section: {field: value, nested: {...}}}),
    or one section's."""
    out: dict = {}
    for dest, value in vars(args).items():
        if SECTION_SEP not in dest or dest == "flags_typed":
            continue
        *path, name = dest.split(SECTION_SEP)
        node = out
        for key in path:
            node = node.setdefault(key, {})
        node[name] = value
    return out.get(section, {}) if section is not None else out


def merge(base: dict, layer: dict) -> dict:
    """``base`` with ``layer``'s values on top, nested mappings merged key by key (settings layers:
    defaults < checkpoint < preset < YAML < flags)."""
    out = dict(base)
    for key, value in layer.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def typed_flags(args: argparse.Namespace) -> dict[str, str]:
    """{dest: the flag the user typed} of the field flags given."""
    return dict(getattr(args, "flags_typed", None) or {})


def field_names(sections: dict[str, type]) -> dict[str, str]:
    """{"TrainConfig.num_envs": "train.num_envs", ...}: every field of the sections by the name its
    checks use, to its dest (a class met twice, e.g. ``TaskConfig`` in ``env`` and ``toy``, keeps its
    first place)."""
    names = {}
    for section, cls in sections.items():
        for item in walk_fields(cls, cls(), section):
            if item[0] == "field":
                _, dest, owner, (name, _, _) = item
                names.setdefault(f"{owner.__name__}.{name}", dest)
    return names


def with_flag(message: str, names: dict[str, str], flags: dict[str, str], typed: dict[str, str] | None = None) -> str:
    """``message`` prefixed with the flag of the field it names (``TrainConfig.num_envs ...`` ->
    ``--num-envs: TrainConfig.num_envs ...``); ``names``: :func:`field_names`, ``flags``: dest -> flag
    (the short aliases; absent: the field flag). A check naming several fields of one class names the
    one the user typed (``typed``: :func:`typed_flags`); a message that starts with a flag is kept."""
    if message.startswith("--"):
        return message
    owners = {dest: name.split(".")[0] for name, dest in names.items()}
    for dest, flag in (typed or {}).items():
        field = dest.rsplit(SECTION_SEP, 1)[-1]
        if f"{owners.get(dest)}." in message and re.search(rf"\b{field}\b", message):
            return f"{flag}: {message}"
    for name, dest in names.items():
        if f"{name} " in message:
            return f"{flags.get(dest) or field_flag(dest)}: {message}"
    return message
