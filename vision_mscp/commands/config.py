"""``vision-mscp config show [NAME]``: every setting with its value and its doc (:mod:`vision_mscp.config`).

The docs are the attribute docstrings of the config dataclasses (the string right after each field), read
from their source with :mod:`ast`, so ``config show`` and ``vision_mscp/config.py`` never disagree.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from vision_mscp.commands import DefaultsHelpFormatter
from vision_mscp.errors import UserError

#: the file a run folder keeps its config in (``vision_mscp.training.pretrain.CONFIG_FILE``, ``online``'s too)
RUN_CONFIG_FILE = "config.yaml"


def attribute_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` of a dataclass whose fields each carry a string literal right after them."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = next(n for n in tree.body if isinstance(n, ast.ClassDef)).body
    docs = {}
    for node, after in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def first_sentence(doc: str) -> str:
    """The doc on one line, up to the end of its first sentence: a '. ' outside brackets and quotes, before a
    capital (so "Eq. 5", "e.g. x" and "et al. 2017" go on)."""
    text = " ".join(doc.split())
    depth, quoted = 0, False
    for i, ch in enumerate(text):
        if ch == '"':
            quoted = not quoted
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth = max(0, depth - 1)
        elif ch == "." and not depth and not quoted and text[i + 1:i + 2] == " " and text[i + 2:i + 3].isupper():
            return text[:i + 1]
    return text


def describe_config(cfg: Any) -> dict[str, Any]:
    """Every section and setting of ``cfg`` (a RunConfig): value, default, changed, doc, section by section."""
    import dataclasses

    from vision_mscp.config import RunConfig

    defaults = RunConfig()
    section_docs = attribute_docs(RunConfig)
    sections: dict[str, Any] = {}
    for section in dataclasses.fields(RunConfig):
        current, default = getattr(cfg, section.name), getattr(defaults, section.name)
        docs = attribute_docs(type(default))
        settings = {}
        for f in dataclasses.fields(default):
            value, default_value = _plain(getattr(current, f.name)), _plain(getattr(default, f.name))
            settings[f.name] = {"value": value, "default": default_value, "changed": value != default_value,
                                "doc": docs.get(f.name, "")}
        sections[section.name] = {"doc": section_docs.get(section.name, ""), "settings": settings}
    return sections


def _plain(value: Any) -> Any:
    """A config value as JSON has it (tuples as lists)."""
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def format_value(value: Any) -> str:
    """A value as ``--set key=VALUE`` and YAML spell it: true/false, [a, b], strings quoted only when needed."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, str):
        plain = value and not value[0].isspace() and not any(c in value for c in " #:,[]{}'\"") and value.lower() not in (
            "true", "false", "null", "~", "yes", "no", "on", "off")
        return value if plain else json.dumps(value)
    return repr(value)


def format_sections(sections: dict[str, Any], title: str, long: bool = False) -> list[str]:
    """The readable listing: a header, then per section its settings, one line each (``*``: changed)."""
    import textwrap

    rows = [(name, key, s) for name, sec in sections.items() for key, s in sec["settings"].items()]
    key_w = max(len(key) for _, key, _ in rows)
    shown = {(name, key): format_value(s["value"]) + (f" (default {format_value(s['default'])})" if s["changed"] else "")
             for name, key, s in rows}
    value_w = min(32, max(len(v) for v in shown.values()))
    changed = [f"{name}.{key}" for name, key, s in rows if s["changed"]]
    lines = [f"{title}: {len(rows)} settings in {len(sections)} sections, {len(changed)} differ from the defaults "
             "(marked *)"]
    for name, sec in sections.items():
        lines += ["", f"{name}:  {first_sentence(sec['doc'])}"]
        for key, s in sec["settings"].items():
            mark = "*" if s["changed"] else " "
            head = f"  {mark} {key:<{key_w}}  {shown[(name, key)]:<{value_w}}  "
            if long:
                lines.append(head.rstrip())
                lines += textwrap.wrap(" ".join(s["doc"].split()), width=100, initial_indent=" " * 6,
                                       subsequent_indent=" " * 6)
            else:
                lines.append(head + first_sentence(s["doc"]))
    return lines


def _config_path(name: str) -> str | Path:
    """NAME as ``load_config`` takes it: a YAML (as ``--config`` takes it), or a run folder's config.yaml."""
    path = Path(name)
    if path.is_dir():
        if not (path / RUN_CONFIG_FILE).is_file():
            raise UserError(f"{path}: a folder without {RUN_CONFIG_FILE}; give a YAML config or a run folder")
        return path / RUN_CONFIG_FILE
    return name


def cmd_config_show(args: argparse.Namespace) -> int:
    from vision_mscp.config import load_config

    overrides = list(args.set or [])
    path = _config_path(args.name) if args.name is not None else None
    cfg = load_config(path, overrides)  # an unknown key, a bad value: the loader's one-line UserError
    sections = describe_config(cfg)
    if args.json:
        changed = [f"{n}.{k}" for n, sec in sections.items() for k, s in sec["settings"].items() if s["changed"]]
        print(json.dumps({"source": None if path is None else str(path), "overrides": overrides, "changed": changed,
                          "sections": sections}, indent=2))
        return 0
    title = "defaults" if path is None else str(path)
    if overrides:
        title += " " + " ".join(f"--set {o}" for o in overrides)
    print("\n".join(format_sections(sections, title, long=args.long)))
    return 0


def register(subparsers: Any) -> None:
    """Add ``config`` and its sub-command ``show``."""
    p = subparsers.add_parser(
        "config", help="show every config setting, its value and its doc (config show [NAME])",
        description="Look at the configuration: every setting of every section, its value and what it does.",
        formatter_class=DefaultsHelpFormatter,
    )
    sub = p.add_subparsers(dest="config_command", metavar="ACTION")

    def no_action(args: argparse.Namespace) -> int:
        p.print_help()
        return 2

    p.set_defaults(func=no_action)
    s = sub.add_parser(
        "show", help="every setting with its value and its one-line doc, section by section",
        description=(
            "Print every setting of every section (data, network, agent, train, online) with its value and its "
            "one-line doc (the docstrings of vision_mscp/config.py). With NAME, the values that config resolves "
            "to, marked * where they differ from the defaults; --set applies overrides as the run commands do. "
            "An online YAML (online_*.yaml) is shown over the defaults; vision-mscp online applies it over the "
            "pretrained run's config."
        ),
        formatter_class=DefaultsHelpFormatter,
    )
    s.add_argument("name", nargs="?", metavar="NAME",
                   help="a YAML config, as --config takes it, or a run folder (its config.yaml); without it, "
                        "the defaults")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. agent.lr=1e-4")
    s.add_argument("--long", action="store_true", help="each setting's whole doc, not only its first sentence")
    s.add_argument("--json", action="store_true",
                   help="print one JSON object: source, overrides, changed keys, and per section each setting's "
                        "value, default, changed and doc")
    s.set_defaults(func=cmd_config_show)
