"""The documentation: the site builds with warnings as errors, every command, option and file the
docs name exists, the command blocks marked as run here run, and the README stays a front page
with its two commands first."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import require_tool

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "NO_MKDOCS_2_WARNING": "1"}

# Pages other branches write this round: outside CI the site builds without them (placeholders
# stand in); in CI every one must exist.
RUN_HERE = "run by tests/test_docs.py"  # a code block's title: this file runs the block
README_COMMANDS = ["pip install -e . && lkfmu run", "pip install -e '.[test]' && python -m pytest"]
MKDOCS_WHY = "the site's build (mkdocs-material, mkdocstrings: pip install -e '.[test]')"
COMMAND_LANGUAGES = {"bash", "sh", "console", "python"}
REPO_PATH = re.compile(r"^(?:lkfmu|harness|tests|benchmarks|examples|can_dbc|docs|\.ci)/[\w./*-]*$")
OPTION = re.compile(r"(?<![\w-])--[a-z][\w-]*")
FENCE = re.compile(r"^```(\w*)([^\n]*)\n(.*?)^```", re.S | re.M)
INDENTED = re.compile(r"(?:^|\n\n)((?: {4}[^\n]*\n?)+)")
CODE_SPAN = re.compile(r"`([^`\n]+)`")


def pages() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def fences(text: str) -> list[tuple[str, str, str]]:
    """The fenced code blocks of a page: (language, title, body)."""
    blocks = []
    for language, info, body in FENCE.findall(text):
        title = re.search(r'title="([^"]*)"', info)
        blocks.append((language, title.group(1) if title else "", body))
    return blocks


def code_texts(text: str) -> list[str]:
    """Every line of a page's code: fenced and indented blocks, inline code spans."""
    blocks = [body for _, _, body in fences(text)] + INDENTED.findall(FENCE.sub("", text))
    lines = [line for body in blocks for line in body.splitlines()]
    return lines + CODE_SPAN.findall(FENCE.sub("", text))


HELP_ALL = """
import contextlib, io, runpy, sys
def help_of(*args):
    sys.argv, out = ["lkfmu", *args, "--help"], io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        runpy.run_module("harness.cli", run_name="__main__", alter_sys=True)
    return out.getvalue()
top = help_of()
commands = top.split("{", 1)[1].split("}", 1)[0].split(",")
print(SEPARATOR.join([top, *(command + SEPARATOR + help_of(command) for command in commands)]))
"""
SEPARATOR = "\n=====\n"


@pytest.fixture(scope="module")
def helps() -> dict[str, str]:
    """`python -m harness.cli [CMD] --help` of every command, keyed by command ("" for the top),
    run in one process (as `python -m` runs the module, its imports shared)."""
    done = subprocess.run([sys.executable, "-c", f"SEPARATOR = {SEPARATOR!r}" + HELP_ALL], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    top, *rest = done.stdout.split(SEPARATOR)
    assert rest and len(rest) % 2 == 0, done.stdout
    return {"": top, **dict(zip(rest[::2], rest[1::2]))}


def options_of(help_text: str) -> set[str]:
    return set(OPTION.findall(help_text)) - {"--help"}


def test_the_site_builds_with_warnings_as_errors(tmp_path, caplog):
    require_tool("mkdocs", MKDOCS_WHY)
    from mkdocs.commands.build import build
    from mkdocs.config import load_config
    from mkdocs.exceptions import Abort

    config = load_config(str(ROOT / "mkdocs.yml"), site_dir=str(tmp_path / "site"),
                         strict=True)
    try:
        build(config)
    except Abort:
        warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
        pytest.fail("mkdocs build --strict failed:\n" + "\n".join(warnings))
    assert (tmp_path / "site" / "api" / "library" / "index.html").read_text().count("lkfmu.vehicle.plant_step") > 0


def test_the_readme_is_a_front_page_with_its_two_commands_first():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    blocks = [block.strip() for block in INDENTED.findall(FENCE.sub("```", text))]
    first_fence = text.find("```")
    assert blocks[:2] == README_COMMANDS
    assert all(text.index(command) < first_fence for command in README_COMMANDS)
    links = re.findall(r"\]\(([^)#\s]+)", text)
    broken = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert links and not broken, f"the README links to missing files: {broken}"


def test_every_command_and_option_the_docs_name_exists(helps):
    commands = set(helps) - {""}
    unknown = []
    for page in pages():
        for line in code_texts(page.read_text()):
            # a command and what follows it up to a comment or the next command ("lkfmu X:" opens a message)
            for match in re.finditer(r"(?<![\w/.-])lkfmu\s+([a-z][\w-]*)(?![\w:-])([^#;&]*)", line):
                command, rest = match.group(1), re.split(r"(?<![\w-])lkfmu\s", match.group(2))[0]
                if command not in commands:
                    unknown.append(f"{page.name}: lkfmu {command}")
                    continue
                unknown += [f"{page.name}: lkfmu {command} {o}" for o in OPTION.findall(rest)
                            if o not in options_of(helps[command])]
    assert not unknown, "not in `lkfmu --help`:\n" + "\n".join(unknown)


def test_the_option_tables_list_every_option_of_their_command(helps):
    tables = re.findall(r"^\| `lkfmu ([\w-]+)` option \|[^\n]*\n\|[-| ]+\|\n((?:\|[^\n]*\n?)+)",
                        (DOCS / "cli.md").read_text(), re.M)
    documented = {}
    for command, rows in tables:
        documented[command] = {o for row in rows.splitlines() for o in OPTION.findall(row.split("|")[1])}
    for command, text in helps.items():
        if command and options_of(text):
            assert documented.get(command) == options_of(text), f"docs/cli.md's table of lkfmu {command}"
        elif command:
            assert command not in documented
            assert re.search(rf"^## .*\blkfmu {command}\b", (DOCS / "cli.md").read_text(), re.M), command


def test_every_benchmark_option_and_repository_path_the_docs_name_exists():
    wrong = []
    for page in pages():
        text = page.read_text()
        for line in code_texts(text):
            for script, rest in re.findall(r"python (benchmarks/\w+\.py)([^#;&|]*)", line):
                source = (ROOT / script).read_text() if (ROOT / script).exists() else ""
                wrong += [f"{page.name}: {script} {o}" for o in OPTION.findall(rest) or [""]
                          if not source or (o and f'"{o}"' not in source)]
        titles = [title for _, title, _ in fences(text)]
        spans = CODE_SPAN.findall(FENCE.sub("", text)) + [w for t in titles for w in t.split()]
        for span in spans:
            path = span.strip("(),")
            if REPO_PATH.match(path) and not list(ROOT.glob(path.rstrip("/"))):
                wrong.append(f"{page.name}: {path}")
    assert not wrong, "named in the docs, not in the repository:\n" + "\n".join(wrong)


def test_every_command_block_is_run_here_or_names_the_file_a_test_runs():
    """A block a test does not run here names, in its title, the test (or the example or
    benchmark a test runs) that runs the same: the reader sees which, and a stale name fails."""
    unmarked = []
    for page in pages():
        for language, title, body in fences(page.read_text()):
            if language not in COMMAND_LANGUAGES or title.startswith(RUN_HERE):
                continue
            named = re.findall(r"((?:tests|examples|benchmarks)/[\w/]+\.py|\.ci/run)", title)
            if not named or not all((ROOT / path).exists() for path in named):
                unmarked.append(f"{page.name}: {title or body.splitlines()[0]}")
    assert not unmarked, "command blocks neither run here nor naming the test that runs them:\n" + "\n".join(unmarked)


def blocks_run_here() -> list[tuple[str, str, str]]:
    return [(page.name, language, body) for page in pages() for language, title, body in fences(page.read_text())
            if title.startswith(RUN_HERE)]


@pytest.mark.parametrize("page, language, body", blocks_run_here(),
                         ids=[f"{page}-{i}" for i, (page, _, _) in enumerate(blocks_run_here())])
def test_the_command_blocks_marked_run_here_run(page, language, body, tmp_path):
    if language == "python":
        done = subprocess.run([sys.executable, "-c", body], cwd=tmp_path, env=ENV, capture_output=True,
                              text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip()
        return
    for line in body.strip().splitlines():
        words = shlex.split(line, comments=True)
        assert words[0] == "lkfmu", f"{page}: only lkfmu commands run here: {line}"
        done = subprocess.run([sys.executable, "-m", "harness.cli", *words[1:]], cwd=tmp_path, env=ENV,
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"{line}\n{done.stderr}"
        assert done.stdout.strip()
    for out in re.findall(r"--out (\S+)", body):  # a run directory holds the files getting-started lists
        listed = re.findall(r"^\| `([\w.]+)`", (DOCS / "getting-started.md").read_text(), re.M)
        present = {p.name for p in (tmp_path / out).iterdir()}
        assert {name for name in listed if not name.startswith("frames.")} <= present
        if "lkfmu plot " + out in body:
            assert {"path.png", "commands.png"} <= present
