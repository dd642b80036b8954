"""The documentation site: ``mkdocs build --strict`` (warnings as errors), the pages generated from the code
(every flag of every command from the parser, every column from the table's schema), and the recording's entity
paths the Outputs page lists, found in a real recording."""

from __future__ import annotations

import argparse
import html as html_module
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _hook():
    spec = importlib.util.spec_from_file_location("rlbmi_docs_hook", ROOT / "docs" / "hooks" / "generated.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def _text(page: Path) -> str:
    return re.sub(r"<[^>]+>", " ", page.read_text(encoding="utf-8")).replace("&ndash;", "-")


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _commands(sub, (*prefix, name))


def test_every_flag_of_every_command_is_on_its_page(site: Path) -> None:
    from app.cli.parser import build_parser

    for path, parser in _commands(build_parser()):
        page = _text(site / "commands" / path[0] / "index.html")
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            for option in action.option_strings:
                assert option in page, f"rlbmi {' '.join(path)}: {option} missing from its page"


def test_every_column_is_on_the_outputs_page(site: Path) -> None:
    from app.experiment.table import COLUMNS

    page = _text(site / "outputs" / "index.html")
    for column in COLUMNS:
        assert column.name in page and column.doc.split(" (")[0] in page, column.name


def test_the_api_reference_is_built_from_the_docstrings(site: Path) -> None:
    from app import api

    html = (site / "api" / "index.html").read_text(encoding="utf-8")
    text = " ".join(html_module.unescape(re.sub(r"<[^>]+>", "", html)).split())
    for name in api.__all__:
        assert f'id="app.api.{name}"' in html, name  # mkdocstrings' anchor of each public name
        words = re.sub(r"``?([^`]*)``?", r"\1", getattr(api, name).__doc__.split("\n")[0]).split()[:4]
        assert " ".join(words) in text, (name, words)
    assert (site / "attribution" / "index.html").exists() and (site / "references" / "index.html").exists()


def test_an_unknown_marker_or_command_is_an_error() -> None:
    hook = _hook()
    with pytest.raises(ValueError, match="unknown marker"):
        hook.render("<!-- rlbmi:nothing -->")
    with pytest.raises(ValueError, match="no command 'nope'"):
        hook.render("<!-- rlbmi:flags nope -->")


def test_the_entity_paths_listed_are_in_a_recording(tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from app import api

    page = _hook().render((ROOT / "docs" / "outputs.md").read_text())
    # The generated rows (layer and series tables) say in which sessions each exists; the hand-written ones are of
    # every session.
    generated = re.findall(r"^\| `([a-z_/<>.]+)` \| [^|]+ \| ([^|]+) \|", page, flags=re.M)
    listed = [path for path, when in generated if when.strip() in ("every session", "two targets")]
    hand = re.findall(r"^\| `([a-z_/<>.]+)` \| [^|]+ \|$", page, flags=re.M)
    hand += re.findall(r"^\| `[^`]+`, `([a-z_/<>.]+)`", page, flags=re.M)
    assert len(generated) >= 30 and len(hand) >= 5
    result = api.run("paper-exp2", seed=0, trials=4, grid_size=8)
    store = RrdReader(result.recording).stream().collect()
    paths = [p.lstrip("/") for p in store.schema().entity_paths()]
    for entry in [*listed, *hand]:
        prefix = entry.split("<")[0].removesuffix("...").rstrip("/")
        assert any(p == prefix or p.startswith(prefix + "/") for p in paths), f"{entry}: not in {sorted(paths)}"
