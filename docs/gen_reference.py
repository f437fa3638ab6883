"""The CLI and configuration reference pages, generated from the code at docs build time.

The command-line reference walks the parser `rig.cli.build_parser()` builds (every subcommand, every option
group, each option's flags, argument, default and help). The configuration reference walks the frozen
settings dataclasses that the settings files are read into (`rollover.settings.from_mapping`): every TOML key with
its type, default, the bound declared on the field (`rollover.settings.bounded`: range, unit and reason) and its
documentation (field metadata "doc", else the comment on the field's line).

mkdocs runs this file as a hook (mkdocs.yml `hooks:`): `on_files` adds the two pages to the site, so they
are never stale and never committed. `python docs/gen_reference.py OUTDIR` writes them as files instead.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import html
import importlib
import inspect
import io
import pkgutil
import re
import sys
import textwrap
import tokenize
import types
import typing
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CLI_PAGE = "reference/cli.md"
CONFIG_PAGE = "reference/config.md"

# The settings files and the dataclass each is read into, found by class name anywhere in these packages
# (so a module moving inside its package changes nothing here). (title, how it is given, class, table
# prefix, tables of the class to leave out).
PACKAGES = ("sim", "firmware_proto", "rig", "validation", "runformat")
SETTINGS_FILES: tuple[tuple[str, str, str, str], ...] = (
    ("Car file", "`--car FILE.toml` of `rig sim`, `rig sil`, `rig run`, `rig report`, ...; the presets in "
     "`sim/presets/`", "VehicleParams", ""),
    ("Loop settings: `[loop]`", "the `[loop]` table of `rig run --config` / `rig demo --config`", "LoopConfig", "loop"),
    ("Session settings: `[session]`", "the `[session]` table of `rig run --config`", "SessionConfig", "session"),
    ("Run metadata: `[metadata]`", "the `[metadata]` table of `rig run --config` (and `--note TEXT`, repeatable): "
     "run.json's `metadata`", "RunMetadata", "metadata"),
    ("Bus settings: `[bus]`", "the `[bus]` table of `rig run --config` (also `--bus`, `-i`, `-c`, ...)", "BusConfig",
     "bus"),
    ("Emulated car and firmware", "`rig emulate --config FILE.toml`", "EmulatorConfig", ""),
    ("Controller settings", "`--controller-config` of `rig run`, `--config` of `rig sil` and `rig tune`; the "
     "shipped `rig/control/defaults.toml`", "ControllerConfig", ""),
    ("Validation settings", "`rig report --config FILE.toml`; the shipped `validation/defaults.toml`",
     "ValidationConfig", ""),
    ("Campaign plan", "`rig campaign PLAN.toml`; an example in `campaigns/seed-study.toml`", "CampaignPlan", ""),
    ("Uncertainty file", "`rig sil --monte-carlo N --uncertainty FILE.toml`; the shipped `rig/studies/uncertainty/*.toml`",
     "Uncertainty", ""),
)


# ---- command line ---------------------------------------------------------------------------------------

SPEC_REF = re.compile(r"\bspec (\d+)(?:\.(\d+))?")


def _cell(text: Any) -> str:
    """text fit for one Markdown table cell: one line, pipes escaped, "spec N.N" linked to the model page."""
    text = " ".join(str(text).split()).replace("\\", "\\\\").replace("|", "\\|")
    return SPEC_REF.sub(lambda m: f"[{m.group(0)}](../model.md#spec-{m.group(1)}"
                        + (f"-{m.group(2)}" if m.group(2) else "") + ")", text)


def _code(text: Any) -> str:
    """text as inline code fit for a table cell (a Markdown code span would show an escaped pipe's backslash)."""
    return "<code>" + html.escape(" ".join(str(text).split())).replace("|", "&#124;") + "</code>"


def _expand_help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    if not action.help or action.help == argparse.SUPPRESS:
        return ""
    formatter = parser._get_formatter()
    try:
        return formatter._expand_help(action)
    except (KeyError, TypeError, ValueError):  # a help text with a literal %
        return action.help


def _flags(action: argparse.Action) -> str:
    names = ", ".join(_code(s) for s in action.option_strings) or _code(action.metavar or action.dest)
    if action.nargs == 0:
        return names
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        arg = "{" + ",".join(str(c) for c in action.choices) + "}"
    else:
        metavar = action.metavar if action.metavar is not None else action.dest.upper()
        arg = " ".join(metavar) if isinstance(metavar, tuple) else str(metavar)
    if action.nargs in ("*", "+") or isinstance(action.nargs, int) and action.nargs > 1:
        arg += " ..."
    return f"{names} {_code(arg)}" if action.option_strings else names


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS, False) or action.required:
        return ""
    return _code(action.default)


def _parser_section(name: str, parser: argparse.ArgumentParser, level: int, skip: tuple[str, ...] = ()) -> list[str]:
    lines = [f"{'#' * level} `{name}`", ""]
    if parser.description:
        lines += [parser.description.replace("\\", "\\\\"), ""]
    usage = parser.format_usage().removeprefix("usage: ").strip()
    lines += ["```text", *textwrap.wrap(" ".join(usage.split()), 110, subsequent_indent="    ",
                                        break_on_hyphens=False), "```", ""]
    for group in parser._action_groups:
        if group.title in skip:
            continue
        actions = [a for a in group._group_actions
                   if a.help != argparse.SUPPRESS and not isinstance(a, (argparse._HelpAction,
                                                                         argparse._SubParsersAction))]
        if not actions:
            continue
        lines += [f"**{group.title}**" + (f": {group.description}" if group.description else ""), "",
                  "| option | default | what it does |", "|---|---|---|"]
        lines += [f"| {_flags(a)} | {_default(a)} | {_cell(_expand_help(parser, a))} |" for a in actions]
        lines.append("")
    return lines


def cli_page() -> str:
    from rig.cli import build_parser  # the one parser the `rig` command runs
    parser = build_parser()
    lines = ["# Command-line reference", "",
             "Generated from the parser of the `rig` command (`rig.cli.build_parser`) when the site is built;",
             "`rig COMMAND --help` prints the same. Every option of every command is listed with its default;",
             "every command also takes the output options `-v`, `-q` and `--debug` of `rig` itself. How the",
             "commands answer bad input is in [Command-line conventions](conventions.md).", ""]
    if parser.epilog:
        lines += [parser.epilog, ""]
    lines += _parser_section("rig", parser, 2)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():  # every command also takes the output options of `rig` above
        lines += _parser_section(f"rig {name}", p, 2, skip=("output",))
    return "\n".join(lines) + "\n"


# ---- configuration --------------------------------------------------------------------------------------

def _find_classes(names: set[str]) -> dict[str, type]:
    """Each named dataclass, from the first module of PACKAGES that defines it."""
    found: dict[str, type] = {}
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        modules = [pkg] + [importlib.import_module(m.name)
                           for m in pkgutil.walk_packages(pkg.__path__, package + ".")
                           if not m.name.split(".")[-1].startswith("__")]
        for module in modules:
            for name in names - set(found):
                obj = getattr(module, name, None)
                if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == module.__name__:
                    found[name] = obj
        if found.keys() >= names:
            break
    return found


def _line_comments(cls: type) -> dict[str, str]:
    """field name -> the comment on the line(s) of its declaration in the class body."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    out: dict[str, str] = {}
    body = ast.parse(source).body[0]
    for node in getattr(body, "body", []):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            found = [comments[n] for n in range(node.lineno, (node.end_lineno or node.lineno) + 1) if n in comments]
            if found:
                out[node.target.id] = " ".join(found)
    return out


def _post_init_bounds(cls: type) -> dict[str, str]:
    """field name -> its range, for a class that checks its fields in __post_init__ with calls of the form
    `_bounded(self.name, "name", low, high, unit, why)` instead of declaring bounded(...) metadata."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    out: dict[str, str] = {}
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "_bounded"
                and len(node.args) >= 6 and isinstance(node.args[0], ast.Attribute)):
            continue
        low, high, unit, why = (_literal(source, a) for a in node.args[2:6])
        out[node.args[0].attr] = f"[{low}, {high}]{' ' + unit if unit else ''} ({why})"
    return out


def _literal(source: str, node: ast.expr) -> str:
    if isinstance(node, ast.JoinedStr):  # an f-string: its text, each placeholder as written
        return "".join(str(v.value) if isinstance(v, ast.Constant)
                       else "{" + (ast.get_source_segment(source, v.value) or "?") + "}"
                       for v in node.values if isinstance(v, (ast.Constant, ast.FormattedValue)))
    try:
        value = ast.literal_eval(node)
    except ValueError:  # an expression (a bound computed from another field): as written
        return ast.get_source_segment(source, node) or "?"
    return f"{value:g}" if isinstance(value, (int, float)) else str(value)


def _type_name(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(hint) if a is not type(None)) + " (optional)"
    if origin in (tuple, list):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return f"list of {_type_name(args[0])}" if args else "list"
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(hint))
    if dataclasses.is_dataclass(hint):
        return "table"
    return {bool: "bool", int: "int", float: "float", str: "string"}.get(hint, getattr(hint, "__name__", str(hint)))


def _default_of(f: dataclasses.Field[Any]) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return "required"
    if dataclasses.is_dataclass(value):
        return ""
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return _code(f'"{value}"')
    if isinstance(value, tuple):
        return "`[" + ", ".join(repr(v) if isinstance(v, str) else f"{v:g}" if isinstance(v, float) else str(v)
                                for v in value) + "]`"
    if isinstance(value, float):
        return f"`{value:g}`"
    return _code(value) if value is not None else ""


def _base_dataclass(hint: Any) -> type | None:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else None
    if typing.get_origin(hint) in (tuple, list):
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        hint = args[0] if args else None
    return hint if isinstance(hint, type) and dataclasses.is_dataclass(hint) else None


def _table(cls: type, prefix: str, seen: set[type]) -> list[str]:
    """The rows of cls's table, then each nested table's section."""
    hints = typing.get_type_hints(cls)
    comments = _line_comments(cls)
    post_init = _post_init_bounds(cls)
    rows, nested = [], []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        key = f.metadata.get("key", f.name)
        hint = hints[f.name]
        sub = _base_dataclass(hint)
        if sub is not None:
            is_list = typing.get_origin(hint) in (tuple, list)
            nested.append((f"[[{prefix + '.' if prefix else ''}{key}]]" if is_list
                           else f"[{prefix + '.' if prefix else ''}{key}]", sub, f"{prefix}.{key}" if prefix else key))
            continue
        check = f.metadata.get("check")
        bound = check.describe() if hasattr(check, "describe") else post_init.get(f.name, "")
        doc = f.metadata.get("doc") or comments.get(f.name, "")
        rows.append(f"| `{key}` | {_cell(_type_name(hint))} | {_default_of(f)} | {_cell(bound.removeprefix('in '))} "
                    f"| {_cell(doc)} |")
    lines = []
    if rows:
        lines += ["| key | type | default | allowed | what it is |", "|---|---|---|---|---|", *rows, ""]
    for title, sub, sub_prefix in nested:
        if sub in seen:
            lines += [f"#### `{title}`", "", f"The same keys as `{sub.__name__}` above.", ""]
            continue
        seen.add(sub)
        lines += [f"#### `{title}`", ""]
        if sub.__doc__ and not sub.__doc__.startswith(sub.__name__ + "("):
            lines += [" ".join(sub.__doc__.split()), ""]
        lines += _table(sub, sub_prefix, seen)
    return lines


def config_page() -> str:
    classes = _find_classes({name for _, _, name, _ in SETTINGS_FILES})
    lines = ["# Configuration reference", "",
             "Generated from the settings dataclasses when the site is built. Every settings file is TOML, read",
             "into a frozen dataclass (`rollover.settings.from_mapping`): an unknown key, a missing required key, a",
             "value of the wrong type or outside its range is refused with one line naming the file, the key,",
             "the value and what was expected (exit status 2). *allowed* is the range declared on the field",
             "(`rollover.settings.bounded`), with its physical reason; a class's own cross-checks (e.g. the loop rate",
             "at least 250 x `rate_scale`) come on top. Units are SI unless the key's name says otherwise.", ""]
    for title, how, name, prefix in SETTINGS_FILES:
        cls = classes.get(name)
        lines += [f"## {title}", "", f"Given as {how}. Read into `{name}`"
                  + (f" (`{cls.__module__}`)." if cls else " (not found in this tree)."), ""]
        if cls is None:
            continue
        if cls.__doc__ and not cls.__doc__.startswith(name + "("):
            lines += [" ".join(cls.__doc__.split()), ""]
        degree_keys = getattr(sys.modules[cls.__module__], "_DEGREE_KEYS", None)
        if isinstance(degree_keys, dict):
            lines += ["In the file, these keys in degrees may stand for the SI field (not both): "
                      + ", ".join(f"`{k}` for `{v[0]}`" for k, v in degree_keys.items()) + ".", ""]
        lines += _table(cls, prefix, {cls})
    return "\n".join(lines) + "\n"


# ---- mkdocs hook and command line -------------------------------------------------------------------------

def _pages() -> dict[str, str]:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    return {CLI_PAGE: cli_page(), CONFIG_PAGE: config_page()}


CODE_DIRS = ("sim", "rig", "firmware_proto", "validation", "runformat", "rollover", "tests", "bench")
CODE_SPEC_REF = re.compile(r"\bspec(?: section)? (\d+(?:\.\d+)?(?:(?:, | and )\d+(?:\.\d+)?)*)\b")


def unresolved_spec_refs() -> list[str]:
    """'path:line: spec N.N' for each "spec N.N" in the code with no section {#spec-N-N} in docs/model.md."""
    anchors = set(re.findall(r"\{#(spec-[0-9-]+)\}", (ROOT / "docs" / "model.md").read_text(encoding="utf-8")))
    missing = []
    for top in CODE_DIRS:
        for path in sorted((ROOT / top).rglob("*")):
            if path.suffix not in (".py", ".toml", ".c", ".h", ".md") or "__pycache__" in path.parts:
                continue
            for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
                for group in CODE_SPEC_REF.findall(line):  # "spec 7.1, 7.3": each number
                    for ref in re.split(r", | and ", group):
                        if "spec-" + ref.replace(".", "-") not in anchors:
                            missing.append(f"{path.relative_to(ROOT)}:{n}: spec {ref}")
    return missing


def on_files(files: Any, config: Any) -> Any:
    """mkdocs hook: add the generated pages to the site's files; warn (an error with --strict) for each
    "spec N.N" in the code that names no section of docs/model.md."""
    import logging

    from mkdocs.structure.files import File
    log = logging.getLogger("mkdocs.hooks.gen_reference")
    for ref in unresolved_spec_refs():
        log.warning("%s names no section of docs/model.md", ref)
    for uri, text in _pages().items():
        files.append(File.generated(config, uri, content=text))
    return files


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python docs/gen_reference.py OUTDIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    for ref in unresolved_spec_refs():
        print(f"{ref} names no section of docs/model.md", file=sys.stderr)
    for uri, text in _pages().items():
        (out / uri).parent.mkdir(parents=True, exist_ok=True)
        (out / uri).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
