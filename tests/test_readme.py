"""The README and docs/ stay true: their commands parse, their links resolve, the log schema is the code's.

The README is the front door (at most 250 lines); each subject has its page in docs/. What is checked:
- docs/log.md's schema table, between its markers, is ``schema_markdown()`` (regenerate it with
  ``python -m elsync_rt.log.schema``);
- the README's two commands are there, and the test command is the one CI runs (``.ci/run``);
- every ``elsync`` command in a code block of the README or of docs/*.md parses with the CLI's own
  parser (verbs, options, their types and required arguments), and every `elsync VERB` named in the
  text is a verb;
- every relative link and image in the README and docs/*.md points at a file of the repository, and a
  ``#fragment`` into a markdown page at one of its headings.
"""
import re
import shlex
from pathlib import Path

import pytest

from elsync_rt.cli import build_parser
from elsync_rt.log.schema import schema_markdown

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
PAGES = {"README.md": README} | {
    str(p.relative_to(ROOT)): p.read_text() for p in sorted((ROOT / "docs").glob("*.md"))}
TEST_COMMAND = "pip install -e '.[test]' && python -m pytest"
FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.M | re.S)


def _code_blocks(text: str) -> list[str]:
    return FENCE.findall(text)


def _prose(text: str) -> str:
    """The text without its fenced code blocks."""
    return FENCE.sub("", text)


def test_readme_is_a_front_door():
    lines = README.splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines: move detail into docs/"


def test_schema_table_matches_the_code():
    log_md = PAGES["docs/log.md"]
    block = log_md.split("<!-- schema:begin", 1)[1].split("-->", 1)[1].split("<!-- schema:end -->")[0]
    assert block.strip() == schema_markdown().strip(), \
        "docs/log.md's schema table is stale: paste `python -m elsync_rt.log.schema` between its markers"
    assert "schema:begin" not in README, "the schema table lives in docs/log.md only"


def test_the_two_commands_are_there():
    assert "pip install -e . && elsync demo" in README
    assert TEST_COMMAND in README
    ci = (ROOT / ".ci" / "run").read_text()
    assert TEST_COMMAND in ci
    assert 'python -m pytest -m "not live"' in README  # the fast tier


def test_the_touch_section_is_short_and_links_its_pages():
    section = README.split("## Running on a real Touch", 1)[1].split("\n## ", 1)[0]
    assert len(section.strip().splitlines()) <= 30, "keep the Touch section short: detail goes in docs/touch.md"
    for needle in ("docs/touch.md", "docs/device-check.md", "elsync device check"):
        assert needle in section, needle


def _commands() -> list[tuple[str, str]]:
    """(page, command line) for every ``elsync`` command in a fenced code block."""
    out = []
    for page, text in PAGES.items():
        for block in _code_blocks(text):
            for line in block.replace("\\\n", " ").splitlines():   # a line continued with a backslash is one
                line = line.strip()
                # an environment prefix (ELSYNC_LOOP_PROFILE=DIR elsync ...) is the shell's
                line = re.sub(r"^(?:[A-Z_]+=\S+\s+)+", "", line)
                if line.startswith("elsync "):
                    out.append((page, line))
    return out


def _argv(line: str) -> list[str]:
    words = shlex.split(line, comments=True)
    for i, w in enumerate(words):  # a pipe or a redirection ends the command
        if w in ("|", "&&", ";") or re.match(r"^\d?>", w):
            words = words[:i]
            break
    return words[1:]


COMMANDS = _commands()


def test_there_are_commands_to_check():
    pages = {page for page, _ in COMMANDS}
    assert len(COMMANDS) >= 20 and "README.md" in pages, COMMANDS


@pytest.mark.parametrize("page, line", COMMANDS, ids=[f"{p}: {c}" for p, c in COMMANDS])
def test_every_shown_command_parses(page, line, capsys):
    try:
        build_parser().parse_args(_argv(line))
    except SystemExit as exc:
        pytest.fail(f"{page}: `{line}` does not parse (exit {exc.code}): {capsys.readouterr().err.strip()}")


def test_every_elsync_verb_named_exists():
    verbs = set(build_parser()._subparsers._group_actions[0].choices)
    used = set()
    for text in PAGES.values():
        used |= set(re.findall(r"^elsync ([a-z-]+)", text, flags=re.M)) | set(re.findall(r"`elsync ([a-z-]+)", text))
    assert used and used <= verbs, used - verbs


def _slug(heading: str) -> str:
    """A heading's anchor as GitHub makes it."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    return {_slug(h) for h in re.findall(r"^#{1,6} (.+)$", _prose(path.read_text()), flags=re.M)}


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _links() -> list[tuple[str, str]]:
    found = [(page, target) for page, text in PAGES.items() for target in LINK.findall(_prose(text))
             if not re.match(r"^[a-z]+:", target)]
    return list(dict.fromkeys(found))


LINKS = _links()


def test_there_are_links_to_check():
    assert len([1 for page, _ in LINKS if page == "README.md"]) >= 15


@pytest.mark.parametrize("page, target", LINKS, ids=[f"{p} -> {t}" for p, t in LINKS])
def test_every_relative_link_resolves(page, target):
    path, _, fragment = target.partition("#")
    base = (ROOT / page).parent
    dest = (base / path).resolve() if path else (ROOT / page)
    assert dest.exists(), f"{page}: link to {target}: no such file"
    assert ROOT in dest.parents or dest == ROOT, f"{page}: link to {target} leaves the repository"
    if fragment and dest.suffix == ".md":
        assert fragment in _anchors(dest), f"{page}: link to {target}: no such heading in {dest.name}"
