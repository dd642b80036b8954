"""An mkdocs hook: the pages' generated parts, made from the code at build time so they cannot drift from it.

A page writes a marker and the hook replaces it with Markdown:

- ``<!-- rlbmi:flags COMMAND -->``: every flag of ``rlbmi COMMAND`` (``study run`` for a sub-command), group by
  group, from the parser itself (``app.cli.parser.build_parser``: names, value, default, help);
- ``<!-- rlbmi:commands -->``: the commands and their one-line help;
- ``<!-- rlbmi:columns -->``: the per-trial table's columns (``app.experiment.table.COLUMNS``);
- ``<!-- rlbmi:format-options -->``: the recording-format options and the formats each applies to
  (``app.runs.requests.FORMAT_OPTIONS``);
- ``<!-- rlbmi:scenarios -->``: the scenario presets (``app.experiment.scenarios.SCENARIOS``);
- ``<!-- rlbmi:entities -->``: the recording's plane layers and series (``app.viz.layers``, ``app.viz.series``).
"""

from __future__ import annotations

import argparse
import re
from typing import Any

MARKER = re.compile(r"<!-- rlbmi:([a-z-]+)(?: ([a-z ]+))? -->")


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _command_parser(path: str) -> argparse.ArgumentParser:
    from app.cli.parser import build_parser

    parser = build_parser()
    for name in path.split():
        commands = _subparsers(parser)
        if name not in commands:
            raise ValueError(f"rlbmi:flags {path!r}: no command {name!r} (the parser has {', '.join(commands)})")
        parser = commands[name]
    return parser


def _value(action: argparse.Action) -> str:
    if action.nargs == 0:
        return ""
    if action.choices is not None:
        return " \\| ".join(f"`{c}`" for c in action.choices)
    return f"`{action.metavar or action.dest.upper()}`"


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS):
        return ""
    return f"`{action.default}`"


def flags_markdown(path: str) -> str:
    """Every argument of ``rlbmi PATH``, one table per argument group of the parser."""
    parser = _command_parser(path)
    blocks = []
    usage = parser.format_usage().removeprefix("usage: ").strip()
    blocks.append(f"```text\n{usage}\n```")
    for group in parser._action_groups:
        rows = []
        for action in group._group_actions:
            if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
                continue
            names = ", ".join(f"`{o}`" for o in action.option_strings) or f"`{action.metavar or action.dest}`"
            help_text = (action.help or "").replace("%%", "%")
            rows.append(f"| {names} | {_value(action)} | {_default(action)} | {_cell(help_text)} |")
        if rows:
            title = group.title or "arguments"
            blocks.append(
                f"**{title[0].upper()}{title[1:]}**\n\n| flag | value | default | what it does |\n"
                "| --- | --- | --- | --- |\n" + "\n".join(rows)
            )
    sub = _subparsers(parser)
    if sub:
        blocks.append("Sub-commands: " + ", ".join(f"`{path} {name}`" for name in sub) + ".")
    return "\n\n".join(blocks)


def commands_markdown() -> str:
    from app.cli.parser import build_parser

    parser = build_parser()
    rows = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                rows.append(f"| [`rlbmi {choice.dest}`]({choice.dest}.md) | {_cell(choice.help)} |")
    return "| command | what it does |\n| --- | --- |\n" + "\n".join(rows)


def columns_markdown() -> str:
    from app.experiment.table import COLUMNS

    rows = [
        f"| `{c.name}` | {c.kind.noun} | {'may be' if c.empty else 'never'} | "
        f"{_cell(c.doc)}{' (only in a replay of a file with outcomes)' if c.optional else ''} |"
        for c in COLUMNS
    ]
    return "| column | holds | empty | what it is |\n| --- | --- | --- | --- |\n" + "\n".join(rows)


def format_options_markdown() -> str:
    from app.runs.requests import FORMAT_OPTIONS

    rows = [
        f"| `--{name.replace('_', '-')}` | `{name}` | {', '.join(f.upper() for f in formats)} |"
        for name, formats in FORMAT_OPTIONS.items()
    ]
    return "| flag | API (`read={...}`) | formats |\n| --- | --- | --- |\n" + "\n".join(rows)


def scenarios_markdown() -> str:
    from app.experiment.scenarios import SCENARIOS

    rows = [f"| `{s.name}` | {s.n_trials} | {_cell(s.summary)} |" for s in SCENARIOS.values()]
    return "| scenario | trials | what it is |\n| --- | --- | --- |\n" + "\n".join(rows)


def _when(when: Any) -> str:
    """In which sessions a layer or series exists, read off its ``when`` on four kinds of session."""
    from app.viz import styles
    from app.viz.layers import LegendContext

    def ctx(n: int, held_out: bool = False) -> LegendContext:
        names = ("left", "right") if n == 2 else tuple(f"deg{45 * k:03d}" for k in range(n))
        return LegendContext(names, names, styles.target_colors(names), "pca", held_out=held_out)

    two, many, held = when(ctx(2)), when(ctx(8)), when(ctx(2, held_out=True))
    if two and many:
        return "every session"
    if two:
        return "two targets"
    if many:
        return "more than two targets"
    return "held-out trials (a multi-epoch replay)" if held else "never"


def entities_markdown() -> str:
    """The planes' layers (``app.viz.layers.PLANE_LAYERS``) and the series (``app.viz.series.SERIES_ROWS``): the
    same tables the recording, its Legend view and its About text are made from."""
    from app.viz import styles
    from app.viz.layers import PLANE_LAYERS, LegendContext
    from app.viz.series import SERIES_ROWS, SERIES_VIEWS

    names = ("left", "right")
    ctx = LegendContext(("A", "B"), names, styles.target_colors(names), "pca")
    views = {"all": "every plane view", "q": "each action's Q view", "policy": "the policy view"}
    rows = []
    for layer in PLANE_LAYERS:
        guide = layer.guide(ctx) if callable(layer.guide) else layer.guide
        legend = "; ".join(layer.legend(ctx)) if layer.legend is not None else ""
        text = guide or legend or "(drawn with the layer above)"
        path = layer.path.replace("{action}", "<action>")
        rows.append(f"| `projection/{path}` | {views[layer.views]} | {_when(layer.when)} | {_cell(text)} |")
    for row in SERIES_ROWS:
        path = row.path.replace("{action}", "<action>")
        text = row.guide or "(with the series above)"
        rows.append(f"| `{path}` | {_cell(SERIES_VIEWS[row.view].name)} | {_when(row.when)} | {_cell(text)} |")
    return "| entity path | shown in | exists in | what it holds |\n| --- | --- | --- | --- |\n" + "\n".join(rows)


MAKERS = {
    "flags": flags_markdown,
    "commands": commands_markdown,
    "columns": columns_markdown,
    "format-options": format_options_markdown,
    "scenarios": scenarios_markdown,
    "entities": entities_markdown,
}


def render(markdown: str) -> str:
    """``markdown`` with every marker replaced by its generated part (an unknown marker is an error)."""

    def replace(match: re.Match[str]) -> str:
        kind, argument = match.group(1), match.group(2)
        if kind not in MAKERS:
            raise ValueError(f"unknown marker rlbmi:{kind}")
        return MAKERS[kind](argument) if argument else MAKERS[kind]()

    return MARKER.sub(replace, markdown)


def on_page_markdown(markdown: str, **_: Any) -> str:
    return render(markdown)
