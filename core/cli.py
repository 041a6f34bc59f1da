"""Command lines generated from dataclass configs: one declaration per option.

Every CLI of the project (collection, training, evaluation, the benchmarks) declares its
options once, as fields of a typed dataclass with their default and help, and builds its
parser from it, so a CLI cannot drift from the config it fills::

    @dataclass
    class RunConfig:
        model: str = option(help="model name", choices=MODEL_NAMES)   # required: no default
        epochs: int | None = option(None, help="epochs (None: the preset's)")
        resume: bool = option(False, help="continue OUT/last")

        def __post_init__(self):  # validation lives in the config, not in the parser
            ...

    cfg = parse_config(RunConfig, argv, prog="spots-train", description=...)

Field names map to ``--kebab-case`` flags. Types: ``int``, ``float``, ``str``, ``Path``,
``X | None``, ``Literal[...]`` (choices), ``list[X]`` / ``tuple[X, ...]`` (``nargs``) and
``bool`` (``--flag`` / ``--no-flag``). A ``ValueError`` raised by ``__post_init__`` becomes a
one-line ``prog: error: ...`` on stderr with exit status 2, like argparse's own usage errors.

A field whose type is itself a dataclass is a nested config: its CLI fields become an option
group (titled with the field's name, described by its help) with their own flags (not
prefixed), their defaults read from the field's default instance, so scripts can share one
group of options and each give it its own defaults::

    planner: PlannerOptions = option(
        default_factory=lambda: PlannerOptions(population=256), help="planning budget",
        exclude=("name",),  # a field of the group this script does not offer (kept as given)
    )

:func:`run_cli` wraps a ``main``: usage errors -> one line + exit 2, Ctrl-C -> one line
("interrupted, rerun to resume") + exit 130, no traceback for either. :func:`cli_main` is a
script's whole ``main``: parse into the config, run the body under :func:`run_cli`, return
the exit status (``--help`` and usage errors included, never ``SystemExit``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

__all__ = [
    "ArgumentParser",
    "UsageError",
    "add_options",
    "cli_main",
    "config_parser",
    "option",
    "parse_config",
    "run_cli",
]

T = TypeVar("T")
_MISSING = dataclasses.MISSING


class UsageError(ValueError):
    """Bad input from the user: reported as one line with exit status 2."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors: ``prog: error: message (see --help)`` and exit 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def option(
    default: Any = _MISSING,
    *,
    help: str,
    default_factory: Callable[[], Any] | Any = _MISSING,
    flag: str | None = None,
    short: str | None = None,
    choices: Sequence[Any] | None = None,
    metavar: str | None = None,
    nargs: str | int | None = None,
    positional: bool = False,
    cli: bool = True,
    repeat: bool = False,
    exclude: Sequence[str] = (),
    unset: str | None = None,
) -> Any:
    """A dataclass field that is also a command-line option.

    ``default`` / ``default_factory`` as in ``dataclasses.field`` (neither: a required
    option). ``flag`` overrides the generated ``--name``; ``short`` adds e.g. ``-o``;
    ``cli=False`` keeps a field out of the parser (set by code, not typed by users);
    ``repeat=True`` makes a list field's flag take one value and repeat (``--set a --set b``);
    ``exclude`` names fields of a nested config (a dataclass-typed field) left out of this CLI:
    they keep the values of the field's default; ``unset`` says in ``--help`` what leaving
    the option out means while its default is None ("default: the suite's budget").
    """
    meta = {
        "help": help,
        "flag": flag,
        "short": short,
        "choices": tuple(choices) if choices is not None else None,
        "metavar": metavar,
        "nargs": nargs,
        "positional": positional,
        "cli": cli,
        "repeat": repeat,
        "exclude": tuple(exclude),
        "unset": unset,
    }
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
        raise TypeError(f"unsupported union type {tp!r}")
    return tp, False


def _scalar(tp: Any) -> tuple[Callable[[str], Any], tuple[Any, ...] | None]:
    if get_origin(tp) is Literal:
        values = get_args(tp)
        kind = type(values[0])
        return kind, values
    if tp in (int, float, str):
        return tp, None
    if tp is Path or (isinstance(tp, type) and issubclass(tp, Path)):
        return Path, None
    raise TypeError(f"unsupported option type {tp!r}")


def _is_config(tp: Any) -> bool:
    """A nested config: a dataclass type (its fields become an option group)."""
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _field_default(f: dataclasses.Field) -> tuple[bool, Any]:
    """(has a default, the default: a fresh one from a default_factory; None without)."""
    if f.default is not _MISSING:
        return True, f.default
    if f.default_factory is not _MISSING:
        return True, f.default_factory()
    return False, None


def _default_text(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value) or "none"
    return str(value)


def add_options(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    exclude: Sequence[str] = (),
    *,
    prefix: str = "",
    defaults: Any = None,
) -> list[str]:
    """Add one argument per CLI field of dataclass ``cls``; returns their destinations (the
    field names; ``group.field`` inside a nested config, see the module doc).

    prefix: the destinations' prefix (a nested config's ``name.``); defaults: an instance of
    ``cls`` whose values are the defaults (a nested config's default), else the fields' own."""
    hints = get_type_hints(cls)
    added = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if f.name in exclude or not meta.get("cli", True) or "help" not in meta:
            continue
        tp, optional = _unwrap_optional(hints[f.name])
        has_default, default = _field_default(f)
        if defaults is not None:
            has_default, default = True, getattr(defaults, f.name)
        if _is_config(tp):
            if optional or meta["positional"]:
                raise TypeError(f"nested config {f.name!r} cannot be optional or positional")
            group = parser
            if isinstance(parser, argparse.ArgumentParser):  # groups do not nest in argparse
                group = parser.add_argument_group(f.name, meta["help"])
            added += add_options(
                group, tp, meta["exclude"], prefix=f"{prefix}{f.name}.", defaults=default
            )
            continue
        if prefix and meta["positional"]:
            raise TypeError(f"positional option {f.name!r} cannot sit in a nested config")
        flag = meta["flag"] or "--" + f.name.replace("_", "-")
        names = [flag] + ([meta["short"]] if meta["short"] else [])
        kw: dict[str, Any] = {"dest": prefix + f.name, "help": meta["help"]}
        if meta["metavar"]:
            kw["metavar"] = meta["metavar"]
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
            kw["default"] = bool(default)
            kw["help"] += f" (default: {'on' if default else 'off'})"
            parser.add_argument(*names, **kw)
            added.append(prefix + f.name)
            continue
        origin = get_origin(tp)
        if origin in (list, tuple):
            args = [a for a in get_args(tp) if a is not Ellipsis]
            conv, choices = _scalar(args[0])
            if meta.get("repeat"):
                kw["action"] = "append"
            else:
                kw["nargs"] = meta["nargs"] or ("+" if not has_default else "*")
        else:
            conv, choices = _scalar(tp)
            if meta["nargs"]:
                kw["nargs"] = meta["nargs"]
        kw["type"] = conv
        choices = meta["choices"] or choices
        if choices:
            kw["choices"] = choices
        elif prefix:
            kw.setdefault("metavar", f.name.upper())  # argparse would show the dotted dest
        if meta["positional"]:
            kw.pop("dest")
            names = [f.name]
            if has_default:
                kw.setdefault("nargs", "?")
                kw["default"] = default
        elif has_default:
            kw["default"] = default
            if default is not None and default != [] and default != ():
                kw["help"] += f" (default: {_default_text(default)})"
            elif default is None and meta.get("unset"):
                kw["help"] += f" ({meta['unset']})"
        else:
            kw["required"] = True
        if optional and not meta["positional"]:
            kw.setdefault("default", None)
        parser.add_argument(*names, **kw)
        added.append(prefix + f.name)
    return added


def config_from_namespace(
    cls: type[T], ns: argparse.Namespace, *, prefix: str = "", base: Any = None, **extra: Any
) -> T:
    """Build ``cls`` from the parsed fields (tuples restored, nested configs built from their
    ``name.field`` destinations) plus ``extra`` keyword values. prefix: the destinations'
    prefix; base: an instance whose values the fields missing from ``ns`` keep (a nested
    config's default)."""
    hints = get_type_hints(cls)
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        tp, _ = _unwrap_optional(hints[f.name])
        if _is_config(tp) and f.metadata.get("cli", True) and "help" in f.metadata:
            sub = getattr(base, f.name) if base is not None else _field_default(f)[1]
            kw[f.name] = config_from_namespace(tp, ns, prefix=f"{prefix}{f.name}.", base=sub)
            continue
        if not hasattr(ns, prefix + f.name):
            continue
        value = getattr(ns, prefix + f.name)
        if get_origin(tp) is tuple and isinstance(value, list):
            value = tuple(value)
        kw[f.name] = value
    kw.update(extra)
    return dataclasses.replace(base, **kw) if base is not None else cls(**kw)


def config_parser(
    cls: type,
    *,
    prog: str | None = None,
    description: str | None = None,
    epilog: str | None = None,
) -> ArgumentParser:
    """The parser :func:`parse_config` parses with: one option per CLI field of ``cls``,
    ``description`` and ``epilog`` printed as written."""
    parser = ArgumentParser(
        prog=prog,
        description=description,
        epilog=epilog,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_options(parser, cls)
    return parser


def parse_config(
    cls: type[T],
    argv: Sequence[str] | None = None,
    *,
    prog: str | None = None,
    description: str | None = None,
    epilog: str | None = None,
) -> T:
    """Parse ``argv`` into ``cls``; bad values (argparse's or ``__post_init__``'s) exit 2."""
    parser = config_parser(cls, prog=prog, description=description, epilog=epilog)
    ns = parser.parse_args(argv)
    try:
        return config_from_namespace(cls, ns)
    except (ValueError, TypeError) as e:
        parser.error(str(e))


def run_cli(
    main: Callable[[], int | None],
    prog: str,
    user_errors: tuple[type[BaseException], ...] = (),
    resumable: bool = True,
) -> int:
    """Run a CLI body; user errors -> one line + exit 2, Ctrl-C -> one line + exit 130.

    ``user_errors`` are the exception types that mean bad input (``UsageError`` always is);
    anything else is a bug and keeps its traceback.
    """
    try:
        rc = main()
    except (UsageError, *user_errors) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        hint = ", rerun the same command to resume" if resumable else ""
        print(f"\n{prog}: interrupted{hint}", file=sys.stderr)
        return 130
    return 0 if rc is None else int(rc)


def cli_main(
    cls: type[T],
    body: Callable[[T], object],
    argv: Sequence[str] | None = None,
    *,
    prog: str,
    description: str | None = None,
    epilog: str | None = None,
    user_errors: tuple[type[BaseException], ...] = (),
    resumable: bool = True,
) -> int:
    """A script's whole ``main``: ``argv`` -> ``cls`` (:func:`parse_config`), then ``body(cfg)``
    under :func:`run_cli`; returns the exit status instead of raising ``SystemExit``.

    0 after ``--help`` or when ``body`` returns None or a non-int (a script's results, for
    callers in code), ``body``'s int otherwise; 2 for usage errors (argparse's,
    ``__post_init__``'s, and ``UsageError`` / ``user_errors`` raised by ``body``), each one
    line on stderr; 130 on Ctrl-C.
    """
    try:
        cfg = parse_config(cls, argv, prog=prog, description=description, epilog=epilog)
    except SystemExit as e:  # --help (0), or a usage error already reported on one line (2)
        return int(e.code or 0)

    def call() -> int | None:
        rc = body(cfg)
        return rc if isinstance(rc, int) and not isinstance(rc, bool) else None

    return run_cli(call, prog, user_errors, resumable)
